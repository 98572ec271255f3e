"""``bench ...``: the performance benchmarks."""

from __future__ import annotations

import json

import click

from .base import _load, config_option, main



@main.group()
def bench():
    """Benchmarks for the performance targets (figures, not pass/fail)."""


@bench.command("bus")
@config_option
@click.option("--ticks", type=int, default=300)
@click.option("--json", "as_json", is_flag=True)
def bench_bus(config_path, ticks, as_json):
    """One tick of servo I/O on the simulated buses with realistic timing, vs the model and the SDK."""
    from ..bench import bus as b
    r = b.run(_load(config_path), ticks)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))


@bench.command("loop")
@config_option
@click.option("--seconds", type=float, default=10.0)
@click.option("--pty", is_flag=True, help="emulate the servos in sim-bus processes over ptys")
@click.option("--json", "as_json", is_flag=True)
def bench_loop(config_path, seconds, pty, as_json):
    """Control-loop CPU by phase, lateness at 50 Hz, and the highest sustained rate vs the bus model."""
    from ..bench import loop as b
    r = b.run(_load(config_path), seconds, pty)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))


@bench.command("imu")
@config_option
@click.option("--transport", type=click.Choice(["smbus", "bridge"]), default="smbus", show_default=True,
              help="bridge: through the UNO Q MCU (simulated router and 115200-baud link)")
@click.option("--json", "as_json", is_flag=True)
def bench_imu(config_path, transport, as_json):
    """IMU read + filter CPU per control tick (FIFO mode)."""
    from ..bench import imu as b
    r = b.run(_load(config_path), transport=transport)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))


@bench.command("log")
@config_option
@click.option("--seconds", type=float, default=20.0)
@click.option("--json", "as_json", is_flag=True)
def bench_log(config_path, seconds, as_json):
    """Logging cost per tick in the loop thread, and bytes per hour."""
    from ..bench import logging as b
    r = b.run(_load(config_path), seconds)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))
