"""The root group and what every command group shares: config loading, option lists, errors."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

import click

from ..yamlsrc import ConfigError


def _load(config_path: str | None):
    from ..robot.calibration import load_robot_config
    from ..robot.config import default_config_path
    return load_robot_config(config_path or default_config_path())


class _Group(click.Group):
    """Turn expected errors into one clear line and a non-zero exit instead of a traceback."""

    def invoke(self, ctx):
        from ..control.contract import ContractError
        from ..control.policy import PolicyError
        from ..feetech.errors import FeetechError
        from ..imu.mpu6050 import ImuError
        from ..robot.hardware import RobotError
        from ..robot.calibrate import CalibrationError
        from ..robot.setup import SetupError
        try:
            return super().invoke(ctx)
        except (ConfigError, FeetechError, RobotError, SetupError, ImuError, PolicyError, ContractError,
                CalibrationError) as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)
        except OSError as e:
            click.echo(f"error: {e.filename or ''}{': ' if e.filename else ''}{e.strerror or e}", err=True)
            sys.exit(2)


@click.group(cls=_Group)
@click.version_option(package_name="spiderbot_rt")
def main():
    """Spiderbot onboard runtime: servo buses, IMU, ONNX policy at 50 Hz, teleop, logs."""


config_option = click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
                             help="robot description YAML (default: $SPIDERBOT_CONFIG, "
                                  "/etc/spiderbot/spiderbot.yaml, or the packaged config)")


def _wait_for_signal() -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass



def _open_bus(config, port: str | None, bus_name: str | None, baud: int | None, servos: dict | None = None):
    """A FeetechBus on --port or on the configured --bus; sim:// ports get a simulated robot."""
    from ..feetech.bus import FeetechBus
    if port is None:
        name = bus_name or next(iter(config.buses))
        if name not in config.buses:
            raise click.BadParameter(f"no bus {name!r} in the config ({', '.join(config.buses)})")
        port = config.buses[name].port
        baud = baud or config.buses[name].baud
    world = None
    if port.startswith("sim://"):
        from ..sim.world import SimWorld
        from ..timebase import RealClock
        world = SimWorld(config, RealClock())
    return FeetechBus.open(port, baud or 1_000_000, servos or {}), world


@contextlib.contextmanager
def _bus_session(config, port: str | None, bus_name: str | None, baud: int | None, servos: dict | None = None):
    """A bus for one command, closed (with its simulated robot, for sim:// ports) however it ends."""
    bus, world = _open_bus(config, port, bus_name, baud, servos)
    try:
        yield bus
    finally:
        bus.close()
        if world:
            world.close()


def _model_arg(config, model_name: str | None, sid: int, port_bus: str | None):
    from ..feetech.tables import model_by_name
    if model_name:
        return model_by_name(model_name)
    for j in config.joints.values():
        if j.id == sid and (port_bus is None or j.bus == port_bus):
            return j.model
    raise click.BadParameter(f"ID {sid} is not in the config: pass --model sc15|st3215")


bus_options = [
    click.option("--port", default=None, help="serial port or sim://NAME (default: the configured bus)"),
    click.option("--bus", "bus_name", default=None, help="configured bus name"),
    click.option("--baud", type=int, default=None),
    config_option,
]


def _options(opts):
    """A decorator applying a shared list of click options, in order."""
    def decorate(f):
        for opt in reversed(opts):
            f = opt(f)
        return f
    return decorate


_with_bus_options = _options(bus_options)



def _confirm(lines: list[str], yes: bool, question: str = "Write these changes?", header: str = "") -> None:
    """Every command that writes shows what it will change and asks; --yes for scripts."""
    if not lines:
        click.echo("nothing to change")
        sys.exit(0)
    if header:
        click.echo(header)
    for line in lines:
        click.echo(line)
    if not yes and not click.confirm(question, default=False):
        click.echo("aborted, nothing written")
        sys.exit(1)


def _bauds(baud_opt: str | None, bus) -> list[int]:
    from ..feetech.tables import BAUD_CODES
    if baud_opt in (None, ""):
        return [bus.baud]
    if baud_opt == "all":
        return list(BAUD_CODES.values())
    try:
        return [int(b) for b in baud_opt.split(",")]
    except ValueError:
        raise click.BadParameter("a baud, a comma-separated list, or 'all'", param_hint="--baud")


