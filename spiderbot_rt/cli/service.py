"""``doctor`` and ``service ...``."""

from __future__ import annotations

import dataclasses
import json
import sys

import click

from .base import _load, config_option, json_option, main, sim_option


@main.command()
@config_option
@sim_option
@json_option
def doctor(config_path, sim, as_json):
    """Check ports, servos, IMU, policy, log directory, real-time permission and CPU governor."""
    from .. import runtime
    from ..service.doctor import FAIL, format_table, run_checks
    config = _load(config_path)
    with runtime.open_io(config, sim=sim, imu=False) as io:
        checks = run_checks(io.config, imu_bus=io.world.imu if io.world else None, sim=io.simulated,
                            clock=io.clock if io.world else None)
    failed = [c for c in checks if c.status == FAIL]
    if as_json:
        click.echo(json.dumps({"checks": [dataclasses.asdict(c) for c in checks], "failed": len(failed)},
                              indent=2))
    else:
        click.echo(format_table(checks))
        click.echo(f"{len(failed)} check(s) failed" if failed else "all checks passed")
    sys.exit(1 if failed else 0)


@main.group()
def service():
    """Install or remove the systemd service (needs root; --dry-run shows the steps)."""


@service.command("install")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None, show_default=False,
              help="robot description to install into /etc/spiderbot (default: the packaged hardware template, "
                   "udev port names and the UNO Q bridge IMU)")
@click.option("--dry-run", is_flag=True, help="print the steps, change nothing")
def service_install(config_path, dry_run):
    """venv in /opt/spiderbot, config in /etc/spiderbot, unit and udev rules, reload systemd and udev."""
    from ..service.install import execute, install_steps
    sys.exit(execute(install_steps(config_path), dry_run, click.echo))


@service.command("uninstall")
@click.option("--dry-run", is_flag=True, help="print the steps, change nothing")
def service_uninstall(dry_run):
    """Stop, disable and remove the service (config, calibration and logs are kept)."""
    from ..service.install import execute, uninstall_steps
    sys.exit(execute(uninstall_steps(), dry_run, click.echo))
