"""The fixed-rate control loop: read IMU and servos, observe, infer, make safe, write, hand off a record.

Absolute deadlines on a monotonic clock in integer nanoseconds; an overrun skips ahead to the next free
deadline and is counted, never burst. Per-phase timing and lateness statistics are kept. The same loop
runs on the real clock (robot, ``run --sim``) and on a simulated clock (tests, replay).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import signal
import threading
from dataclasses import dataclass, field

import numpy as np

from ..feetech.tables import decode_error_bits
from ..robot.hardware import Robot, RobotError
from ..timebase import Clock
from .observation import ObservationBuilder
from .policy import Policy
from .safety import (TORQUE_OFF_STATES, Monitor, State, TargetShaper, Transition, action_problem,
                     tilt_deg)

log = logging.getLogger("spiderbot.loop")
PHASES = ("imu", "bus_read", "sensors", "policy", "safety", "write", "log")  # sensors: imu || bus_read


@dataclass
class Command:
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    mode: str = "walk"        # walk | stand | sit
    estop: bool = False
    reset: bool = False
    source: str = "default"
    sequence: int = 0
    fresh: bool = True        # False once the source's timeout has passed

    def vector(self) -> np.ndarray:
        return np.array([self.vx, self.vy, self.wz], dtype=np.float32)


class FixedCommand:
    """A command source that never changes (``run --vx ..``, tests)."""

    def __init__(self, command: Command | None = None):
        self.command = command or Command()

    def latest(self, now_ns: int) -> Command:
        return self.command


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    consecutive_overruns: int = 0
    lateness_ns: list = field(default_factory=list)
    phase_ns: dict = field(default_factory=lambda: {p: [] for p in PHASES})
    work_ns: list = field(default_factory=list)
    max_samples: int = 100_000

    def add(self, lateness: int, phases: dict, work: int) -> None:
        if len(self.work_ns) >= self.max_samples:  # bounded memory for hours of running
            for v in (self.lateness_ns, self.work_ns, *self.phase_ns.values()):
                del v[: self.max_samples // 2]
        self.lateness_ns.append(lateness)
        self.work_ns.append(work)
        for p, v in phases.items():
            self.phase_ns[p].append(v)

    @staticmethod
    def pct(values, q) -> float:
        return float(np.percentile(values, q)) if len(values) else float("nan")


class ControlLoop:
    def __init__(self, config, robot: Robot, imu, policy: Policy, clock: Clock, *, commands=None,
                 recorder=None, notifier=None):
        self.cfg = config
        self.robot = robot
        self.imu = imu
        self.policy = policy
        self.clock = clock
        self.commands = commands or FixedCommand()
        self.recorder = recorder
        self.notifier = notifier
        self.period_ns = int(round(1e9 / config.control.rate_hz))
        self.builder = ObservationBuilder(policy.contract, config)
        n = len(robot.names)
        lower = np.array([j.limits[0] for j in robot.joints])
        upper = np.array([j.limits[1] for j in robot.joints])
        self.shaper = TargetShaper(lower, upper, config.safety.max_step_rad)
        self.default_pose = policy.contract.default_for(robot.names)
        idx = {name: i for i, name in enumerate(robot.names)}
        self.sit_pose = self.default_pose.copy()
        for name, q in config.safety.sit_pose.items():
            self.sit_pose[idx[name]] = q
        self.state = State.INIT
        self.transitions: list[Transition] = []
        self.faults: list[str] = []
        self.monitor = Monitor()
        self._servo_keys = [f"servo:{n}" for n in robot.names]
        self.stats = LoopStats()
        self.last_action = np.zeros(policy.contract.act_dim, dtype=np.float32)
        self.targets = np.zeros(n)
        self.tick = 0
        self._standup_from = np.zeros(n)
        self._standup_t0 = 0
        self._shutdown_t0 = 0
        self._stop = threading.Event()
        self._ready_sent = False
        self._stop_since = None
        self._command_vector = np.zeros(3, dtype=np.float32)
        self._last_walk = np.zeros(3, dtype=np.float32)
        self._stand_pose = self.default_pose
        self.last_imu = None
        self.last_state = None
        self.last_command = Command()
        self.last_obs = np.zeros(policy.contract.obs_dim, dtype=np.float32)
        self.last_raw_action = np.zeros(policy.contract.act_dim, dtype=np.float32)
        self.inference_ns = 0
        self.battery_v = float("nan")

    # -- state machine ------------------------------------------------------------------------------
    def _go(self, new: State, reason: str) -> None:
        if new == self.state:
            return
        tr = Transition(self.clock.now_ns(), self.tick, self.state, new, reason)
        self.transitions.append(tr)
        log.log(logging.WARNING if new in (State.FAULT, State.ESTOP) else logging.INFO,
                "%s -> %s: %s", self.state.value, new.value, reason)
        if new in (State.FAULT, State.ESTOP):
            self.faults.append(reason)
            self.robot.deactivate()
        old = self.state
        self.state = new
        if self.recorder:
            self.recorder.state(tr, list(self.faults))
        if self.notifier:
            # READY once the robot is up (standup done), or latched in a fault: either way started
            if not self._ready_sent and (old == State.STANDUP or new in (State.FAULT, State.ESTOP)):
                self._ready_sent = True
                self.notifier.ready(new.value)
            self.notifier.status(f"{new.value}: {reason}")

    def fault(self, reason: str) -> None:
        self._go(State.FAULT, reason)

    def request_stop(self) -> None:
        """Graceful stop (SIGTERM/SIGINT): stand, then sit or torque off, within safety.shutdown_s."""
        self._stop.set()

    # -- start-up -----------------------------------------------------------------------------------
    def start(self) -> None:
        """INIT -> IMU calibration -> STANDUP (torque on at a low limit, ramp to the default pose)."""
        self._go(State.IMU_CALIBRATION, "start")
        self.imu.estimate_gyro_bias()
        self._begin_standup("calibrated")

    def _begin_standup(self, reason: str) -> None:
        state = self.robot.read()
        self.robot.activate(torque_limit=self.cfg.safety.standup_torque_limit)
        self._standup_from = state.position.copy()
        self._standup_t0 = self.clock.now_ns()
        self.shaper.reset(self._standup_from)
        self.targets = self._standup_from.copy()
        self.monitor = Monitor()
        self._go(State.STANDUP, reason)

    # -- one tick -------------------------------------------------------------------------------------
    def step(self) -> None:
        clock = self.clock
        t0 = clock.now_ns()
        # the IMU (I2C) and the two servo buses (USB) are independent: read all three at once
        imu, rs = clock.parallel([self._read_imu, self.robot.read])
        t2 = clock.now_ns()
        cmd = self.commands.latest(t2)
        self.last_imu, self.last_state, self.last_command = imu, rs, cmd
        self._handle_command(cmd)
        obs = self.builder.build(imu.gyro, imu.projected_gravity, rs.position, rs.velocity,
                                 self.last_action, self._command_vector)
        action = None
        if self.state == State.RUNNING:
            action = self.policy.act(obs)
            self.last_obs = obs.copy()       # the builder reuses its buffer
            self.last_raw_action = action    # onnxruntime returns a new array each run
        t3 = clock.now_ns()
        self.inference_ns = t3 - t2
        self._check(imu, rs, action)
        targets = self._targets(action, rs)
        t4 = clock.now_ns()
        if self.state not in TORQUE_OFF_STATES and targets is not None:
            self.targets = self.shaper.shape(targets)
            self.robot.write(self.targets)
        t5 = clock.now_ns()
        if self.recorder:
            self.recorder.tick(self, t0)
        t6 = clock.now_ns()
        self._phases = {"imu": self._imu_ns, "bus_read": rs.io_ns, "sensors": t2 - t0, "policy": t3 - t2,
                        "safety": t4 - t3, "write": t5 - t4, "log": t6 - t5}
        self.tick += 1

    def _read_imu(self):
        t = self.clock.now_ns()
        reading = self.imu.read()
        self._imu_ns = self.clock.now_ns() - t
        return reading

    def _handle_command(self, cmd: Command) -> None:
        if self.state == State.SHUTDOWN:
            if cmd.estop and self.robot.active:  # stopping already: an e-stop only drops torque now
                self.robot.deactivate()
                self.faults.append(f"e-stop from {cmd.source} during shutdown")
                self._shutdown_t0 -= int(self.cfg.safety.shutdown_s * 1e9)
            return
        if cmd.estop and self.state != State.ESTOP:
            self._go(State.ESTOP, f"e-stop from {cmd.source}")
            return
        if cmd.reset and self.state in (State.ESTOP, State.FAULT) and not cmd.estop:
            try:
                self._begin_standup(f"reset from {cmd.source}")
                self.faults.clear()
            except RobotError as e:  # e.g. a servo still silent: stay latched, say why
                self.robot.deactivate()
                self.state = State.ESTOP if self.state == State.ESTOP else State.FAULT
                self.faults.append(f"reset refused: {e}")
            return
        walk = cmd.fresh and cmd.mode == "walk"
        self._stand_pose = self.sit_pose if cmd.fresh and cmd.mode == "sit" else self.default_pose
        if self.state == State.RUNNING:
            if walk:
                self._stop_since = None
                self._command_vector = self._last_walk = cmd.vector()
                return
            # stale or told to stop: ramp the velocity command to zero while the policy keeps
            # walking, so it brakes as it was trained to; then stand
            now = self.clock.now_ns()
            if self._stop_since is None:
                self._stop_since = now
            left = 1.0 - (now - self._stop_since) / (self.cfg.safety.stop_ramp_s * 1e9)
            if left > 0:
                self._command_vector = self._last_walk * np.float32(left)
                return
            self._stop_since = None
            self._go(State.STAND, "command stale" if not cmd.fresh else f"mode {cmd.mode}")
        elif self.state == State.STAND and walk:
            self.builder.reset()
            self.last_action[:] = 0
            self._go(State.RUNNING, f"walk command from {cmd.source}")
        self._command_vector = np.zeros(3, dtype=np.float32)

    def _check(self, imu, rs, action) -> None:
        if self.state in (State.FAULT, State.ESTOP, State.INIT, State.IMU_CALIBRATION):
            return
        s = self.cfg.safety
        m = self.monitor
        if action is not None:
            problem = action_problem(action, s.max_abs_action)
            if problem:
                return self.fault(problem)
            self.last_action[:] = action
        tilt = tilt_deg(imu.projected_gravity)
        if m.check("tilt", tilt > s.max_tilt_deg, s.tilt_ticks):
            return self.fault(f"tilt {tilt:.0f} deg > {s.max_tilt_deg:g} for {s.tilt_ticks} ticks")
        if m.check("imu", not imu.healthy, s.tilt_ticks):
            return self.fault(f"IMU unhealthy: {imu.reason}")
        for i, key in enumerate(self._servo_keys):
            if m.check(key, not rs.responded[i], s.unresponsive_ticks):
                return self.fault(f"servo {self.robot.names[i]} unresponsive for {s.unresponsive_ticks} ticks")
            if rs.error_bits[i]:
                bits = [b for b in decode_error_bits(int(rs.error_bits[i])) if b in s.fault_bits]
                if bits:
                    return self.fault(f"servo {self.robot.names[i]} reports {', '.join(bits)}")
        volts = [h.voltage for h in rs.health.values() if math.isfinite(h.voltage)]
        if volts:
            self.battery_v = min(volts)
            if m.check("battery", self.battery_v < s.battery_cutoff_v, s.battery_ticks):
                return self.fault(f"battery {self.battery_v:.2f} V below {s.battery_cutoff_v:g} V")
        if self.stats.consecutive_overruns >= s.overrun_limit:
            return self.fault(f"{self.stats.consecutive_overruns} consecutive overruns")

    def _targets(self, action, rs) -> np.ndarray | None:
        st = self.state
        if st == State.STANDUP:
            a = min(1.0, (self.clock.now_ns() - self._standup_t0) / (self.cfg.safety.standup_s * 1e9))
            if a >= 1.0:
                self.robot.set_torque_limit(1.0)
                self.builder.reset()
                self.last_action[:] = 0
                self._go(State.RUNNING if self.commands.latest(self.clock.now_ns()).fresh else State.STAND,
                         "standup complete")
            return self._standup_from + a * (self.default_pose - self._standup_from)
        if st == State.RUNNING and action is not None:
            return self.builder.targets(action, self.default_pose)
        if st == State.STAND:
            return self._stand_pose
        if st == State.SHUTDOWN:
            # first half: stand; second half: a linear ramp down to the sit pose; then torque off
            half = self.cfg.safety.shutdown_s / 2
            a = min(1.0, max(0.0, (self.clock.now_ns() - self._shutdown_t0) / 1e9 - half) / half)
            return self.default_pose + a * (self.sit_pose - self.default_pose)
        return None

    # -- running ----------------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, on_tick=None) -> None:
        """Start up, run until ``duration_s`` or a stop request, shut down. Torque is off on every exit."""
        try:
            self.start()
            next_ns = self.clock.now_ns()
            end_ns = None if duration_s is None else next_ns + int(duration_s * 1e9)
            while True:
                next_ns = self._wait(next_ns)
                if self._stop.is_set() and self.state != State.SHUTDOWN:
                    self._begin_shutdown()
                if end_ns is not None and self.clock.now_ns() >= end_ns and not self._stop.is_set():
                    self._stop.set()
                    self._begin_shutdown()
                self.step()
                if on_tick:
                    on_tick(self)
                if self.state == State.SHUTDOWN and \
                        self.clock.now_ns() - self._shutdown_t0 >= self.cfg.safety.shutdown_s * 1e9:
                    break
        finally:
            self.robot.deactivate()
            if self.notifier:
                self.notifier.stopping()

    def _begin_shutdown(self) -> None:
        self._shutdown_t0 = self.clock.now_ns()
        if self.state in (State.FAULT, State.ESTOP) or self.cfg.safety.on_shutdown == "torque_off":
            self._go(State.SHUTDOWN, "stop requested (torque off)")
            self._shutdown_t0 -= int(self.cfg.safety.shutdown_s * 1e9)  # nothing to ramp
        else:
            self._go(State.SHUTDOWN, "stop requested")

    def _wait(self, deadline: int) -> int:
        """Sleep to ``deadline``; record lateness; return the next deadline (skipping missed ones)."""
        now = self.clock.now_ns()
        on_time = True
        if self.tick:
            self.stats.add(self._tick_start - self._deadline, self._phases, now - self._tick_start)
            self.stats.ticks += 1
            if now > deadline + self.period_ns // 2:
                on_time = False
                missed = (now - deadline) // self.period_ns
                self.stats.overruns += missed
                self.stats.consecutive_overruns += 1
                deadline += missed * self.period_ns
            else:
                self.stats.consecutive_overruns = 0
        # alive and on time: ping, in FAULT and ESTOP too, or a watchdog restart would stand the
        # robot back up and undo the latch
        if on_time and self.notifier:
            self.notifier.watchdog(now)
        self.clock.sleep_until_ns(deadline)
        self._deadline = deadline
        self._tick_start = self.clock.now_ns()
        return deadline + self.period_ns

    def summary(self) -> dict:
        st = self.stats
        work = np.array(st.work_ns) / 1e6
        late = np.array(st.lateness_ns) / 1e6
        elapsed = (st.ticks / (1e9 / self.period_ns)) if st.ticks else 0.0
        return {
            "ticks": st.ticks, "overruns": st.overruns, "final_state": self.state.value,
            "faults": list(self.faults),
            "transitions": [(t.tick, t.old.value, t.new.value, t.reason) for t in self.transitions],
            "lateness_ms_p50": LoopStats.pct(late, 50), "lateness_ms_p99": LoopStats.pct(late, 99),
            "work_ms_p50": LoopStats.pct(work, 50), "work_ms_p99": LoopStats.pct(work, 99),
            "phase_ms_p50": {p: LoopStats.pct(np.array(v) / 1e6, 50) for p, v in st.phase_ns.items()},
            "battery_v": self.battery_v, "clamped": self.shaper.clamped, "rate_limited": self.shaper.rate_limited,
            "seconds": elapsed,
        }


def setup_realtime(priority: int, cpus: tuple[int, ...], lock_memory: bool) -> list[str]:
    """SCHED_FIFO, CPU affinity, mlockall and gc freezing where permitted; returns warnings, never raises."""
    from ..timebase import reduce_timer_slack
    warnings = []
    if not reduce_timer_slack():
        warnings.append("timer slack not reduced (prctl unavailable): sleeps may wake ~50 us late")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as e:
            warnings.append(f"SCHED_FIFO {priority} not permitted ({e}); running SCHED_OTHER")
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except (OSError, AttributeError) as e:
            warnings.append(f"CPU affinity {list(cpus)} not set ({e})")
    if lock_memory:
        warnings += _lock_memory()
    for t in threading.enumerate():  # names in the kernel too: per-thread CPU from /proc, top -H
        if t.native_id is not None and t is not threading.main_thread():
            try:
                with open(f"/proc/self/task/{t.native_id}/comm", "w") as f:
                    f.write(t.name[:15])
            except OSError:
                pass
    gc.collect()
    gc.freeze()
    return warnings


def _lock_memory() -> list[str]:
    """mlockall without locking what is only reserved. MCL_ONFAULT (Linux 4.4) locks each page when it
    is first touched instead of populating every mapping at once: the shared libraries' unused code,
    8 MB thread stacks and 64 MB malloc arena reservations would otherwise all become resident (about
    300 MB instead of 80). What the loop touches in its first ticks stays resident from then on. Thread
    stacks for threads started later are 1 MB, malloc arenas at most two."""
    import ctypes
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError as e:
        return [f"mlockall unavailable ({e})"]
    threading.stack_size(1 << 20)
    try:
        libc.mallopt(-8, 2)  # M_ARENA_MAX (glibc); elsewhere the symbol is missing: AttributeError
    except AttributeError:
        pass
    try:
        if libc.mlockall(1 | 2 | 4) == 0:  # MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT
            return []
        if ctypes.get_errno() == 22 and libc.mlockall(3) == 0:  # EINVAL: a kernel without MCL_ONFAULT
            return ["mlockall without MCL_ONFAULT (kernel < 4.4): every mapping is resident"]
    except AttributeError as e:
        return [f"mlockall unavailable ({e})"]
    return [f"mlockall failed ({os.strerror(ctypes.get_errno())}); raise LimitMEMLOCK"]


def install_signal_handlers(loop: ControlLoop) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: loop.request_stop())
