"""``spiderbot-rt bench loop``: the control loop on the simulated robot.

1. CPU per tick by phase on the simulated clock (no waits at all), the emulator's CPU subtracted.
2. Lateness p50/p99 at 50 Hz in real time, the servos served by ``sim-bus`` processes on ptys (real
   file descriptors, real wake-ups; ``--in-process`` for sim:// ports instead).
3. The highest rate the loop sustains in real time (at most 0.5 % overruns, measured, 50 and 100 Hz
   always among the rates tried), next to the limit the bus timing model allows for the configured
   wiring (the SCS servos' single READs and the USB round trips set it).
4. What the model alone predicts (its I/O time plus the CPU p99): an estimate, reported as one, never
   as a sustained rate.
5. Test time of a 60 s run on the simulated clock.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from .. import runtime
from ..control.loop import Command, FixedCommand
from ..sim.worlds import create_world
from ..timebase import RealClock, SimClock
from .bus import model_time_s
from .common import SimCpuMeter, machine, pct, wakeup_latency


def bus_limit_hz(config) -> tuple[float, dict]:
    """The rate the bus timing model allows: per bus the loop's tick (grouped read with the health
    registers on one single READ, plus the sync write); the slower bus sets the limit."""
    per_bus = {name: model_time_s(config, name, write=True, health_bytes=4) for name in config.buses}
    return 1.0 / max(per_bus.values()), per_bus


def imu_i2c_s(config, rate_hz: float) -> float:
    """I2C time of one FIFO drain at 400 kHz (INT_STATUS, FIFO_COUNT, the frames), as the simulator
    charges it: 9 clocks per byte plus the address bytes and 20 us of driver overhead per transfer."""
    frames = max(1.0, config.imu.sample_rate_hz / rate_hz)
    xfer = lambda n: (n + 2) * 9 / 400_000 + 20e-6  # noqa: E731
    return xfer(2) + xfer(3) + xfer(12 * frames + 1)


def _simulated_io_ms(config, rate_hz: float, seconds: float = 2.0) -> float:
    """p99 simulated I/O time per RUNNING tick (I2C + bus wire, turnaround, USB) at ``rate_hz``."""
    config = dataclasses.replace(config, control=dataclasses.replace(config.control, rate_hz=rate_hz))
    clock = SimClock()
    world = create_world(config, clock)
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3)))
    loop = rt.loop
    io = []
    try:
        loop.start()
        for _ in range(int((seconds + config.safety.standup_s) * rate_hz)):
            r = loop.next_tick()   # the scheduler's wait, then one tick; its record says when it began
            if loop.state.value == "RUNNING":
                io.append(clock.now_ns() - r.t_ns)
    finally:
        rt.close()
    return pct(io, 99) / 1e6


def _cpu_by_phase(config, seconds: float) -> dict:
    """Thread CPU per RUNNING tick and per phase, on the simulated clock (no waits), the emulator's CPU
    subtracted. The phases that are not wrapped (observation, command handling, safety checks, target
    shaping) are the remainder, "observe+safety"."""
    clock = SimClock()
    world = create_world(config, clock)
    meter = SimCpuMeter(world)
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3)))
    loop = rt.loop
    marks: dict[str, int] = {}

    def metered(obj, attr, phase):
        fn = getattr(obj, attr)

        def wrapped(*a, **kw):
            t, s = time.thread_time_ns(), meter.ns
            try:
                return fn(*a, **kw)
            finally:
                marks[phase] = (time.thread_time_ns() - t) - (meter.ns - s)
        setattr(obj, attr, wrapped)

    metered(rt.imu, "read", "imu")
    metered(rt.robot, "read", "bus_read")
    metered(rt.policy, "act", "policy")
    metered(rt.robot, "write_counts", "write")
    phases = {p: [] for p in ("imu", "bus_read", "policy", "observe+safety", "write")}  # CPU, not wall
    totals, io_ns = [], []
    try:
        loop.start()
        for _ in range(int((seconds + config.safety.standup_s) * config.control.rate_hz)):
            marks.clear()
            c0, s0 = time.thread_time_ns(), meter.ns
            r = loop.next_tick()   # on the simulated clock the wait costs no time, only its bookkeeping
            if loop.state.value != "RUNNING":
                continue  # the figures are for the policy-running tick
            io_ns.append(clock.now_ns() - r.t_ns)  # simulated time: I2C + bus wire, turnaround, USB
            total = (time.thread_time_ns() - c0) - (meter.ns - s0)
            totals.append(total)
            if "imu" in marks and "bus_read" in marks:
                marks["bus_read"] -= marks["imu"]  # the IMU is read inside Robot.read, while the servos answer
            for p in phases:
                phases[p].append(marks.get(p, total - sum(marks.values())))
    finally:
        rt.close()
    return {"tick_cpu_ms_p50": pct(totals, 50) / 1e6, "tick_cpu_ms_p99": pct(totals, 99) / 1e6,
            "tick_io_ms_simulated": pct(io_ns, 50) / 1e6,
            "phase_cpu_ms_p50": {p: pct(v, 50) / 1e6 for p, v in phases.items()}}


def set_fifo(priority: int) -> bool:
    """SCHED_FIFO for the calling thread (and what it starts later); False where not permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


