"""``run``: the daemon in the foreground."""

from __future__ import annotations

import errno
import json
import math
import sys

import click

from ..errors import SetupRefused
from .base import _load, config_option, json_option, main, sim_option

STATUS_WIDTH = 79  # an 80-column terminal: the cursor's column stays free so the line never wraps


def status_line(state: str, tick: int, rate_hz: float, late_p99_ms: float, overruns: int, battery_v: float,
                vx: float, vy: float, wz: float) -> str:
    """One line that fits 80 columns, e.g.
    ``RUNNING  t 12345  50 Hz  p99  1.23 ms  ovr 0  8.12 V  cmd +0.20 +0.00 +0.00``."""
    bat = f"{battery_v:4.2f} V" if math.isfinite(battery_v) else "   - V"
    line = (f"{state[:8]:8s} t{tick:7d} {rate_hz:3.0f} Hz  p99 {late_p99_ms:5.2f} ms  ovr {overruns:<4d} "
            f"{bat}  cmd {vx:+.2f} {vy:+.2f} {wz:+.2f}")
    return line[:STATUS_WIDTH]

def _finite(ctx, param, value):
    """click's FloatRange lets NaN through (every comparison with NaN is false): refuse it, and inf."""
    if value is not None and not math.isfinite(value):
        raise click.BadParameter(f"{value} is not a finite number", ctx=ctx, param=param)
    return value


class StatusLine:
    """The terminal's live status line, redrawn twice a second from the tick records."""

    def __init__(self, rate_hz: float, every: int = 25):
        self.every = every
        self.rate_hz = rate_hz
        self.late: list[int] = []

    def on_tick(self, r) -> None:
        self.late.append(r.lateness_ns)
        if r.tick % self.every:
            return
        late, self.late = sorted(self.late), []
        p99 = late[int(0.99 * (len(late) - 1))] / 1e6 if late else 0.0
        c = r.command
        click.echo("\r" + status_line(r.state, r.tick, self.rate_hz, p99, r.overruns, r.battery_v,
                                       c.vx, c.vy, c.wz) + "\x1b[K", nl=False, err=True)


def _physics_option(ctx, param, value):
    """``--physics``: the MuJoCo world for this run (sim.world: physics); implies --sim."""
    if value:
        from ..sim.world import check_world, force_world
        force_world("physics")
        ctx.default_map = {**(ctx.default_map or {}), "sim": True}
        if "config_path" in ctx.params:   # --config came first: check the model now, before anything starts
            check_world(_load(ctx.params["config_path"]))
    return value


# above @main.command() so this hunk stays apart from the option list other branches edit
@click.option("--physics", is_flag=True, expose_value=False, callback=_physics_option,
              help="with --sim: the MuJoCo physics world (sim.world: physics; extra `physics`)")
@main.command()
@config_option
@sim_option
@click.option("--policy", "policy_path", default=None, type=click.Path(dir_okay=False), show_default=False,
              help="ONNX policy (default: policy.file from the config)")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=None, show_default=False,
              callback=lambda c, p, v: _finite(c, p, v),
              help="seconds, then a graceful shutdown (default: until SIGINT/SIGTERM)")
@click.option("--log-dir", default=None, type=click.Path(file_okay=False), show_default=False,
              help="MCAP session logs here (default: logging.dir from the config)")
@click.option("--no-log", is_flag=True, help="do not record an MCAP log")
@click.option("--vx", type=float, default=0.0, callback=lambda c, p, v: _finite(c, p, v),
              help="fixed forward command when teleop is off, m/s (within the policy's trained range, see `policy inspect`)")
@click.option("--vy", type=float, default=0.0, callback=lambda c, p, v: _finite(c, p, v),
              help="fixed sideways (left) command when teleop is off, m/s (within the policy's trained range, see `policy inspect`)")
@click.option("--wz", type=float, default=0.0, callback=lambda c, p, v: _finite(c, p, v),
              help="fixed yaw-rate (turn left) command when teleop is off, rad/s (within the policy's trained range, see `policy inspect`)")
