"""``doctor`` and ``service ...``."""

from __future__ import annotations

import sys

import click

from .base import _load, config_option, main



@main.command()
@config_option
@click.option("--sim", is_flag=True, help="check against the simulated robot")
def doctor(config_path, sim):
    """Check ports, servos, IMU, policy, log directory, real-time permission and CPU governor."""
    from ..service.doctor import FAIL, format_table, run_checks
    config = _load(config_path)
    world = None
    if sim:
        from ..sim.world import SimWorld
        from ..timebase import RealClock
        world = SimWorld(config, RealClock())
        config = config.with_ports(world.port_urls())
    try:
        checks = run_checks(config, imu_bus=world.imu if world else None, sim=sim,
                            clock=world.clock if world else None)
    finally:
        if world:
            world.close()
    click.echo(format_table(checks))
    failed = [c for c in checks if c.status == FAIL]
    click.echo(f"{len(failed)} check(s) failed" if failed else "all checks passed")
    sys.exit(1 if failed else 0)


@main.group()
def service():
    """Install or remove the systemd service (needs root; --dry-run shows the steps)."""


@service.command("install")
@config_option
@click.option("--dry-run", is_flag=True)
def service_install(config_path, dry_run):
    """venv in /opt/spiderbot, config in /etc/spiderbot, unit and udev rules, reload systemd and udev."""
    from ..robot.config import default_config_path
    from ..service.install import execute, install_steps
    sys.exit(execute(install_steps(config_path or default_config_path()), dry_run, click.echo))


@service.command("uninstall")
@click.option("--dry-run", is_flag=True)
def service_uninstall(dry_run):
    """Stop, disable and remove the service (config, calibration and logs are kept)."""
    from ..service.install import execute, uninstall_steps
    sys.exit(execute(uninstall_steps(), dry_run, click.echo))