class PtyBuses:
    """The simulated servo buses in separate processes (``spiderbot-rt sim-bus --bus NAME``, one per
    bus) on pseudo-terminals, so that in real time the emulators share neither the daemon's interpreter
    lock nor each other's, as real servos don't. The daemon drives real file descriptors via pyserial."""

    def __init__(self, config_path: str, buses, fifo_priority: int = 0, imu_socket: str | None = None):
        """``fifo_priority`` > 0 runs the emulators SCHED_FIFO (where permitted): servos answer in
        hardware time, not when a loaded machine gets round to scheduling them. ``imu_socket``: the first
        emulator also serves the simulated UNO Q bridge there (``imu_socket`` is then set, else None)."""
        import subprocess
        import sys
        self.procs = []
        self.ports = {}
        self.imu_socket = None
        for k, bus in enumerate(buses):
            extra = ["--imu-socket", imu_socket] if imu_socket and k == 0 else []
            p = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.cli", "sim-bus", "--config", config_path,
                                  "--bus", bus, *extra], stdout=subprocess.PIPE, text=True,
                                 preexec_fn=(lambda: set_fifo(fifo_priority)) if fifo_priority > 0 else None)
            self.procs.append(p)
            line = p.stdout.readline().split()
            if len(line) == 2:
                self.ports[line[0]] = line[1]
            if extra:
                line = p.stdout.readline().split()
                if len(line) == 2 and line[0] == "imu":
                    self.imu_socket = line[1]

    def close(self) -> None:
        for p in self.procs:
            p.terminate()
            p.wait(timeout=10)


