"""The world a config's ``sim.world`` selects: ``kinematic`` (``sim.world.SimWorld``, no dependencies) or
``physics`` (``sim.physics.world.PhysicsWorld``: MuJoCo, the ``physics`` extra, imported only when built).

Every caller of the simulator (run, sim-bus, imu --sim, replay sim, the benches, the tools) builds its
world here, so none of them can get the kinematic world when the config asks for physics. ``run --sim
--physics`` passes a config with ``sim.world: physics`` (``with_world``), not a process-wide switch.
"""

from __future__ import annotations

import dataclasses

from ..robot.config import Config
from ..timebase import Clock
from .physics.model import PhysicsModelError, load
from .physics.world import PhysicsWorld
from .world import SimWorld


def with_world(config: Config, kind: str) -> Config:
    """The same config with ``sim.world`` set to ``kind`` (``kinematic`` or ``physics``)."""
    return dataclasses.replace(config, sim=dataclasses.replace(config.sim, world=kind))


def create_world(config: Config, clock: Clock | None = None, **kwargs) -> SimWorld:
    """The world ``config.sim.world`` selects, on ``clock`` (a fresh SimClock when None); ``kwargs`` go to
    the world (``register``, ``servo_positions``)."""
    if config.sim.world == "physics":
        check_world(config)
        return PhysicsWorld(config, clock, **kwargs)
    return SimWorld(config, clock, **kwargs)


def check_world(config: Config) -> None:
    """Raise the one-line error a physics world of this config would fail with, before anything starts:
    MuJoCo missing, a model that does not load, a joint map or IMU site that does not fit."""
    if config.sim.world != "physics":
        return
    try:
        import mujoco  # noqa: F401  (the optional extra: only a physics config needs it)
    except ImportError:
        raise PhysicsModelError(config.path, None, "sim.world",
                                "physics needs MuJoCo: pip install 'spiderbot-rt[physics]'") from None
    load(config)
