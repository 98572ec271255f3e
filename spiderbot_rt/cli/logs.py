"""``log ...`` and ``replay ...``: recover, inspect, re-run and plot MCAP session logs."""

from __future__ import annotations

import json
import os
import sys
import tempfile

import click

from .base import _load, config_option, json_option, main

log_file = click.argument("file", type=click.Path(exists=True, dir_okay=False))


@main.group("log")
def log_group():
    """MCAP session logs."""


@log_group.command("recover")
@log_file
@click.option("-o", "--output", default=None, show_default=False, type=click.Path(dir_okay=False),
              help="the rebuilt file (default: FILE with .recovered.mcap)")
def log_recover(file, output):
    """Rebuild an unfinished (killed) log into a valid, indexed MCAP file."""
    from ..logs.replay import LogError, recover
    out = output or file.rsplit(".mcap", 1)[0] + ".recovered.mcap"
    r = recover(file, out)
    if r["messages"] == 0:
        os.unlink(out)
        raise LogError(f"{file}: no complete message to recover")
    click.echo(f"{r['messages']} messages -> {out}{' (torn tail dropped)' if r['truncated'] else ''}")


@main.group()
def replay():
    """Inspect and re-run logged sessions."""


@replay.command("info")
@log_file
@json_option
def replay_info(file, as_json):
    """Like 'ros2 bag info': start, end, size, topics, ticks, achieved rate, overruns, state timeline."""
    from ..logs.replay import format_info, info
    r = info(file)
    click.echo(json.dumps(r, indent=2) if as_json else format_info(r))


@replay.command("policy")
@log_file
@click.option("--policy", "policy_path", default=None, show_default=False,
              help="the new export to compare (default: the policy embedded in the log, else its logged path)")
@click.option("--threshold", type=click.FloatRange(0), default=1e-4,
              help="largest per-joint action difference (policy units) still called the same")
@config_option
@json_option
def replay_policy(file, policy_path, threshold, config_path, as_json):
    """Re-run a policy on the logged observations; verdict: same or diverged, against --threshold."""
    from .. import runtime
    from ..logs.replay import attachment, metadata, policy_divergence
    config = _load(config_path)
    tmp = None
    try:
        if policy_path is None:
            data = attachment(file)
            if data is not None:
                fd, tmp = tempfile.mkstemp(suffix=".onnx")
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                policy_path = tmp
            else:
                policy_path = metadata(file).get("session", {}).get("policy_file") or None
        policy = runtime.load_policy(config, policy_path)
        r = policy_divergence(file, policy, progress=None if as_json else
                              (lambda i: click.echo(f"\r{i} observations", nl=False, err=True)))
    finally:
        if tmp:
            os.unlink(tmp)
    r["threshold"] = threshold
    r["verdict"] = "no steps" if not r["steps"] else "same" if r["overall_max"] <= threshold else "diverged"
    if as_json:
        click.echo(json.dumps(r, indent=2))
    else:
        click.echo("", err=True)
        click.echo(f"{r['steps']} steps; max |diff| {r['overall_max']:.6f} (threshold {threshold:g}): "
                   f"{r['verdict'].upper()}")
        for j, v in r["max_abs"].items():
            click.echo(f"  {j:10s} max {v:.6f}  mean {r['mean_abs'][j]:.6f}{'  <-' if v > threshold else ''}")
    sys.exit(0 if r["verdict"] == "same" else 1)


@replay.command("sim")
@log_file
@config_option
@click.option("--rate", type=click.FloatRange(0.05, 20), default=1.0,
              help="playback speed with --realtime (ros2 bag play -r); the commands are replayed tick by tick")
@click.option("--start-offset", type=click.FloatRange(0), default=0.0, help="seconds into the log to start from")
@click.option("--realtime", is_flag=True, help="run in real time (default: simulated clock, fast)")
@click.option("--log-dir", default=None, type=click.Path(file_okay=False), show_default=False,
              help="record the replayed run here (a new file; default: not recorded)")
@json_option
def replay_sim_cmd(file, config_path, rate, start_offset, realtime, log_dir, as_json):
    """Drive the simulated robot with the logged commands (e-stops and resets included) through the real loop."""
    from ..daemon import format_summary
    from ..daemon import replay_sim
    config = _load(config_path)
    last = [0]

    def progress(i, n):
        pct = int(100 * i / max(1, n))
        if not as_json and pct != last[0]:
            click.echo(f"\rreplaying {pct:3d} %", nl=False, err=True)
            last[0] = pct
    s = replay_sim(config, file, start_offset_s=start_offset, rate=rate, realtime=realtime,
                   record_dir=log_dir, progress=progress)
    s["crashed"] = False
    if as_json:
        click.echo(json.dumps(s, indent=2, default=str))
    else:
        click.echo("", err=True)
        click.echo(format_summary(s))
        click.echo(f"replayed {s['replayed_estops']} e-stop(s), {s['replayed_resets']} reset(s)")


@replay.command("plot")
@log_file
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="directory for the PNGs")
def replay_plot(file, out_dir):
    """PNGs: command vs achieved, joint tracking and limits, tick timing vs budget, battery and power."""
    from ..logs.plots import plot
    for f in plot(file, out_dir):
        click.echo(f)


@replay.command("export")
@log_file
@click.option("--csv", "csv_dir", required=True, type=click.Path(file_okay=False), help="directory for the CSVs")
@click.option("--topics", default=None, show_default=False, help="comma-separated, e.g. /command,/timing (default: all)")
def replay_export(file, csv_dir, topics):
    """Write one CSV per topic."""
    from ..logs.replay import export_csv
    for f in export_csv(file, csv_dir, topics.split(",") if topics else None):
        click.echo(f)
