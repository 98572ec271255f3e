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
    """Check ports, servos, IMU, policy, log directory, real-time permission and CPU governor.

    Exit code: 0 every check passed (SKIP: did not apply here), 1 a warning, 2 a failure."""
    from .. import runtime
    from ..service.doctor import FAIL, WARN, counts, exit_code, format_summary, format_table, run_checks
    config = _load(config_path)
    # the simulated robot on the simulated clock: its timing rows are the modelled wire's, not how late
    # this machine's threads wake (which says nothing about the robot)
    with runtime.open_io(config, sim=sim, imu=False, sim_clock=True) as io:
        checks = run_checks(io.config, imu_bus=io.world.imu if io.world else None, sim=io.simulated,
                            clock=io.clock if io.world else None)
    code = exit_code(checks)
    if as_json:
        n = counts(checks)
        click.echo(json.dumps({"checks": [dataclasses.asdict(c) for c in checks], "counts": n,
                               "failed": n[FAIL], "warned": n[WARN], "exit_code": code}, indent=2))
    else:
        click.echo(format_table(checks))
        click.echo(format_summary(checks))
    sys.exit(code)


@main.group()
def service():
    """Install or remove the systemd service (needs root; --dry-run shows the steps)."""


@service.command("install")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None, show_default=False,
              help="robot description to install into /etc/spiderbot (default: the packaged hardware template, "
                   "udev port names and the UNO Q bridge IMU)")
@click.option("--dry-run", is_flag=True, help="print the steps, change nothing")
@click.option("--wheelhouse", type=click.Path(file_okay=False), default=None, show_default=False,
              help="install offline from this directory (made by `service wheelhouse`): pip --no-index --find-links")
@click.option("--root", default="", show_default=False, type=click.Path(file_okay=False),
              help="put every file under this directory instead of / (a rehearsal or a test; the system commands "
                   "still run as they are)")
def service_install(config_path, dry_run, wheelhouse, root):
    """venv in /opt/spiderbot, config in /etc/spiderbot, unit and udev rules, reload systemd and udev.

    Each step's time and the total are printed."""
    from ..service.install import execute, install_steps
    sys.exit(execute(install_steps(config_path, root=root, wheelhouse=wheelhouse), dry_run, click.echo,
                     need_root=not root))


@service.command("uninstall")
@click.option("--dry-run", is_flag=True, help="print the steps, change nothing")
@click.option("--root", default="", show_default=False, type=click.Path(file_okay=False),
              help="the files under this directory instead of / (as service install --root)")
def service_uninstall(dry_run, root):
    """Stop, disable and remove the service (config, calibration and logs are kept)."""
    from ..service.install import execute, uninstall_steps
    sys.exit(execute(uninstall_steps(root), dry_run, click.echo, need_root=not root))


@service.command("wheelhouse")
@click.option("-o", "--output", "out", required=True, type=click.Path(file_okay=False),
              help="the directory to fill (copy it to the board, then: service install --wheelhouse DIR)")
@click.option("--platform", default="manylinux_2_41_aarch64",
              help="the board's wheel platform (the UNO Q: Debian 13, glibc 2.41, aarch64); manylinux_2_N takes "
                   "every manylinux wheel up to glibc 2.N")
@click.option("--python-version", default="3.13", help="the board's Python (the UNO Q's Debian 13: 3.13)")
@click.option("--extras", default="", help="comma-separated extras to include, e.g. live,fleet (not gamepad: "
                                           "evdev has no aarch64 wheel)")
@click.option("--dry-run", is_flag=True, help="print the steps, change nothing")
def service_wheelhouse(out, platform, python_version, extras, dry_run):
    """Build, where the package registry is reachable, what an offline `service install --wheelhouse` needs:
    the project's wheel and binary wheels of its dependencies for the board (pip download --only-binary)."""
    from ..service.install import execute, wheelhouse_steps
    chosen = tuple(e.strip() for e in extras.split(",") if e.strip())
    sys.exit(execute(wheelhouse_steps(out, platform, python_version, chosen), dry_run, click.echo,
                     need_root=False))