def _realtime(config, rate_hz: float, seconds: float, ports: dict) -> dict:
    # the sweep measures overruns instead of faulting on them
    config = dataclasses.replace(config, control=dataclasses.replace(config.control, rate_hz=rate_hz),
                              safety=dataclasses.replace(config.safety, overrun_limit=10**9))
    clock = RealClock()
    if ports:  # servos in sim-bus processes; only the world's IMU is used here
        config = config.with_ports(ports)
        world = create_world(config, clock, register=False)
    else:      # servos emulated in this process, on sim:// ports, as `run --sim` does
        world = create_world(config, clock)
        config = config.with_ports(world.port_urls())
    from ..control.loop import ControlLoop
    from ..imu.mpu6050 import MPU6050
    from ..robot.hardware import Robot
    robot = Robot(config, clock)
    robot.configure()
    imu = MPU6050(world.imu, config.imu, clock)
    imu.start()
    loop = ControlLoop(config, robot, imu, runtime.load_policy(config), clock,
                       commands=FixedCommand(Command(vx=0.3)))
    try:
        loop.start()
        end = clock.now_ns() + int((seconds + config.safety.standup_s) * 1e9)
        while clock.now_ns() < end:
            if loop.state.value != "RUNNING":
                loop.stats = type(loop.stats)()  # count only the RUNNING ticks
            loop.next_tick()
        st = loop.stats
        late = np.array(st.lateness_ns) / 1e6
        return {"rate_hz": rate_hz, "ticks": st.ticks, "overruns": st.overruns,
                "lateness_ms_p50": pct(late, 50), "lateness_ms_p99": pct(late, 99),
                "work_ms_p50": pct(np.array(st.work_ns) / 1e6, 50), "state": loop.state.value}
    finally:
        robot.deactivate()
        robot.close()
        world.close()


MAX_OVERRUN_FRACTION = 0.005  # "sustained": at most 0.5 % of the ticks overran


def sustains(r: dict) -> bool:
    return r["state"] == "RUNNING" and r["ticks"] > 0 and r["overruns"] <= MAX_OVERRUN_FRACTION * r["ticks"]


def run(config, seconds: float = 10.0, pty: bool = True, sweep_s: float = 5.0, fifo: int = 0) -> dict:
    """``pty``: emulate the servos in separate sim-bus processes over pseudo-terminals (no shared
    interpreter lock, but two process hops per exchange) instead of in-process sim:// ports."""
    from ..timebase import reduce_timer_slack
    reduce_timer_slack()  # as the daemon does; the sim-bus processes do the same
    wakeup_latency(config)  # and the PM QoS request the daemon holds (control.cpu_wakeup_latency_us)
    config = dataclasses.replace(config, logging=dataclasses.replace(config.logging, enabled=False))
    out = {"machine": machine(), "load_average_before": os.getloadavg()}
    # SCHED_FIFO as the systemd unit gives the daemon (and the emulators above it: they stand in for
    # hardware); the CPU-by-phase pass below runs before it, on the simulated clock
    out["sched_fifo"] = fifo if fifo > 0 else 0
    out.update(_cpu_by_phase(config, seconds))
    limit, per_bus = bus_limit_hz(config)
    out["bus_model_limit_hz"] = limit
    out["bus_model_tick_ms"] = {b: v * 1e3 for b, v in per_bus.items()}
    # the IMU drain runs in parallel with the bus reads; it only matters if it were the slower one
    out["imu_i2c_ms_at_limit"] = imu_i2c_s(config, limit) * 1e3
    sustained = 0.0
    sweep = []
    buses = PtyBuses(config.path, list(config.buses), fifo + 10 if fifo > 0 else 0) if pty else None
    if fifo > 0 and not set_fifo(fifo):
        out["sched_fifo"] = 0  # not permitted: measured as SCHED_OTHER
    out["emulator"] = "sim-bus processes over ptys" if pty else "in-process sim:// ports"
    try:
        ports = buses.ports if buses else None
        out["realtime_50hz"] = _realtime(config, 50.0, seconds, ports)
        rates = sorted({50.0, 100.0} | {round(limit * f, 1) for f in (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0)})
        for rate in rates:
            r = _realtime(config, rate, sweep_s, ports)
            r["sustained"] = sustains(r)
            sweep.append(r)
            if r["sustained"]:
                sustained = max(sustained, rate)
    finally:
        if buses:
            buses.close()
    if fifo > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # the test-time run: as CI runs
        except OSError:
            pass
    out["load_average_after"] = os.getloadavg()
    out["rate_sweep"] = sweep
    out["sustained_rate_hz"] = sustained  # measured in real time
    out["sustained_over_limit"] = sustained / limit
    out["sustains_100hz"] = any(r["rate_hz"] == 100.0 and r["sustained"] for r in sweep)
    # An estimate, not a measurement: what would fit if the servo timing were exactly the model's (the
    # simulated clock charges every exchange its modelled time, the CPU p99 per tick is added on top).
    best, sim_sweep = 0.0, []
    for frac in (0.7, 0.8, 0.85, 0.9, 0.92, 0.94, 0.96, 0.98, 1.0):
        rate = round(limit * frac, 1)
        io_ms = _simulated_io_ms(config, rate)
        fits = io_ms + out["tick_cpu_ms_p99"] <= 1e3 / rate
        sim_sweep.append({"rate_hz": rate, "io_ms": io_ms, "fits_with_cpu_p99": fits})
        if fits:
            best = rate
    out["simulated_sweep"] = sim_sweep
    out["estimated_rate_hz"] = best
    out["estimated_over_limit"] = best / limit
    t0 = time.perf_counter()
    clock = SimClock()
    world = create_world(config, clock)
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3)))
    try:
        rt.loop.run(duration_s=60)
    finally:
        rt.close()
    out["sim_60s_test_time_s"] = time.perf_counter() - t0
    return out


