"""The simulated robot: one world object that owns the clock, the two servo wires, the IMU and the body.

The servos, the IMU and the battery share one clock, so a test can script a tilt or a push at a given
time and see it in the observation. The world registers its buses as ``sim://<bus name>`` and exposes
the IMU as an smbus2-compatible bus object. Nothing above ``sim/`` knows it exists.

``SimWorld`` is the kinematic world (scripted attitude, servos that move their own registers);
``sim.physics.world.PhysicsWorld`` puts MuJoCo behind the same servos and IMU. ``sim.worlds.create_world``
builds the one ``sim.world`` selects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..robot.config import Config
from ..timebase import Clock, SimClock
from .port import register_bus, unregister_bus
from .bridge import SimRouter
from .mpu6050 import SimMPU6050
from .servo import ServoPhysics, SimServo
from .wire import BusTiming, SimWire


@dataclass
class Body:
    """Base attitude as roll/pitch/yaw (rad) plus scripted motion. Level by default."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    rate: np.ndarray = field(default_factory=lambda: np.zeros(3))  # body angular velocity, rad/s
    lin_acc: np.ndarray = field(default_factory=lambda: np.zeros(3))  # body linear accel, m/s^2 (no g)

    def rotation(self) -> np.ndarray:
        """R_world_body (ZYX yaw-pitch-roll)."""
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return rz @ ry @ rx

    def projected_gravity(self) -> np.ndarray:
        return self.rotation().T @ np.array([0.0, 0.0, -1.0])


@dataclass
class Battery:
    """A 2S LiPo with internal resistance: the terminal voltage sags with the servos' load."""

    open_circuit_v: float = 8.2
    internal_ohm: float = 0.08
    idle_current_a: float = 0.4
    amps_per_load: float = 1.5   # current per servo at 100 % load
    offset_v: float = 0.0        # injected sag

    def voltage(self, loads: list[float]) -> float:
        current = self.idle_current_a + sum(abs(x) for x in loads) * self.amps_per_load
        return max(0.0, self.open_circuit_v - self.internal_ohm * current - self.offset_v)


