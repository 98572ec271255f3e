"""``log ...`` and ``replay ...``: recover, inspect, re-run and plot MCAP session logs."""

from __future__ import annotations

import json
import sys

import click

from .base import _load, config_option, main



@main.group("log")
def log_group():
    """MCAP session logs."""


@log_group.command("recover")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", default=None, help="default: FILE with .recovered.mcap")
def log_recover(file, output):
    """Rebuild an unfinished (killed) log into a valid, indexed MCAP file."""
    from ..logs.replay import recover
    out = output or file.rsplit(".mcap", 1)[0] + ".recovered.mcap"
    r = recover(file, out)
    click.echo(f"{r['messages']} messages -> {out}{' (torn tail dropped)' if r['truncated'] else ''}")


@main.group()
def replay():
    """Inspect and re-run logged sessions."""


@replay.command("info")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True)
def replay_info(file, as_json):
    """Duration, ticks, achieved rate, overruns, faults, and the timeline of states."""
    from ..logs.replay import info
    r = info(file)
    if as_json:
        click.echo(json.dumps(r, indent=2))
        return
    click.echo(f"{file}: {r['duration_s']:.1f} s, {r['ticks']} ticks, {r['rate_hz']:.2f} Hz, "
               f"{r['overruns']} overruns, lateness p50/p99 {r['lateness_ms_p50']} / {r['lateness_ms_p99']} ms")
    for tick, a, b, why in r["states"]:
        click.echo(f"  tick {tick:6d}: {a} -> {b} ({why})")
    click.echo("messages: " + ", ".join(f"{k} {v}" for k, v in sorted(r["messages"].items())))
    if r["faults"]:
        click.echo("faults: " + "; ".join(r["faults"]))


@replay.command("policy")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--policy", "policy_path", default=None, help="the new export to compare (default: the logged one)")
@config_option
def replay_policy(file, policy_path, config_path):
    """Re-run a policy on the logged observations; report per-joint action divergence."""
    from .. import runtime as rtm
    from ..logs.replay import metadata, policy_divergence
    config = _load(config_path)
    path = policy_path or metadata(file).get("session", {}).get("policy_file")
    r = policy_divergence(file, rtm.load_policy(config, path),
                          progress=lambda i: click.echo(f"\r{i} observations", nl=False, err=True))
    click.echo("", err=True)
    click.echo(f"{r['steps']} steps; max |diff| {r.get('overall_max', 0):.6f}")
    for j, v in r["max_abs"].items():
        click.echo(f"  {j:10s} max {v:.6f}  mean {r['mean_abs'][j]:.6f}")


@replay.command("sim")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@config_option
@click.option("--rate", type=float, default=1.0, help="playback speed (ros2 bag play -r)")
@click.option("--start-offset", type=float, default=0.0, help="seconds into the log to start from")
@click.option("--realtime", is_flag=True, help="run in real time (default: simulated clock, fast)")
@click.option("--log-dir", default=None, type=click.Path(file_okay=False), help="record the replayed run")
def replay_sim_cmd(file, config_path, rate, start_offset, realtime, log_dir):
    """Drive the simulated robot with the logged commands through the real loop."""
    from ..daemon import format_summary
    from ..logs.replay_sim import replay_sim
    config = _load(config_path)
    with click.progressbar(length=100, label="replaying", file=sys.stderr) as bar:
        last = [0]

        def progress(i, n):
            pct = int(100 * i / max(1, n))
            bar.update(pct - last[0])
            last[0] = pct
        s = replay_sim(config, file, start_offset_s=start_offset, rate=rate, realtime=realtime,
                       record_dir=log_dir, progress=progress)
    s["crashed"] = False
    click.echo(format_summary(s))


@replay.command("plot")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False))
def replay_plot(file, out_dir):
    """PNGs: commanded vs achieved proxies, joint targets vs positions, lateness, battery."""
    from ..logs.plots import plot
    try:
        for f in plot(file, out_dir):
            click.echo(f)
    except RuntimeError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)


@replay.command("export")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--csv", "csv_dir", required=True, type=click.Path(file_okay=False))
@click.option("--topics", default=None, help="comma-separated, e.g. /command,/timing")
def replay_export(file, csv_dir, topics):
    """Write one CSV per topic."""
    from ..logs.replay import export_csv
    for f in export_csv(file, csv_dir, topics.split(",") if topics else None):
        click.echo(f)
