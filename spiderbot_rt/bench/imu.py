"""``spiderbot-rt bench imu``: IMU read + attitude filter per control tick in FIFO mode (4 samples
at 200 Hz per 20 ms tick), thread CPU with the simulated sensor's own CPU subtracted."""

from __future__ import annotations

import time

from ..imu.mpu6050 import MPU6050
from ..sim.world import SimWorld
from ..timebase import SimClock
from .common import SimCpuMeter, machine, pct


def run(config, ticks: int = 2000) -> dict:
    clock = SimClock()
    world = SimWorld(config, clock, register=False)
    meter = SimCpuMeter(world)
    dev = MPU6050(world.imu, config.imu, clock)
    dev.start()
    cpu, sim_io = [], []
    for _ in range(ticks):
        clock.advance_ns(20_000_000)
        c0, s0, t0 = time.thread_time_ns(), meter.ns, clock.now_ns()
        r = dev.read()
        cpu.append((time.thread_time_ns() - c0) - (meter.ns - s0))
        sim_io.append(clock.now_ns() - t0)
    return {"machine": machine(), "ticks": ticks, "samples_per_tick": r.samples,
            "cpu_us_p50": pct(cpu, 50) / 1e3, "cpu_us_p99": pct(cpu, 99) / 1e3,
            "i2c_ms_simulated": pct(sim_io, 50) / 1e6}


def report(r: dict) -> str:
    return (f"bench imu on {r['machine']}\n  FIFO mode, {r['samples_per_tick']} samples per tick: read + filter "
            f"CPU p50 {r['cpu_us_p50']:.0f} us, p99 {r['cpu_us_p99']:.0f} us; I2C bus time at 400 kHz "
            f"{r['i2c_ms_simulated']:.2f} ms per tick (simulated)")
