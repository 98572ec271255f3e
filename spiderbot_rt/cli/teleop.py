"""``teleop ...``: send commands to a running daemon."""

from __future__ import annotations

import json
import sys

import click

from .base import config_option, main


class _Link:
    """What the subcommands share: the sender and the robot it is meant for."""

    def __init__(self, sender, robot):
        self.sender, self.robot = sender, robot


def _robot_name(cfg) -> str:
    """The name the daemon of this config checks datagrams against: fleet.name in a fleet, else robot."""
    return cfg.fleet.name if cfg.fleet.enabled else cfg.robot


@main.group(invoke_without_command=True)
@config_option
@click.option("--host", default="127.0.0.1", help="the robot's address")
@click.option("--port", type=click.IntRange(1, 65535), default=None, help="default: teleop.port")
@click.option("--key", "key_file", default=None, type=click.Path(dir_okay=False),
              help="shared HMAC key file (default: teleop.key_file)")
@click.option("--id", "sender_id", default="", help="this operator's identity (default: the host name)")
@click.option("--robot", default=None, help="the robot's name, signed into every command (\"to\"); any other "
              "robot refuses them (default: the config's fleet.name in a fleet, else robot)")
@click.option("--rate", type=float, default=25.0, help="send rate, 20..50 Hz")
@click.pass_context
def teleop(ctx, config_path, host, port, key_file, sender_id, robot, rate):
    """Keyboard teleop: WASD vx/vy, Q/E wz, space stand, c sit, x e-stop, r reset."""
    from ..robot.config import default_config_path, load_config
    from ..teleop.client import Sender, keyboard
    from ..teleop.wire import ID_RE, load_key
    path = config_path or default_config_path()
    cfg = load_config(path)
    port = port or cfg.teleop.port
    key_file = key_file or (cfg.resolve(cfg.teleop.key_file) if cfg.teleop.key_file else None)
    if sender_id and not ID_RE.match(sender_id):
        raise click.BadParameter("1..32 characters of A-Z a-z 0-9 . _ -", param_hint="--id")
    robot = robot or _robot_name(cfg)
    from ..teleop.wire import TO_RE
    if not TO_RE.match(robot):
        raise click.BadParameter("1..64 characters of A-Z a-z 0-9 _ -", param_hint="--robot")
    ctx.obj = _Link(Sender(host, port, load_key(key_file) if key_file else None, sender_id, robot), robot)
    if ctx.invoked_subcommand is None:
        if not 20 <= rate <= 50:
            raise click.BadParameter("rate must be 20..50 Hz", param_hint="--rate")
        from ..teleop.client import RobotMismatch
        if not sys.stdin.isatty():
            click.echo("error: the keyboard teleop needs a terminal (use `teleop send` in scripts)", err=True)
            sys.exit(2)
        try:
            keyboard(ctx.obj.sender, rate, expect_robot=robot)
        except RobotMismatch as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)


@teleop.command("send")
@click.option("--vx", type=float, default=0.0, help="forward, m/s")
@click.option("--vy", type=float, default=0.0, help="sideways (left +), m/s")
@click.option("--wz", type=float, default=0.0, help="yaw rate (counter-clockwise +), rad/s")
@click.option("--mode", type=click.Choice(["walk", "stand", "sit"]), default="walk", help="what the robot should do")
@click.option("--estop", is_flag=True, help="emergency stop: torque off, latched until --reset")
@click.option("--reset", is_flag=True, help="clear a latched e-stop or fault (stands up again)")
@click.option("--duration", type=float, default=0.0, help="keep sending at 25 Hz for this long")
@click.pass_obj
def teleop_send(link, vx, vy, wz, mode, estop, reset, duration):
    """Send one command (or a stream for --duration seconds) and print the status reply."""
    import time as _t
    sender = link.sender
    end = _t.monotonic() + duration
    while True:
        sender.send(vx=vx, vy=vy, wz=wz, mode=mode, estop=estop, reset=reset)
        st = sender.poll_status(0.2 if duration == 0 else 0.0)
        if _t.monotonic() >= end:
            break
        _t.sleep(0.04)
    st = sender.poll_status(0.2) or st
    if sender.last_nack and (st is None or sender.last_nack.get("nack") == sender.seq):
        click.echo(json.dumps(sender.last_nack))
        sys.exit(1)
    click.echo(json.dumps(st) if st else "no status reply (is the daemon running and teleop enabled?)")
    sys.exit(0 if st else 1)


@teleop.command("gamepad")
@click.option("--device", default=None, help="/dev/input/eventN (default: the first gamepad)")
@click.pass_obj
def teleop_gamepad(link, device):
    """Drive with a gamepad (evdev): left stick vx/vy, right stick wz, hold A as deadman."""
    from ..teleop.gamepad import run as run_gamepad
    sender = link.sender
    try:
        run_gamepad(sender, device, echo=click.echo)
    except RuntimeError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        sender.send(mode="stand")