def report(r: dict) -> str:
    rt = r["realtime_50hz"]
    lines = [f"bench loop on {r['machine']}; load average {r['load_average_before'][0]:.2f} before, "
             f"{r['load_average_after'][0]:.2f} after; real-time parts "
             + (f"SCHED_FIFO {r['sched_fifo']}" if r["sched_fifo"] else "SCHED_OTHER"),
             f"  tick CPU, waits and the emulator's CPU excluded: p50 {r['tick_cpu_ms_p50']:.3f} ms, "
             f"p99 {r['tick_cpu_ms_p99']:.3f} ms",
             "  by phase (p50 ms): " + ", ".join(f"{k} {v:.3f}" for k, v in r["phase_cpu_ms_p50"].items()),
             f"  real time ({r['emulator']}) at 50 Hz: lateness p50 {rt['lateness_ms_p50']:.3f} ms, p99 {rt['lateness_ms_p99']:.3f} ms, "
             f"{rt['overruns']} overruns in {rt['ticks']} ticks, tick wall p50 {rt['work_ms_p50']:.2f} ms",
             f"  bus timing model: {', '.join(f'{b} {v:.2f} ms' for b, v in r['bus_model_tick_ms'].items())} per tick"
             f" -> limit {r['bus_model_limit_hz']:.0f} Hz (the IMU's I2C drain, {r['imu_i2c_ms_at_limit']:.2f} ms, "
             "runs in parallel)",
             f"  real-time sweep ({r['emulator']}): " + ", ".join(
                 f"{s['rate_hz']:.0f} Hz: {s['overruns']} overruns/{s['ticks']}" for s in r["rate_sweep"]),
             f"  sustained in real time (<= {MAX_OVERRUN_FRACTION * 100:g}% overruns, measured): "
             f"{r['sustained_rate_hz']:.0f} Hz = {r['sustained_over_limit'] * 100:.0f}% of the model limit "
             f"{r['bus_model_limit_hz']:.0f} Hz; 100 Hz {'sustained' if r['sustains_100hz'] else 'NOT sustained'}",
             "  model estimate, not a measurement (modelled I/O p99 + CPU p99 per tick): " + ", ".join(
                 f"{x['rate_hz']:.0f} Hz {x['io_ms']:.2f}+{r['tick_cpu_ms_p99']:.2f} ms "
                 f"{'fits' if x['fits_with_cpu_p99'] else 'too slow'}" for x in r["simulated_sweep"]),
             f"  -> the model would allow {r['estimated_rate_hz']:.0f} Hz = {r['estimated_over_limit'] * 100:.0f}% "
             "of its limit",
             f"  60 s on the simulated clock: {r['sim_60s_test_time_s']:.2f} s of test time"]
    return "\n".join(lines)