class SimWorld:
    def __init__(self, config: Config, clock: Clock | None = None, *, register: bool = True,
                 servo_positions: dict[str, float] | None = None):
        if type(self) is SimWorld and config.sim.world != "kinematic":
            # a physics config given to the kinematic world would run without its physics, unnoticed
            raise ValueError("SimWorld is the kinematic world; sim.worlds.create_world builds the one "
                             f"sim.world selects ({config.sim.world!r})")
        self.config = config
        self.clock = clock or SimClock()
        self.body = Body()
        self.battery = Battery(config.sim.battery_v, config.sim.battery_internal_ohm)
        self.wires: dict[str, SimWire] = {}
        self.servos: dict[str, SimServo] = {}
        self._registered: list[str] = []
        self._scripts: list[tuple[int, callable]] = []
        self._battery_t = -10**18
        self._battery_offset = 0.0
        for name, bus in config.buses.items():
            wire = SimWire(timing=BusTiming(config.sim.turnaround_us, config.sim.usb_latency_us))
            wire.on_transmit = self.update
            self.wires[name] = wire
        for jn, j in config.joints.items():
            rad = (servo_positions or {}).get(jn, 0.0)
            counts = j.zero + j.direction * rad * j.counts_per_rad
            servo = SimServo(j.model, j.id, baud=config.buses[j.bus].baud, position=counts,
                             physics=ServoPhysics(supply_voltage=self.battery.open_circuit_v))
            self.wires[j.bus].add(servo)
            self.servos[jn] = servo
        self.imu = SimMPU6050(self.clock, self._body_state, address=config.imu.address,
                              whoami=config.sim.imu_whoami, mounting=np.array(config.imu.mounting),
                              gyro_bias_dps=config.sim.imu_gyro_bias_dps,
                              gyro_noise_dps=config.sim.imu_gyro_noise_dps,
                              accel_noise_g=config.sim.imu_accel_noise_g, seed=config.sim.seed,
                              accel_bias_g=config.sim.imu_accel_bias_g, accel_scale=config.sim.imu_accel_scale)
        # the UNO Q's arduino-router + MCU link + sketch, for imu.transport: bridge
        self.router = SimRouter(self.clock, self.imu, period_ms=config.imu.bridge_period_ms)
        self.imu_via_bridge = False
        if config.sim.profile == "worst":
            self._worst_profile()
        if register:
            for name, wire in self.wires.items():
                register_bus(name, wire, self.clock)
                self._registered.append(name)

    def _worst_profile(self) -> None:
        """``sim.profile: worst``: what the first power-up on real parts is likely to meet.

        * USB round trips of 1-2 ms with jitter (0.5 ms + up to 0.5 ms each way, drawn per transaction);
        * the ST3215's factory return delay (register 7 = 250: 500 us), honoured;
        * ST3215s of the 7.4 V class: max voltage limit 8.0 V, below a full 2S pack (8.4 V here), and
          multi-turn feedback (phase bit 4) set;
        * SC15s that report the SCS15-2 model number (bytes 09 0F) and an END register of 0;
        * servos that boot after power-up: each answers nothing for its first 0.3-0.85 s;
        * the IMU over the UNO Q bridge at 115200 baud with RPClite's error semantics (sim/bridge.py).
        ``reboot(joint)`` reboots one servo at any time (RAM lost: torque off).
        """
        self.profile = "worst"
        for wire in self.wires.values():
            wire.timing.usb_latency_us = 500.0
            wire.timing.usb_jitter_us = 500.0
        self.battery.open_circuit_v = 8.4
        for k, servo in enumerate(self.servos.values()):
            mem = servo.mem
            if servo.family.name == "sts":
                servo.sts_return_delay = True
                mem[7] = 250
                mem[14] = 80
                mem[18] |= 0x10
            else:
                mem[2] = 0
                mem[3:5] = bytes((9, 15))
            servo.persisted[:] = mem
            servo.booting_until = 300_000_000 + 50_000_000 * k
            servo.physics.supply_voltage = self.battery.open_circuit_v
        self.imu_via_bridge = True

    def reboot(self, joint: str, boot_ms: float = 60.0) -> None:
        """Fault: one servo resets (brown-out, watchdog): torque off, silent for ``boot_ms``."""
        self.servos[joint].reboot(self.clock.now_ns(), int(boot_ms * 1e6))

    def _body_state(self):
        self.update()
        return self.body.rotation(), self.body.rate, self.body.lin_acc

    def sag(self, volts: float) -> None:
        """Fault: the battery's terminal voltage drops by ``volts`` (a failing cell, a long cable)."""
        self.battery.offset_v = volts

    def port_urls(self) -> dict[str, str]:
        return {name: f"sim://{name}" for name in self.wires}

    def at(self, t_s: float, action) -> None:
        """Script ``action(world)`` to happen at simulated time ``t_s``."""
        self._scripts.append((int(t_s * 1e9), action))
        self._scripts.sort(key=lambda x: x[0])

    def update(self, t_ns: int | None = None) -> None:
        """Bring the world to ``t_ns``: run due scripts, update battery voltage at every servo."""
        t = self.clock.now_ns() if t_ns is None else t_ns
        while self._scripts and self._scripts[0][0] <= t:
            _, action = self._scripts.pop(0)
            action(self)
        if t - self._battery_t < 2_000_000 and self.battery.offset_v == self._battery_offset:
            return  # the battery changes slowly: refresh it every 2 ms of simulated time
        self._battery_t, self._battery_offset = t, self.battery.offset_v
        loads = [s.get("present_load") / 1000.0 for s in self.servos.values()]
        v = self.battery.voltage(loads)
        for s in self.servos.values():
            s.physics.supply_voltage = v

    def close(self) -> None:
        for name in self._registered:
            unregister_bus(name)
        self._registered.clear()
