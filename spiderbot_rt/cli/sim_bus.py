"""``sim-bus``: serve the simulated buses on ptys."""

from __future__ import annotations

import sys

import click

from .base import _load, _wait_for_signal, config_option, main


@main.command("sim-bus")
@config_option
@click.option("--bus", "only", multiple=True, show_default=False,
              help="serve only this bus (repeatable; default: every bus)")
@click.option("--imu-socket", type=click.Path(dir_okay=False), default=None,
              help="also serve the simulated UNO Q bridge (arduino-router + IMU sketch) on this unix socket, "
                   "for a daemon with imu.transport: bridge")
def sim_bus(config_path, only, imu_socket):
    """Serve the simulated buses on pseudo-terminals: prints '<bus> <pty>' per bus (and 'imu <socket>'),
    serves until SIGINT."""
    from .. import runtime
    from ..sim.pty_server import PtyBus
    from ..timebase import reduce_timer_slack
    reduce_timer_slack()  # replies due at the modelled time, not 50 us later
    config = _load(config_path)
    unknown = [b for b in only if b not in config.buses]
    if unknown:
        raise click.BadParameter(f"no bus {unknown[0]!r} ({', '.join(config.buses)})", param_hint="--bus")
    with runtime.open_io(config, sim=True, imu=False) as io:
        world = io.world
        servers = [PtyBus(name, wire, config.buses[name].baud, world.clock).start()
                   for name, wire in world.wires.items() if not only or name in only]
        for s in servers:
            click.echo(f"{s.name} {s.path}")
        if imu_socket:
            from ..sim.router_server import UnixRouter
            try:
                servers.append(UnixRouter(world.router, imu_socket).start())
            except OSError as e:
                from ..errors import InputError
                for srv in servers:
                    srv.stop()
                raise InputError(f"--imu-socket {imu_socket}: {e.strerror or e}") from None
            click.echo(f"imu {imu_socket}")
        sys.stdout.flush()
        try:
            _wait_for_signal()
        finally:
            for s in servers:
                s.stop()
