"""``bench ...``: the performance benchmarks."""

from __future__ import annotations

import json

import click

from .base import _load, config_option, main



@main.group()
def bench():
    """Benchmarks for the performance targets (figures, not pass/fail)."""


def _emit(module, report: dict, as_json: bool) -> None:
    click.echo(json.dumps(report, indent=2) if as_json else module.report(report))


@bench.command("bus")
@config_option
@click.option("--ticks", type=click.IntRange(1), default=300, help="bus ticks to time")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_bus(config_path, ticks, as_json):
    """One tick of servo I/O on the simulated buses with realistic timing, vs the model and the SDK."""
    from ..bench import bus as b
    r = b.run(_load(config_path), ticks)
    _emit(b, r, as_json)


@bench.command("loop")
@config_option
@click.option("--seconds", type=float, default=10.0, help="measuring time, s")
@click.option("--pty/--in-process", default=True, show_default=True,
              help="servos in sim-bus processes over ptys, or emulated in this process on sim:// ports")
@click.option("--sweep-seconds", type=float, default=5.0, help="real-time run per rate of the sweep")
@click.option("--fifo", type=int, default=0, help="SCHED_FIFO priority for the real-time runs, as the systemd "
              "unit gives the daemon (the emulators get it + 10); 0: SCHED_OTHER")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_loop(config_path, seconds, pty, sweep_seconds, fifo, as_json):
    """Control-loop CPU by phase, lateness at 50 Hz, and the highest rate sustained in real time vs the bus model."""
    from ..bench import loop as b
    r = b.run(_load(config_path), seconds, pty, sweep_seconds, fifo)
    _emit(b, r, as_json)


@bench.command("imu")
@config_option
@click.option("--transport", type=click.Choice(["smbus", "bridge"]), default="smbus", show_default=True,
              help="bridge: through the UNO Q MCU (simulated router and 115200-baud link)")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_imu(config_path, transport, as_json):
    """IMU read + filter CPU per control tick (FIFO mode)."""
    from ..bench import imu as b
    r = b.run(_load(config_path), transport=transport)
    _emit(b, r, as_json)


@bench.command("walk")
@config_option
@click.option("--seconds", type=click.FloatRange(0.5), default=10.0,
              help="measuring window per commanded speed, s")
@click.option("--trials", type=click.IntRange(1, 100), default=1, help="runs per commanded speed (seeds sim.seed + k)")
@click.option("--randomize", is_flag=True, help="each run a seeded draw of the paper's domain randomization")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_walk(config_path, seconds, trials, randomize, as_json):
    """The paper's flat-terrain protocol on the physics model, on the simulated clock: speed, tracking,
    CoT, torque saturation, standing power, upright from the body's tilt and height, real-time factor;
    with --trials/--randomize the spread of speed, CoT and falls (needs the physics extra)."""
    from ..bench import walk as b
    r = b.run(_load(config_path), seconds, trials=trials, randomize=randomize)
    _emit(b, r, as_json)


@bench.command("paper")
@config_option
@click.option("--seconds", type=click.FloatRange(0.5), default=8.0, help="measuring window per condition, s")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_paper(config_path, seconds, as_json):
    """The paper's simulated tables next to the paper's numbers, on the simulated clock: flat speed and
    CoT at 0.2/0.35/0.5 m/s, standing power sprung and unsprung at the five payloads, the 15 deg slope
    and the 2 cm step (needs the physics extra)."""
    from ..bench import paper as b
    r = b.run(_load(config_path), seconds)
    _emit(b, r, as_json)


@bench.command("log")
@config_option
@click.option("--seconds", type=click.FloatRange(0.5), default=20.0, help="measuring time, s")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_log(config_path, seconds, as_json):
    """Logging cost per tick in the loop thread, and bytes per hour."""
    from ..bench import log as b
    r = b.run(_load(config_path), seconds)
    _emit(b, r, as_json)


