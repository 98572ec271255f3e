"""``spiderbot-rt bench imu``: IMU read + attitude filter per control tick in FIFO mode (4 samples
at 200 Hz per 20 ms tick at 50 Hz; the config's rates), thread CPU with the simulated sensor's own CPU
subtracted."""

from __future__ import annotations

import time

from ..imu.mpu6050 import MPU6050
from ..sim.worlds import create_world
from ..timebase import SimClock
from .common import SimCpuMeter, machine, pct


def _bridge(world, clock, meter):
    """The real BridgeI2C over the simulated UNO Q router/link/sketch; the simulator's CPU (router,
    sketch, chip, and the stand-in socket itself) is metered and subtracted."""
    from ..imu.transports import BridgeI2C
    return BridgeI2C("sim", connect=meter.connect_bridge(), clock=clock)


def run(config, ticks: int = 2000, transport: str = "smbus") -> dict:
    clock = SimClock()
    world = create_world(config, clock, register=False)
    meter = SimCpuMeter(world)
    bus = _bridge(world, clock, meter) if transport == "bridge" else world.imu
    dev = MPU6050(bus, config.imu, clock)
    dev.start()
    cpu, sim_io = [], []
    period_ns = int(round(1e9 / config.control.rate_hz))   # one control tick (20 ms at 50 Hz)
    for _ in range(ticks):
        clock.advance_ns(period_ns)
        c0, s0, t0 = time.thread_time_ns(), meter.ns, clock.now_ns()
        r = dev.read()
        cpu.append((time.thread_time_ns() - c0) - (meter.ns - s0))
        sim_io.append(clock.now_ns() - t0)
    out = {"machine": machine(), "ticks": ticks, "samples_per_tick": r.samples, "transport": transport,
           "cpu_us_p50": pct(cpu, 50) / 1e3, "cpu_us_p99": pct(cpu, 99) / 1e3,
           "i2c_ms_simulated": pct(sim_io, 50) / 1e6, "io_ms_simulated_max": max(sim_io) / 1e6,
           "healthy": r.healthy}
    if transport == "bridge":
        seconds = clock.now_ns() / 1e9
        out["link_utilisation"] = world.router.bytes_up * 10 / world.router.baud / seconds
        out["calls_after_start"] = bus.calls
        out["lost_batches"] = bus.lost_batches
    return out


def report(r: dict) -> str:
    if r.get("transport") == "bridge":
        return (f"bench imu --transport bridge on {r['machine']}\n  FIFO drained by the MCU, "
                f"{r['samples_per_tick']} samples per tick: read + filter CPU p50 {r['cpu_us_p50']:.0f} us, "
                f"p99 {r['cpu_us_p99']:.0f} us; waiting on the 115200-baud link per tick: "
                f"{r['io_ms_simulated_max']:.2f} ms max (simulated); MCU->Linux link "
                f"{r['link_utilisation'] * 100:.0f} % busy; {r['lost_batches']} batches lost")
    return (f"bench imu on {r['machine']}\n  FIFO mode, {r['samples_per_tick']} samples per tick: read + filter "
            f"CPU p50 {r['cpu_us_p50']:.0f} us, p99 {r['cpu_us_p99']:.0f} us; I2C bus time at 400 kHz "
            f"{r['i2c_ms_simulated']:.2f} ms per tick (simulated)")
