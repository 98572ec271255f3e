"""``run``: the daemon in the foreground."""

from __future__ import annotations

import sys

import click

from .base import _load, config_option, main



class StatusLine:
    """The terminal's live status line, redrawn twice a second from the tick records (under 80 columns)."""

    def __init__(self, every: int = 25):
        self.every = every
        self.late: list[int] = []

    def on_tick(self, r) -> None:
        self.late.append(r.lateness_ns)
        if r.tick % self.every:
            return
        late, self.late = sorted(self.late), []
        p99 = late[int(0.99 * (len(late) - 1))] / 1e6 if late else 0.0
        bat = f"{r.battery_v:4.2f}V" if r.battery_v == r.battery_v else "  -  "
        c = r.command
        click.echo(f"\r{r.state:9.9s} {r.tick:7d} late99 {p99:5.2f}ms ovr {r.overruns:<4d} {bat} "
                   f"cmd {c.vx:+.2f} {c.vy:+.2f} {c.wz:+.2f}", nl=False, err=True)


@main.command()
@config_option
@click.option("--sim", is_flag=True, help="run on the simulated robot (servos, IMU, battery)")
@click.option("--policy", "policy_path", default=None, type=click.Path(dir_okay=False),
              help="ONNX policy (default: policy.file from the config)")
@click.option("--duration", type=float, default=None, help="seconds, then a graceful shutdown")
@click.option("--log-dir", default=None, type=click.Path(file_okay=False), help="MCAP session logs here")
@click.option("--no-log", is_flag=True, help="do not record an MCAP log")
@click.option("--vx", type=float, default=0.0, help="fixed command when teleop is off")
@click.option("--vy", type=float, default=0.0)
@click.option("--wz", type=float, default=0.0)
@click.option("--no-teleop", is_flag=True, help="ignore UDP teleop; use the fixed command")
@click.option("--quiet", is_flag=True, help="no live status line")
@click.option("--inject", "inject", multiple=True, metavar="'TIME TARGET FAULT [VALUE]'",
              help="simulator only: script a fault, e.g. --inject '5s FL_coxa no_reply' (repeatable), or "
                   "a YAML scenario file; `spiderbot-rt faults` lists them")
def run(config_path, sim, policy_path, duration, log_dir, no_log, vx, vy, wz, no_teleop, quiet, inject):
    """Run the 50 Hz control loop: stand up, walk on commands, shut down on SIGINT/SIGTERM.

    Exit code: 0 clean, 3 ended latched in FAULT, 4 ended latched in ESTOP, 2 refused to start."""
    from .. import daemon
    from ..control.loop import EXIT_CODES
    config = _load(config_path)
    scenario = None
    if inject:
        from ..errors import SpiderbotError
        from ..sim.scenario import parse
        if not sim:
            raise SpiderbotError("--inject scripts faults into the simulator: add --sim")
        scenario = parse(inject, config)
    summary = daemon.run(config, sim=sim, policy_path=policy_path, duration=duration, log_dir=log_dir,
                         record=not no_log, fixed=(vx, vy, wz), teleop=not no_teleop,
                         status=None if quiet or not sys.stderr.isatty() else StatusLine(), inject=scenario)
    click.echo("", err=True)
    click.echo(daemon.format_summary(summary))
    if summary.get("crashed"):
        sys.exit(1)
    sys.exit(EXIT_CODES.get(summary.get("ended", "clean"), 1))
