"""``run``: the daemon in the foreground."""

from __future__ import annotations

import sys

import click

from .base import _load, config_option, main



def _status_line(loop) -> str:
    st = loop.stats
    late = st.lateness_ns[-50:]
    rate = 1e9 / loop.period_ns
    p99 = (sorted(late)[int(0.99 * (len(late) - 1))] / 1e6) if late else 0.0
    bat = f"{loop.battery_v:.2f} V" if loop.battery_v == loop.battery_v else "-"
    c = loop.last_command
    return (f"\r{loop.state.value:9s} tick {loop.tick:6d}  {rate:.0f} Hz  late p99 {p99:5.2f} ms  "
            f"overruns {st.overruns}  battery {bat}  cmd {c.vx:+.2f} {c.vy:+.2f} {c.wz:+.2f}   ")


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
def run(config_path, sim, policy_path, duration, log_dir, no_log, vx, vy, wz, no_teleop, quiet):
    """Run the 50 Hz control loop: stand up, walk on commands, shut down on SIGINT/SIGTERM."""
    from .. import daemon
    config = _load(config_path)
    summary = daemon.run(config, sim=sim, policy_path=policy_path, duration=duration, log_dir=log_dir,
                         record=not no_log, fixed=(vx, vy, wz), teleop=not no_teleop,
                         status=None if quiet or not sys.stderr.isatty() else
                         (lambda loop: click.echo(_status_line(loop), nl=False, err=True)))
    click.echo("", err=True)
    click.echo(daemon.format_summary(summary))
    sys.exit(0 if summary["final_state"] == "SHUTDOWN" and not summary["crashed"] else 1)