@click.option("--no-teleop", is_flag=True, help="ignore UDP teleop; use the fixed command")
@click.option("--quiet", is_flag=True, help="no live status line")
@click.option("--inject", "inject", multiple=True, metavar="'TIME TARGET FAULT [VALUE]'",
              help="simulator only: script a fault, e.g. --inject '5s FL_coxa no_reply' (repeatable), or "
                   "a YAML scenario file (the README lists the faults)")
@click.option("--clock", "clock_kind", type=click.Choice(["real", "sim"]), default="real", show_default=True,
              help="sim: the simulated robot on a simulated clock, as fast as the CPU allows and the same "
                   "for a seed (no teleop, fleet or live view; only with --sim)")
@click.option("--seed", type=click.IntRange(min=0), default=None, show_default=False,
              help="the simulator's random seed (default: sim.seed from the config)")
@click.option("--live", is_flag=True, help="serve the live view (Foxglove WebSocket; extra 'live')")
@click.option("--live-port", type=click.IntRange(0, 65535), default=8765, show_default=True,
              help="the live view's TCP port (0: any free port)")
@click.option("--live-host", default="127.0.0.1", show_default=True,
              help="address the live view binds to (loopback unless you choose otherwise)")
@json_option
def run(config_path, sim, policy_path, duration, log_dir, no_log, vx, vy, wz, no_teleop, quiet, inject, clock_kind,
        seed, live, live_port, live_host, as_json):
    """Run the 50 Hz control loop: stand up, walk on commands, shut down on SIGINT/SIGTERM.

    Exit code: 0 clean, 3 ended latched in FAULT, 4 ended latched in ESTOP, 5 ended by the watchdog,
    6 the final torque off was not verified on every servo (whatever else happened), 2 refused to start,
    1 internal error."""
    from .. import daemon
    from ..control.loop import exit_code
    from .. import runtime
    config = _load(config_path)
    scenario = None
    clock = None
    if clock_kind == "sim" or seed is not None:
        if not runtime.is_simulated(config, sim):
            raise SetupRefused(f"{'--clock sim' if clock_kind == 'sim' else '--seed'} is for the simulated robot "
                               "(add --sim); real hardware runs in real time")
        if seed is not None:
            import dataclasses
            config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, seed=seed))
    if clock_kind == "sim":
        if live:
            raise SetupRefused("--live streams in wall time: not with --clock sim")
        if duration is None and sys.stdin.isatty() and not quiet:
            click.echo("note: --clock sim without --duration runs until Ctrl-C, much faster than real time",
                       err=True)
        from ..timebase import SimClock
        clock = SimClock()
        no_teleop = True   # datagrams arrive in wall time: a session many times faster cannot be steered
    if inject:
        from ..sim.scenario import parse
        if not runtime.is_simulated(config, sim):
            raise SetupRefused("--inject scripts faults into the simulator: add --sim")
        scenario = parse(inject, config)
    try:
        summary = daemon.run(config, daemon.RunOptions(
            sim=sim, policy_path=policy_path, duration=duration, log_dir=log_dir, record=not no_log,
            fixed=(vx, vy, wz), teleop=not no_teleop,
            status=None if quiet or as_json or not sys.stderr.isatty() else StatusLine(config.control.rate_hz),
            inject=scenario, clock=clock, live=(live_host, live_port) if live else None))
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            t = config.teleop
            raise SetupRefused(f"teleop UDP port {t.bind or '127.0.0.1'}:{t.port} is in use (another "
                               "spiderbot-rt running?): stop it, set teleop.port, or pass --no-teleop") from None
        raise
    if as_json:
        click.echo(json.dumps(summary, indent=2, default=str))
    else:
        click.echo("", err=True)
        click.echo(daemon.format_summary(summary))
    if summary.get("crashed"):
        sys.exit(1)
    sys.exit(exit_code(summary))
