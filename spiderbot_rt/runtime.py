"""The composition root: a config and one sim/real choice -> the robot's I/O, the IMU, the policy, the loop.

Every command opens hardware through here (``open_io`` for servo/IMU tools, ``build`` for the loop), so
there is one place that decides what is simulated:

* the config's ports say it: all ``sim://`` -> the simulated robot; all device paths -> the real one;
  a mix is refused;
* ``--sim`` (``sim=True``) switches the whole description to its simulated counterpart: every bus to
  ``sim://<bus>``, the IMU to the simulated MPU-6050 (``simulated_counterpart``).

Only this module, the CLI and tests import ``spiderbot_rt.sim``, and only when a simulated robot is asked
for; the ``sim://`` pyserial handler is registered here, when simulated ports are about to be opened.
"""

from __future__ import annotations

import errno

import dataclasses
import os
from dataclasses import dataclass, field

from .control.loop import ControlLoop
from .control.policy import Policy
from .control.persist import open_store
from .errors import SetupRefused
from .imu.mpu6050 import MPU6050
from .robot.hardware import Robot
from .timebase import Clock, RealClock

DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
SIM_SCHEME = "sim://"


def is_simulated(config, sim: bool = False) -> bool:
    """The one sim/real choice, from ``--sim`` and the config's ports; refuses descriptions that mix."""
    if sim:
        return True
    simulated = {n: b.port.startswith(SIM_SCHEME) for n, b in config.buses.items()}
    if any(simulated.values()) and not all(simulated.values()):
        sim_names = ", ".join(n for n, s in simulated.items() if s)
        raise SetupRefused(f"{config.path}: buses {sim_names} are sim:// but the others are real ports; "
                           "describe one robot (or pass --sim for the simulated one)")
    return all(simulated.values())  # real ports; imu.transport: sim still simulates the IMU (see RobotIO)


def simulated_counterpart(config):
    """The same robot with every bus on ``sim://<bus>`` and the simulated IMU."""
    c = config.with_ports({n: f"{SIM_SCHEME}{n}" for n in config.buses})
    return dataclasses.replace(c, imu=dataclasses.replace(c.imu, transport="sim"))


def resolve_policy_path(config, override: str | None = None) -> str:
    from .control.policy import PolicyError
    p = override or config.policy.file
    if not p:
        raise PolicyError("no policy: set policy.file in the config or pass --policy")
    if p.startswith("builtin:"):
        path = os.path.join(DATA_DIR, p.split(":", 1)[1] + ".onnx")
        if not os.path.exists(path):
            known = sorted(f[:-5] for f in os.listdir(DATA_DIR) if f.endswith(".onnx"))
            raise PolicyError(f"no built-in policy {p!r} (built in: {', '.join('builtin:' + k for k in known)})")
        return path
    path = p if override else config.resolve(p)
    if not os.path.isfile(path):
        raise PolicyError(f"policy file {path} does not exist")
    return path


def load_policy(config, override: str | None = None) -> Policy:
    from .control.contract import verify_against_config
    policy = Policy.load_for(resolve_policy_path(config, override), config)
    verify_against_config(policy.contract, config)
    policy.smoke_check(config)   # a NaN or saturating network is refused here, before any torque
    return policy


