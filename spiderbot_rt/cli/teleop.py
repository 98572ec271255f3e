"""``teleop ...``: send commands to a running daemon."""

from __future__ import annotations

import json
import sys

import click

from ..errors import InputError
from .base import main



@main.group(invoke_without_command=True)
@click.option("--host", default="127.0.0.1", help="the daemon's address")
@click.option("--port", type=int, default=8830, help="the daemon's teleop UDP port")
@click.option("--key", "key_file", default=None, type=click.Path(dir_okay=False), help="shared HMAC key file")
@click.option("--rate", type=float, default=25.0, help="send rate, 20..50 Hz")
@click.pass_context
def teleop(ctx, host, port, key_file, rate):
    """Keyboard teleop: WASD vx/vy, Q/E wz, space stand, x e-stop, r reset."""
    from ..teleop.client import Sender, keyboard
    from ..teleop.wire import load_key
    try:
        key = load_key(key_file) if key_file else None
    except ValueError as e:  # a key too short to be a key: bad input, one line
        raise InputError(str(e)) from None
    ctx.obj = Sender(host, port, key)
    if ctx.invoked_subcommand is None:
        if not 20 <= rate <= 50:
            raise click.BadParameter("rate must be 20..50 Hz", param_hint="--rate")
        keyboard(ctx.obj, rate)


@teleop.command("send")
@click.option("--vx", type=float, default=0.0, help="forward, m/s")
@click.option("--vy", type=float, default=0.0, help="sideways (left +), m/s")
@click.option("--wz", type=float, default=0.0, help="yaw rate (counter-clockwise +), rad/s")
@click.option("--mode", type=click.Choice(["walk", "stand", "sit"]), default="walk", help="what the robot should do")
@click.option("--estop", is_flag=True, help="emergency stop: torque off, latched until --reset")
@click.option("--reset", is_flag=True, help="clear a latched e-stop or fault (stands up again)")
@click.option("--duration", type=float, default=0.0, help="keep sending at 25 Hz for this long")
@click.pass_obj
def teleop_send(sender, vx, vy, wz, mode, estop, reset, duration):
    """Send one command (or a stream for --duration seconds) and print the status reply."""
    import time as _t
    end = _t.monotonic() + duration
    while True:
        sender.send(vx=vx, vy=vy, wz=wz, mode=mode, estop=estop, reset=reset)
        st = sender.poll_status(0.2 if duration == 0 else 0.0)
        if _t.monotonic() >= end:
            break
        _t.sleep(0.04)
    st = sender.poll_status(0.2) or st
    click.echo(json.dumps(st) if st else "no status reply (is the daemon running and teleop enabled?)")
    sys.exit(0 if st else 1)


@teleop.command("gamepad")
@click.option("--device", default=None, help="/dev/input/eventN (default: the first gamepad)")
@click.pass_obj
def teleop_gamepad(sender, device):
    """Drive with a gamepad (evdev): left stick vx/vy, right stick wz, hold A as deadman."""
    from ..teleop.gamepad import run as run_gamepad
    try:
        run_gamepad(sender, device, echo=click.echo)
    except RuntimeError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        sender.send(mode="stand")
