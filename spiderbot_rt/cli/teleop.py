"""``teleop ...``: send commands to a running daemon."""

from __future__ import annotations

import json
import os
import sys

import click

from .base import config_option, main


class _Link:
    """What the subcommands share: the sender and the robot it is meant for."""

    def __init__(self, sender, robot):
        self.sender, self.robot = sender, robot


def _robot_name(config) -> str:
    """The name the daemon of this config checks datagrams against: fleet.name in a fleet, else robot."""
    return config.fleet.name if config.fleet.enabled else config.robot


@main.group(invoke_without_command=True)
@config_option
@click.option("--host", default="127.0.0.1", help="the robot's address")
@click.option("--port", type=click.IntRange(1, 65535), default=None, help="default: teleop.port")
@click.option("--key", "key_file", default=None, type=click.Path(dir_okay=False),
              help="this operator's key (teleop keygen), or the shared HMAC key (default: teleop.key_file)")
@click.option("--id", "sender_id", default="", help="this operator's identity (default: the host name)")
@click.option("--robot", default=None, help="the robot's name, signed into every command (\"to\"); any other "
              "robot refuses them (default: the config's fleet.name in a fleet, else robot)")
@click.option("--rate", type=float, default=25.0, help="send rate, 20..50 Hz")
@click.option("--hold", "hold_s", type=float, default=1.0, show_default=True,
              help="hold-to-drive: back to zero and stand after this many seconds without a key (0: sticky keys)")
@click.option("--console/--no-console", "console", default=None,
              help="through the robot's console socket (a daemon without a key: the way to drive and reset "
                   "on the robot itself); default: when there is no key, the host is this machine and this "
                   "user may write to the socket")
@click.pass_context
def teleop(ctx, config_path, host, port, key_file, sender_id, robot, rate, hold_s, console):
    """Keyboard teleop: WASD vx/vy, Q/E wz, space stand, c sit, x e-stop, r reset."""
    if ctx.invoked_subcommand == "keygen":
        return  # needs neither a robot nor a config
    from ..robot.config import default_config_path, load_config
    from ..teleop.client import Sender, keyboard
    from ..teleop.wire import ID_RE, load_key
    path = config_path or default_config_path()
    config = load_config(path)
    port = port or config.teleop.port
    key_file = key_file or (config.resolve(config.teleop.key_file) if config.teleop.key_file else None)
    if sender_id and not ID_RE.match(sender_id):
        raise click.BadParameter("1..32 characters of A-Z a-z 0-9 . _ -", param_hint="--id")
    robot = robot or _robot_name(config)
    from ..teleop.wire import TO_RE
    if not TO_RE.match(robot):
        raise click.BadParameter("1..64 characters of A-Z a-z 0-9 _ -", param_hint="--robot")
    from ..teleop.server import LOOPBACK, console_path
    sock_path = console_path(config.teleop)
    if console is None:  # unkeyed UDP takes only e-stops: on the robot itself, the console drives
        console = not key_file and host in LOOPBACK and os.access(sock_path, os.W_OK)
    elif console and not os.path.exists(sock_path):
        click.echo(f"error: no console socket at {sock_path} (is the daemon of this config running, without "
                   "a key? teleop.console_socket sets where)", err=True)
        sys.exit(2)
    try:
        sender = Sender(host, port, load_key(key_file) if key_file else None, sender_id, robot,
                        console=sock_path if console else None)
    except OSError as e:
        click.echo(f"error: {sock_path}: {e.strerror or e}", err=True)
        sys.exit(2)
    ctx.obj = _Link(sender, robot)
    if ctx.invoked_subcommand is None:
        if not 20 <= rate <= 50:
            raise click.BadParameter("rate must be 20..50 Hz", param_hint="--rate")
        from ..teleop.client import RobotMismatch
        if not sys.stdin.isatty():
            click.echo("error: the keyboard teleop needs a terminal (use `teleop send` in scripts)", err=True)
            sys.exit(2)
        try:
            if not 0 <= hold_s <= 60:
                raise click.BadParameter("0..60 s", param_hint="--hold")
            keyboard(ctx.obj.sender, rate, expect_robot=robot, hold_s=hold_s)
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
    for note in sender.notes:  # a console e-stop that went over UDP instead (or by no way at all)
        click.echo(note, err=True)
    if sender.estop_lost:
        sys.exit(1)
    if sender.last_nack and (st is None or sender.last_nack.get("nack") == sender.seq):
        click.echo(json.dumps(sender.last_nack))
        nack = sender.last_nack
        if nack.get("reason") == "clock_window" and isinstance(nack.get("skew_s"), (int, float)):
            ahead = "ahead of" if nack["skew_s"] > 0 else "behind"
            whose = "the robot's clock is not synchronised" if nack.get("clock") == "robot" else \
                "the robot's clock is synchronised: this machine's clock is wrong"
            click.echo(f"clock window: this machine is {abs(nack['skew_s']):.1f} s {ahead} the robot ({whose})",
                       err=True)
        sys.exit(1)
    if (estop or reset) and st is not None and st.get("ack") == sender.seq:
        # the status from after the loop took it (it arrives as a second reply), not from before
        field = "last_estop" if estop else "last_reset"
        end = _t.monotonic() + 1.0
        while st.get(field) != sender.seq and _t.monotonic() < end:
            st = sender.poll_status(max(0.0, end - _t.monotonic())) or st
        if st.get(field) != sender.seq:
            click.echo(json.dumps(st))
            click.echo(f"the robot accepted it but its loop did not take it within 1 s ({field} is "
                       f"{st.get(field)})", err=True)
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


@teleop.command("keygen")
@click.option("--id", "kid", required=True, help="the key's id (1..32 of A-Z a-z 0-9 . _ -), e.g. the operator's name")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="where to write the operator's private key (mode 600; it never goes on a robot)")
@click.option("--role", type=click.Choice(["observer", "operator", "supervisor"]), default="operator",
              show_default=True, help="what the key may do (observer: e-stop only; supervisor: reset anyone's e-stop)")
@click.option("--table", type=click.Path(dir_okay=False), default=None,
              help="also add its public key to this robot key table (teleop.keys_file)")
def teleop_keygen(kid, out, role, table):
    """Make an operator key: the private key for the operator, the public key for the robots' table."""
    from ..teleop.keys import add_to_table, write_operator_key
    from ..teleop.wire import TeleopError
    try:
        pub = write_operator_key(out, kid)
        line = f"{kid} {role} {pub}"
        if table:
            add_to_table(table, kid, role, pub)
    except TeleopError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    click.echo(f"wrote {out} (private, mode 600: give it to the operator, never to a robot)")
    click.echo(f"robot key table line: {line}")
    if table:
        click.echo(f"added to {table}")