@dataclass
class RobotIO:
    """The robot's I/O as described: its config (with the ports actually opened), clock, the simulated
    world when simulated, and what to close. A context manager."""

    config: object
    clock: Clock
    simulated: bool
    world: object = None
    closers: list = field(default_factory=list)
    _imu_bus: object = None

    def imu_bus(self):
        """The IMU's bus (smbus2-shaped): the simulated sensor, /dev/i2c-N, or the UNO Q bridge."""
        if self._imu_bus is None:
            if self.world is not None:
                self._imu_bus = self.world.imu
                if self.config.imu.transport == "bridge" or getattr(self.world, "imu_via_bridge", False):
                    # the real transport over the simulated UNO Q router and 115200-baud link
                    from .imu.transports import BridgeI2C, bridge_limits
                    self._imu_bus = BridgeI2C(self.config.imu.bridge_socket, connect=self.world.router.connect,
                                              clock=self.clock, **bridge_limits(self.config.imu))
                    self.closers.append(self._imu_bus.close)
            elif self.config.imu.transport == "sim":
                # servos on the configured ports (e.g. ``sim-bus`` ptys), the IMU simulated in this process
                from .sim.worlds import create_world
                self._imu_bus = create_world(self.config, self.clock, register=False).imu
            else:
                from .imu.transports import open_transport
                self._imu_bus = open_transport(self.config.imu)
                self.closers.append(self._imu_bus.close)
        return self._imu_bus

    def imu(self, calibrated: bool = True) -> MPU6050:
        dev = MPU6050(self.imu_bus(), self.config.imu, self.clock)
        try:
            dev.start(self.config.resolve(self.config.imu.calibration_file) if calibrated else None)
        except OSError as e:  # a transport failure after the probe (a bridge call timing out): one line
            from .imu.mpu6050 import ImuError
            from .imu.transports import BridgeI2C
            where = ("over the UNO Q bridge (see firmware_notes/uno-q-imu-bridge.md, Recovery)"
                     if isinstance(self._imu_bus, BridgeI2C) else f"on {self.config.imu.transport}")
            raise ImuError(f"IMU start-up failed {where}: {errno.errorcode.get(e.errno, e.errno)} "
                           f"({e.strerror or e})") from None
        return dev

    def bus(self, bus_name: str | None = None, port: str | None = None, baud: int | None = None,
            servos: dict | None = None):
        """One FeetechBus: on ``port`` if given, else on the configured ``bus_name`` (default: the first)."""
        from .errors import InputError
        from .feetech.bus import FeetechBus
        if port is None:
            name = bus_name or next(iter(self.config.buses))
            if name not in self.config.buses:
                raise InputError(f"--bus {name}: no such bus in the config ({', '.join(self.config.buses)})")
            port = self.config.buses[name].port
            baud = baud or self.config.buses[name].baud
        elif port.startswith(SIM_SCHEME) and self.world is None:
            raise SetupRefused(f"{port} is a simulated port: pass --sim (or use a config with sim:// ports)")
        b = FeetechBus.open(port, baud or 1_000_000, servos or {})
        self.closers.append(b.close)
        return b

    def robot(self, *, configure: bool = True, verify: bool = True) -> Robot:
        r = Robot(self.config, self.clock)
        self.closers.append(r.close)
        if configure:
            r.configure(verify=verify)
        return r

    def close(self) -> None:
        for fn in reversed(self.closers):
            try:
                fn()
            except Exception:  # closing must never mask the original error
                pass
        self.closers.clear()

    def __enter__(self) -> "RobotIO":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_io(config, *, sim: bool = False, clock: Clock | None = None, world=None, imu: bool = True,
            sim_clock: bool = False) -> RobotIO:
    """The robot's I/O from ``config`` and the one sim/real choice. ``sim_clock``: a simulated robot on a
    simulated clock (rehearsals whose waits should cost no real time); ``imu=False``: servo tools that
    never touch the IMU, so a missing sensor does not stop them."""
    simulated = world is not None or is_simulated(config, sim)
    if not simulated:
        return RobotIO(config, clock or RealClock(), False)
    if config.imu.transport != "sim" or any(not b.port.startswith(SIM_SCHEME) for b in config.buses.values()):
        config = simulated_counterpart(config)
    closers = []
    if world is None:
        from .sim.port import enable_sim_urls
        from .sim.worlds import create_world
        from .timebase import SimClock
        enable_sim_urls()
        world = create_world(config, clock or (SimClock() if sim_clock else RealClock()))
        closers.append(world.close)
    return RobotIO(config.with_ports(world.port_urls()), world.clock, True, world, closers)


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
    simulated: bool = False
    ground_truth: object = None   # physics runs: the GroundTruthTap observer (simulation only)

    def close(self) -> None:
        for fn in reversed(self.closers):
            try:
                fn()
            except Exception:  # closing must never mask the original error
                pass


def build(config, *, sim: bool = False, clock: Clock | None = None, policy_path: str | None = None,
          commands=None, recorder=None, notifier=None, world=None, observers=(),
          latch_file: str | None = None, scenario=None) -> Runtime:
    """The whole daemon: I/O (real or simulated, see ``open_io``), the policy (checked against the robot
    before a servo moves), the configured robot, the started IMU, and the loop. ``latch_file``: where a
    FAULT/ESTOP latch persists (default: the state directory, separately for the robot, each simulated
    config and each rehearsal ``scenario``: its fault lines; tests pass their own file)."""
    io = open_io(config, sim=sim, clock=clock, world=world)
    try:
        policy = load_policy(io.config, policy_path)
        robot = io.robot()
        refusals = robot.return_delay_refusals()
        if refusals:
            from .robot.hardware import RobotError
            raise RobotError("; ".join(refusals))
        imu = io.imu()
    except BaseException:
        io.close()
        raise
    store = open_store(io.config, simulated=io.simulated, path=latch_file, scenario=scenario)
    tap = _ground_truth_tap(io.world, io.config, recorder, observers)
    loop = ControlLoop(io.config, robot, imu, policy, io.clock, commands=commands, recorder=recorder,
                       observers=[*observers, tap], notifier=notifier, latch=store,
                       simulated=io.simulated)
    return Runtime(io.config, io.clock, robot, imu, policy, loop, io.world, [io.close], io.simulated, tap)


def _ground_truth_tap(world, config, recorder, observers=()):
    """A physics world's ground truth (simulation only): a GroundTruthTap observer whose channels go to
    the recorder and any live view among the observers. None for any other world."""
    if world is None or not hasattr(world, "ground_truth"):
        return None
    from .sim.physics.truth import GroundTruthTap
    tap = GroundTruthTap(world)
    binding = getattr(world, "binding", None)
    if recorder is not None and hasattr(recorder, "extra_attachment") and getattr(binding, "mjcf", ""):
        # the physics model this run ran on, and its hash, in every log file (attachment physics.mjcf)
        recorder.extra_attachment("physics.mjcf", "application/xml", binding.mjcf.encode(),
                                  {"sha256": world.mjcf_sha256, "builtin": binding.builtin,
                                   "source": config.sim.physics_model or "builtin (sim/physics/hexapod.py)",
                                   "notes": "; ".join(binding.notes)})
    tap.attach([recorder, *observers], config.joints)
    return tap
