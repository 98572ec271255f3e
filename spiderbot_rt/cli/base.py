"""The root group and what every command group shares: config loading, option lists, errors.

Errors: a ``SpiderbotError`` (and click's own usage errors) become one ``error: ...`` line and exit 2;
an ``OSError`` (a file the user named) too; anything else is a bug: one ``internal error`` line that
names the file holding the traceback, exit 1.
"""

from __future__ import annotations

import contextlib
import datetime
import math
import os
import signal
import sys
import threading
import traceback

import click

from ..errors import SpiderbotError

CONTEXT_SETTINGS = {"show_default": True, "help_option_names": ["-h", "--help"], "max_content_width": 100}


def _load(config_path: str | None):
    from ..robot.calibration import load_robot_config
    from ..robot.config import default_config_path
    return load_robot_config(config_path or default_config_path())


def crash_log_path() -> str:
    state = os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state")
    return os.path.join(state, "spiderbot", "internal-error.log")


def _write_crash_log(argv) -> str:
    path = crash_log_path()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "a") as f:
            f.write(f"--- {datetime.datetime.now().isoformat(timespec='seconds')} spiderbot-rt "
                    f"{' '.join(argv or [])}\n{traceback.format_exc()}\n")
        return path
    except OSError:  # no writable state directory: the traceback goes to stderr after all
        traceback.print_exc()
        return "stderr above"


def error_lines(e: BaseException) -> list[str]:
    """``error: ...`` once per problem the exception reports (one, except for multi-problem files)."""
    if isinstance(e, OSError) and not isinstance(e, SpiderbotError):
        where = f"{e.filename}: " if e.filename else ""
        return [f"error: {where}{e.strerror or e}"]
    problems = getattr(e, "problems", None)
    if problems:  # a file with several bad keys: each is its own line
        return [f"error: {p}" for p in problems]
    text = " ".join(str(e).split()) or type(e).__name__  # one line, whatever a library put in the message
    return [f"error: {text}"]


class _Group(click.Group):
    """The root group: every way a command can end is mapped to a line and an exit code here."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        argv = list(sys.argv[1:] if args is None else args)
        refuse_non_finite(self)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.Exit as e:
            sys.exit(e.exit_code)
        except click.Abort:
            click.echo("aborted", err=True)
            sys.exit(1)
        except click.ClickException as e:  # usage errors: one line, with where to look for help
            hint = f" (see '{e.ctx.command_path} --help')" if getattr(e, "ctx", None) else ""
            click.echo(f"error: {e.format_message()}{hint}", err=True)
            sys.exit(2 if e.exit_code in (1, 2) else e.exit_code)
        except (SpiderbotError, OSError) as e:
            for line in error_lines(e):
                click.echo(line, err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            sys.exit(130)
        except Exception as e:
            where = _write_crash_log(argv)
            click.echo(f"internal error: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
                       f"(a bug: traceback in {where})", err=True)
            sys.exit(getattr(e, "spiderbot_exit_code", 1))   # `run`: 6 when its torque off is unverified
        sys.exit(rv if isinstance(rv, int) else 0)


_FINITE_TYPES: dict = {}


def _finite_type(cls):
    """``cls`` (click's FloatParamType or a subclass, e.g. FloatRange) that also refuses NaN and
    infinities: a comparison with NaN is always false, so a range check alone lets it through."""
    if cls not in _FINITE_TYPES:
        def convert(self, value, param, ctx):
            v = super(finite, self).convert(value, param, ctx)
            if isinstance(v, float) and not math.isfinite(v):
                self.fail(f"{value!r} is not a finite number", param, ctx)
            return v
        finite = type(f"Finite{cls.__name__}", (cls,), {"convert": convert})
        _FINITE_TYPES[cls] = finite
    return _FINITE_TYPES[cls]


def refuse_non_finite(command) -> None:
    """Every float option and argument of every command under ``command``: nan and inf are refused as a
    usage error (one line, exit 2). Applied once when the CLI starts, so a new option cannot forget it."""
    stack = [command]
    while stack:
        cmd = stack.pop()
        for p in cmd.params:
            t = p.type
            if isinstance(t, click.types.FloatParamType) and type(t) not in _FINITE_TYPES.values():
                t.__class__ = _finite_type(type(t))
            elif isinstance(t, click.Tuple):
                for sub in t.types:
                    if isinstance(sub, click.types.FloatParamType) and type(sub) not in _FINITE_TYPES.values():
                        sub.__class__ = _finite_type(type(sub))
        stack.extend(getattr(cmd, "commands", {}).values())


@click.group(cls=_Group, context_settings=CONTEXT_SETTINGS)
@click.version_option(package_name="spiderbot_rt")
def main():
    """Spiderbot onboard runtime: servo buses, IMU, ONNX policy at 50 Hz, teleop, logs."""


config_option = click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
                             show_default=False,
                             help="robot description YAML (default: $SPIDERBOT_CONFIG, "
                                  "/etc/spiderbot/spiderbot.yaml, or the packaged config)")
sim_option = click.option("--sim", is_flag=True,
                          help="use the simulated robot: the whole description switched to its simulated "
                               "counterpart (also implied by a config whose ports are sim://)")
json_option = click.option("--json", "as_json", is_flag=True, help="print the report as JSON")


def _wait_for_signal() -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass


@contextlib.contextmanager
def _bus_session(config, port: str | None, bus_name: str | None, baud: int | None, servos: dict | None = None,
                 sim: bool = False):
    """A bus for one command (--port, or the configured --bus), closed however the command ends."""
    from .. import runtime
    with runtime.open_io(config, sim=sim, imu=False) as io:
        yield io.bus(bus_name, port, baud, servos)


def _model_arg(config, model_name: str | None, sid: int, port_bus: str | None):
    from ..feetech.tables import model_by_name
    if model_name:
        try:
            return model_by_name(model_name)
        except KeyError as e:
            raise click.BadParameter(str(e.args[0]), param_hint="--model") from None
    for j in config.joints.values():
        if j.id == sid and (port_bus is None or j.bus == port_bus):
            return j.model
    raise click.BadParameter(f"ID {sid} is not in the config: pass --model sc15|st3215")


bus_options = [
    click.option("--port", default=None, show_default=False,
                 help="serial port or sim://NAME (default: the configured bus's port)"),
    click.option("--bus", "bus_name", default=None, show_default=False,
                 help="configured bus name (default: the first bus)"),
    click.option("--baud", type=click.IntRange(1), default=None, show_default=False,
                 help="baud rate (default: the configured bus's)"),
    sim_option,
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
        bauds = [int(b) for b in baud_opt.split(",")]
    except ValueError:
        raise click.BadParameter("a baud, a comma-separated list, or 'all'", param_hint="--baud") from None
    bad = [b for b in bauds if b not in BAUD_CODES.values()]
    if bad:
        raise click.BadParameter(f"{bad[0]} is not a Feetech baud ({', '.join(map(str, BAUD_CODES.values()))})",
                                 param_hint="--baud")
    return bauds


def id_range(text: str) -> range:
    """'5', '0-20' -> a range of servo IDs, checked against 0..253."""
    from ..feetech.tables import MAX_ID
    lo, _, hi = text.partition("-")
    try:
        r = range(int(lo), int(hi or lo) + 1)
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected an ID or a range like 0-20", param_hint="--ids") from None
    if not r or r.start < 0 or r.stop - 1 > MAX_ID:
        raise click.BadParameter(f"{text!r}: IDs are 0..{MAX_ID}, low-high", param_hint="--ids")
    return r