@bench.command("teleop")
@config_option
@click.option("--seconds", type=float, default=6.0, help="per phase (no flood, 1 address, 2048 addresses)")
@click.option("--flood-processes", type=click.IntRange(1, 8), default=2)
@click.option("--flood-nice", type=click.IntRange(0, 19), default=0, help="the flood processes' nice value")
@click.option("--fifo", type=click.IntRange(0, 99), default=0,
              help="run the loop SCHED_FIFO at this priority, as the systemd unit does (needs permission)")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_teleop(config_path, seconds, flood_processes, flood_nice, fifo, as_json):
    """Loop lateness and overruns at 50 Hz, and the operator's acks, under a loopback datagram flood."""
    from ..bench import teleop as b
    r = b.run(_load(config_path), seconds, flood_processes, fifo, flood_nice)
    _emit(b, r, as_json)


@bench.command("live")
@config_option
@click.option("--seconds", type=float, default=40.0, help="measured time, in alternating on/off blocks")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_live(config_path, seconds, as_json):
    """The live view's cost to the loop: lateness and CPU per tick, server fed + client vs not, one run."""
    from ..bench import live as b
    r = b.run(_load(config_path), seconds)
    _emit(b, r, as_json)


@bench.command("daemon")
@config_option
@click.option("--seconds", type=float, default=10.0, help="measuring window per run, once walking")
@click.option("--rate", "rate_hz", type=float, default=50.0, help="control rate, Hz")
@click.option("--repeat", type=int, default=1, help="runs of each case (3 for min/median/max)")
@click.option("--no-baseline", is_flag=True, help="skip the scservo_sdk baseline")
@click.option("--fifo", type=int, default=0, help="the daemon asks for SCHED_FIFO at this priority (as the "
              "systemd unit sets it), the emulators get it + 10; 0: SCHED_OTHER")
@click.option("--pin/--no-pin", default=None, help="the daemon and the SDK baseline on the last CPU, the "
              "emulators on the others (on the robot the servos are hardware); default: with 4 CPUs or more "
              "(on 2, the emulators crowd one CPU and answer late)")
@click.option("--profile", type=click.Choice(["default", "worst"]), default=None,
              help="the emulators' sim.profile (worst: real parts' timing; servo prepare runs on them first); "
                   "default: the config's")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_daemon(config_path, seconds, rate_hz, repeat, no_baseline, fifo, pin, profile, as_json):
    """The whole daemon (the real CLI on sim-bus ptys, teleop and logging on, then off) measured from
    /proc, next to a naive scservo_sdk program doing the bus work."""
    from ..bench import daemon as b
    r = b.run(_load(config_path), seconds, rate_hz, max(1, repeat), not no_baseline, fifo, pin, profile)  # BenchError: the daemon did not come up (one line)
    _emit(b, r, as_json)


@bench.command("instructions")
@config_option
@click.option("--rate", "rate_hz", type=float, default=50.0, help="control rate, Hz")
@click.option("--scale", type=click.FloatRange(1.0), default=10.0, show_default=True,
              help="the counted daemon runs a replica at rate/scale, its inputs slowed alike (valgrind is ~20x slower)")
@click.option("--ticks", type=click.IntRange(10), default=300, show_default=True,
              help="ticks between the short and the long run (300: the pair's spread about 1 %)")
@click.option("--repeat", type=click.IntRange(1), default=1, help="pairs of runs per case (2: the spread)")
@click.option("--fifo", type=click.IntRange(0, 98), default=50, show_default=True,
              help="SCHED_FIFO priority of the daemon (emulators + 10) where permitted; 0: SCHED_OTHER")
@click.option("--logging-off/--no-logging-off", default=True, help="also count with logging off")
@click.option("--syscall-seconds", type=click.FloatRange(1.0), default=10.0, show_default=True,
              help="strace window per run, real time at --rate")
@click.option("--tool", type=click.Choice(["cachegrind", "callgrind"]), default="cachegrind", show_default=True,
              help="callgrind: slower, its per-function profile kept (callgrind_annotate)")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON")
def bench_instructions(config_path, rate_hz, scale, ticks, repeat, fifo, logging_off, syscall_seconds, tool, as_json):
    """Instructions per tick of the daemon's process (valgrind, long minus short run, no PMU needed) and
    syscalls per tick (strace), with a Cortex-A53 range."""
    from ..bench import instructions as b
    r = b.run(_load(config_path), rate_hz, scale, ticks, repeat, fifo, logging_off, syscall_seconds, tool)
    _emit(b, r, as_json)
