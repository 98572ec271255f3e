"""Assembles the daemon from a config: the robot (real or simulated), the IMU, the policy, the loop.

Used by ``spiderbot-rt run``, the service, ``doctor`` and ``replay sim``; the simulator is only
imported when asked for.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from .control.loop import ControlLoop
from .control.policy import Policy
from .imu.mpu6050 import MPU6050
from .robot.hardware import Robot
from .timebase import Clock, RealClock

DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")


def resolve_policy_path(config, override: str | None = None) -> str:
    p = override or config.policy.file
    if not p:
        raise FileNotFoundError("no policy: set policy.file in the config or pass --policy")
    if p.startswith("builtin:"):
        return os.path.join(DATA_DIR, p.split(":", 1)[1] + ".onnx")
    return p if override else config.resolve(p)


@dataclass
class Runtime:
    config: object
    clock: Clock
    robot: Robot
    imu: MPU6050
    policy: Policy
    loop: ControlLoop
    world: object = None
    closers: list = field(default_factory=list)

    def close(self) -> None:
        for fn in reversed(self.closers):
            try:
                fn()
            except Exception:  # closing must never mask the original error
                pass


def load_policy(config, override: str | None = None) -> Policy:
    from .control.contract import verify_against_config
    policy = Policy.load(resolve_policy_path(config, override), set(config.joints), config.policy.contract)
    verify_against_config(policy.contract, config)
    return policy


def build(config, *, sim: bool = False, clock: Clock | None = None, policy_path: str | None = None,
          commands=None, recorder=None, notifier=None, world=None) -> Runtime:
    clock = clock or RealClock()
    closers = []
    if sim and world is None:
        from .sim.world import SimWorld
        world = SimWorld(config, clock)
        closers.append(world.close)
    if world is not None:
        config = config.with_ports(world.port_urls())
        imu_bus = world.imu
    elif config.imu.transport == "sim":
        # servos on the configured ports (e.g. ``sim-bus`` ptys), the IMU simulated in this process
        from .sim.world import SimWorld
        imu_bus = SimWorld(config, clock, register=False).imu
    else:
        from .imu.transports import open_transport
        imu_bus = open_transport(config.imu)
        closers.append(imu_bus.close)
    policy = load_policy(config, policy_path)
    robot = Robot(config, clock)
    closers.append(robot.close)
    try:
        robot.configure()
        imu = MPU6050(imu_bus, config.imu, clock)
        imu.start(config.resolve(config.imu.calibration_file))
    except BaseException:
        for fn in reversed(closers):
            fn()
        raise
    loop = ControlLoop(config, robot, imu, policy, clock, commands=commands, recorder=recorder,
                       notifier=notifier)
    return Runtime(config, clock, robot, imu, policy, loop, world, closers)
