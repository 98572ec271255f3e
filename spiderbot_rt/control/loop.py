"""The fixed-rate control loop: read IMU and servos, observe, infer, make safe, write, hand off a record.

The scheduler only: the state machine is the supervisor's transition table (``supervisor.py``), every
fault trigger with its counters and windows is the ``FaultMonitor`` (``faults.py``), the standup and
shutdown poses come from the ``PoseSchedule`` (``poses.py``), and process set-up (priority, affinity,
memory locking, signals) is the service layer's (``service/process.py``). Each tick ends with one immutable
``TickRecord`` handed to the observers (``record.py``). Absolute deadlines on a monotonic clock in
integer nanoseconds; an overrun skips ahead to the next free deadline and is counted, never burst. Per-phase timing and lateness statistics are kept. The same loop
runs on the real clock (robot, ``run --sim``) and on a simulated clock (tests, replay).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..imu.mpu6050 import ImuError
from ..robot.hardware import Robot, RobotError
from ..timebase import Clock
from .observation import ObservationBuilder
from .policy import Policy
from .faults import IMU_CALIB, OTHER, POLICY, STALL, TORQUE, Cause, FaultMonitor, Measurement, classify
from .poses import PoseSchedule
from .record import Observers, SessionInfo, TickRecord, frozen
from .safety import State, TargetShaper
from .persist import StateStoreError
from .supervisor import LATCHED_STATES, TORQUED_STATES, Action, Event, LatchStore, Supervisor

log = logging.getLogger("spiderbot.loop")
PHASES = ("imu", "bus_read", "sensors", "policy", "safety", "write", "log")  # sensors: imu || bus_read
KEEP_OFF_INTERVAL_NS = 500_000_000   # latched: a servo read back with torque on is turned off again at most this often
# A reset's gyro calibration runs on the loop's thread while latched: at most this long (plus 0.25 s), so
# it ends inside the watchdog's latched bound (2 s, control/watchdog.py) whatever imu.bias_seconds is.
RESET_CALIBRATION_MAX_S = 1.5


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
    """The scheduler: runs one tick at a time and carries out what the supervisor decides.

    Public surface: ``run(duration_s)``, ``start()``, ``tick_once()``, ``run_for(seconds)`` (tests,
    replay), ``request_stop()``, ``summary()``, ``state`` and the read-only ``supervisor``. Everything an
    edge may know about a tick is in its ``TickRecord``, handed to ``observers``.
    """

    def __init__(self, config, robot: Robot, imu, policy: Policy, clock: Clock, *, commands=None,
                 recorder=None, observers=(), notifier=None, latch: LatchStore | None = None,
                 simulated: bool = False):
        self.config = config
        self.robot = robot
        self.imu = imu
        self.policy = policy
        self.clock = clock
        self.commands = commands or FixedCommand()
        self.observers = Observers([recorder, *observers], log)
        self.notifier = notifier
        self.simulated = simulated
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
        self.supervisor = Supervisor(latch=latch)
        self.faults: list[str] = []          # causes this run, cleared by a successful reset
        self._causes: list[Cause] = []       # the latched causes with their classes (what a reset re-checks)
        self.monitor = FaultMonitor(config.safety, robot.names, [j.bus for j in robot.joints], self.period_ns,
                                    fifo_imu=bool(getattr(imu, "fifo_mode", False)))
        self.poses = PoseSchedule(self.default_pose, self.sit_pose, config.safety.standup_s,
                                  config.safety.shutdown_s)
        self.stats = LoopStats()
        self.last_action = np.zeros(policy.contract.act_dim, dtype=np.float32)
        self.targets = np.zeros(n)
        self.tick = 0
        self.inference_ns = 0
        self.torque_problems: list[str] = []
        self.stalls: list[str] = []
        self._stop_requests = 0
        self._stops_handled = 0
        self._exit = False
        self._ready_sent = False
        self._stop_since = None
        self._command_vector = np.zeros(3, dtype=np.float32)
        self._last_walk = np.zeros(3, dtype=np.float32)
        self._stand_pose = self.default_pose
        self._pending: list = []  # transitions not yet carried by a tick record
        self._latched_as: State | None = None
        self._phases: dict = {}
        self._imu_ns = 0
        self._imu = None  # the IMU reading of the tick in progress (read while the buses answer)
        self._cmd: Command | None = None
        self._torque_epoch = 0   # Robot.reads when torque last went on or off
        self._fresh_torque = np.zeros(0, dtype=bool)
        self._last_keep_off = -10**18   # clock ns of the last keep-off round
        self._last_rs = None   # this tick's robot reading (saves a bus read when torque goes on)
        self._last_refusal: str | None = None
        self._duration_over = False
        self._deadline = 0
        self._tick_start = 0
        self._tick_t = 0
        self._final_torque_off = False
        self.torque_off_in_progress = False   # read by the watchdog's thread
        self._torque_off_done = False
        self._imu_recalibrated = False   # a reset calibrated the gyro the start-up could not
        self._next_deadline: int | None = None
        self._started = False
        self._begin_session = False   # run(): the state store proves itself before anything stands up
        self.session: SessionInfo | None = None

    # -- the supervisor's decisions, carried out ------------------------------------------------------
    @property
    def state(self) -> State:
        return self.supervisor.state

    @property
    def transitions(self):
        return self.supervisor.history

    @property
    def battery_v(self) -> float:
        """The lowest fresh servo supply voltage (nan while none is fresh)."""
        return self.monitor.battery_v

    @property
    def exiting(self) -> bool:
        """The tick loop has ended (an EXIT action): what is left is the final torque off."""
        return self._exit

    def _event(self, event: Event, reason) -> None:
        cause = classify(reason) if event == Event.FAULT else None
        reason = str(reason)
        old = self.supervisor.state
        before = len(self.supervisor.history)
        actions = self.supervisor.handle(event, reason, tick=self.tick, t_ns=self.clock.now_ns())
        new = self.supervisor.state
        for tr in self.supervisor.history[before:]:
            self._pending.append(tr)
            alarming = event in (Event.FAULT, Event.ESTOP)
            log.log(logging.WARNING if alarming else logging.INFO, "%s -> %s: %s", tr.old, tr.new, reason)
        if new == old and not self.supervisor.history[before:] and actions:
            log.info("%s: %s (%s)", new.value, reason, ", ".join(a.value for a in actions))
        if event == Event.RESET_REFUSED and reason != self._last_refusal:  # a held reset button: say it once
            log.warning("%s", reason)
            self.faults.append(reason)
        self._last_refusal = reason if event == Event.RESET_REFUSED else None
        if new != old and self.notifier:
            # READY once the robot is up (standup done), or latched: either way started. Sent before the
            # actions, so a nested transition (torque on failing -> FAULT) has the last word.
            if not self._ready_sent and (new == State.STAND or new in LATCHED_STATES):
                self._ready_sent = True
                self.notifier.ready(new.value)
            self.notifier.status(f"{new.value}: {reason}")
        for action in actions:
            self._do(action, event, reason, cause)

    def _do(self, action: Action, event: Event, reason: str, cause: Cause | None = None) -> None:
        if action == Action.TORQUE_OFF:
            self._torque_off()
            for p in self.torque_problems:
                log.error("torque off not verified: %s", p)
        elif action == Action.LATCH:
            self.faults.append(reason)
            if cause is not None:
                self._causes.append(cause)
            if self._latched_as is None:
                self.monitor.begin_latch()   # joint motion from here on, torque off, is a hand's
            if event == Event.ESTOP or self.supervisor.state == State.ESTOP:
                self._latched_as = State.ESTOP
            elif self._latched_as is None:
                self._latched_as = State.FAULT
            self.supervisor.persist(self._latched_as)
        elif action == Action.UNLATCH:
            self.faults.clear()
            self._causes.clear()
            self._latched_as = None
            self._imu_recalibrated = False
            self.monitor.reset()   # every counter and window: nothing that led to the fault trips again
        elif action == Action.TORQUE_ON:
            self._begin_standup()
        elif action == Action.FULL_TORQUE:
            self.robot.set_torque_limit(1.0)
            self.robot.set_speed_limit(None)
            self._reset_policy()
        elif action == Action.RESET_POLICY:
            self._reset_policy()
        elif action == Action.BEGIN_SHUTDOWN:
            self.poses.begin_shutdown(self.targets, self.clock.now_ns())
            if self.config.safety.on_shutdown == "torque_off":
                self._event(Event.SHUTDOWN_DONE, "shutdown: torque off (safety.on_shutdown)")
        elif action == Action.EXIT:
            self._exit = True

    def _torque_off(self) -> None:
        """The verified torque-off round (``safety.torque_retries``). ``torque_off_in_progress`` tells
        the watchdog the loop's thread is turning torque off itself (with silent servos a round takes
        far longer than a tick): it gets the latched bound meanwhile, whatever the state."""
        self._torque_epoch = getattr(self.robot, "reads", 0)
        self.torque_off_in_progress = True
        try:
            self.torque_problems = self.robot.deactivate(self.config.safety.torque_retries)
        finally:
            self.torque_off_in_progress = False
        self._torque_off_done = True   # until torque may come on again (_begin_standup)

    def _reset_policy(self) -> None:
        self.builder.reset()
        self.last_action[:] = 0

    def fault(self, reason) -> None:
        """Latch a FAULT: ``reason`` a ``faults.Cause`` or a text (classified)."""
        self._event(Event.FAULT, reason)

    def request_stop(self) -> None:
        """SIGTERM/SIGINT: stand, then sit or torque off, within safety.shutdown_s. A second request (or
        one while latched) ends at once with torque off. Safe to call from a signal handler."""
        self._stop_requests += 1

    # -- start-up -----------------------------------------------------------------------------------
    def _session(self) -> SessionInfo:
        return SessionInfo(
            robot=getattr(self.config, "robot", "spiderbot"), joint_names=tuple(self.robot.names),
            rate_hz=float(self.config.control.rate_hz),
            observation_terms={k: list(v) for k, v in self.policy.contract.offsets().items()},
            policy_metadata=dict(self.policy.metadata), policy_file=str(self.policy.path),
            policy_sha256=_sha256(self.policy.path), simulated=self.simulated,
            software_version=_version(),
            joint_limits=tuple((float(j.limits[0]), float(j.limits[1])) for j in self.robot.joints))

    def start(self) -> None:
        """INIT -> IMU calibration (torque off) -> pre-standup checks -> STANDUP; or straight to the
        latched state a previous run persisted."""
        if self._started:
            return
        self._started = True
        self.session = self._session()
        self.observers.start(self.session)
        self._event(Event.START, "start")
        store = self.supervisor.latch
        if self._begin_session:
            # StateStoreError: refused here, in IMU_CALIBRATION, torque off. What it found and wrote is
            # what this run acts on (never a second read: `safety latch --clear` may run in between)
            st = store.begin_session()
            previous = (State(st.state), [c.text for c in st.causes]) if st.latched else None
        else:
            previous = store.load()
        try:
            bias = self.imu.estimate_gyro_bias(cancelled=lambda: self._stop_requests > 0)
        except ImuError as e:
            bias = None
            if previous is not None:   # the earlier run's latch first: its causes and its state stay
                self._latch_previous(previous)
            self._event(Event.FAULT, f"IMU calibration failed: {e}")
        if self._stop_requests:
            self._stops_handled = self._stop_requests
            self._event(Event.STOP, "stop requested during IMU calibration")
            return
        if self.supervisor.latched:
            return
        if previous is not None:
            self._latch_previous(previous)
            return
        if bias is None:
            return
        problems = self._startup_problems()
        if self._stop_requests:  # a stop during the start-up reads: still no torque
            self._stops_handled = self._stop_requests
            self._event(Event.STOP, "stop requested during start-up")
            return
        cmd = self.commands.latest(self.clock.now_ns())
        if cmd.estop:
            self._event(Event.ESTOP, f"e-stop from {cmd.source} held at start-up")
            return
        if problems:
            self._event(Event.FAULT, "start-up check: " + "; ".join(problems))
            return
        self._event(Event.CALIBRATED, "calibrated; start-up checks passed")

    def _latch_previous(self, previous) -> None:
        """Latched as an earlier run left it: its causes (re-checked by class at the reset) and its state."""
        state, causes = previous
        self.supervisor.causes.extend(causes)  # the original causes; the reason below is not stored
        self._causes.extend(classify(c) for c in causes)
        # the restart's own line is no cause of its own: the causes above are what a reset re-checks
        self._event(Event.ESTOP if state == State.ESTOP else Event.FAULT,
                    Cause(OTHER, self.supervisor.latch.restart_reason()))

    def _startup_problems(self) -> list[str]:
        """Before any torque: read the sensors until every bus reported a supply voltage (bounded), then
        apply the reset checks (tilt, IMU, servos, battery)."""
        imu = rs = None
        least = self.config.safety.imu_stale_ticks + 1   # enough reads to see a frozen or silent IMU
        for k in range(max(least, 2 * max(1, len(self.robot.names)))):
            if self._stop_requests:
                return ["stop requested"]
            self.clock.sleep_ns(self.period_ns)  # as the loop would: new IMU samples, fresh health
            imu, rs = self._read_imu(), self.robot.read()
            self._last_rs = rs
            self.monitor.sense(imu, rs, self.clock.now_ns())
            if k + 1 >= least and math.isfinite(self.battery_v) and rs.responded.all():
                break
        problems = self.monitor.reset_problems(imu, rs, self.clock.now_ns(), settle=False)
        stored = self.supervisor.latch.check()   # no torque without a latch that persists
        return problems + [stored] if stored else problems

    def _begin_standup(self) -> None:
        s = self.config.safety
        state = self._last_rs if self._last_rs is not None else self.robot.read()
        self._torque_epoch = getattr(self.robot, "reads", 0)
        self._torque_off_done = False
        try:
            self.robot.activate(torque_limit=s.standup_torque_limit, speed_limit_rad_s=s.standup_speed_rad_s,
                                retries=s.torque_retries, state=state)
        except RobotError as e:
            self._event(Event.FAULT, f"torque on failed: {e}")
            return
        self.poses.begin_standup(state.position, self.clock.now_ns())
        self.shaper.reset(state.position)
        self.targets = state.position.copy()

    # -- one tick -------------------------------------------------------------------------------------
    def tick_once(self) -> TickRecord:
        """One tick: sense, decide, act, record. Returns the tick's record (also given to observers)."""
        clock = self.clock
        t0 = clock.now_ns()
        wall = time.time_ns()
        # the IMU (I2C) and the two servo buses (USB) are independent: the IMU is read while the
        # servos answer the first requests
        rs = self.robot.read(meanwhile=self._read_imu)
        imu = self._imu
        t2 = clock.now_ns()
        cmd = self._cmd = self.commands.latest(t2)
        self._last_rs = rs
        self._tick_t = rs.t_ns   # the monitor's time: when the servos were heard (or not), after a slow read too
        self.monitor.sense(imu, rs, rs.t_ns, torque_off=self.supervisor.latched and not self.robot.active)
        self._handle_command(cmd, imu, rs)
        obs = self.builder.build(imu.gyro, imu.projected_gravity, rs.position, rs.velocity,
                                 self.last_action, self._command_vector)
        action = None
        observation = None
        if self.state == State.RUNNING:
            action = self.policy.act(obs)       # onnxruntime returns a new array each run
            observation = obs.copy()            # the builder reuses its buffer
        t3 = clock.now_ns()
        self.inference_ns = t3 - t2
        tracking = self._check(rs.t_ns, imu, rs, action)
        targets = self._targets(action)
        t4 = clock.now_ns()
        shaped = sent = None
        if self.supervisor.torque_allowed and self.robot.active and targets is not None:
            shaped = self.targets = self.shaper.shape(targets)
            sent = self.robot.counts_for(shaped)
            self.robot.write_counts(sent)
        else:
            self._keep_torque_off(rs)
        t5 = clock.now_ns()
        record = TickRecord(
            tick=self.tick, scheduled_ns=self._deadline or t0, t_ns=t0, wall_ns=wall,
            state=self.state.value, torque_on=bool(self.robot.active), faults=tuple(self.faults),
            transitions=tuple(self._pending), imu=imu, joints=rs, battery_v=self.battery_v,
            command=cmd, observation=frozen(observation), action=frozen(action), targets=frozen(shaped),
            sent_counts=frozen(sent), phases_ns=self._phases, inference_ns=self.inference_ns,
            overruns=self.stats.overruns, tracking_error=frozen(tracking),
            command_vector=frozen(self._command_vector.copy()))
        self._pending = []
        self.observers.tick(record)
        t6 = clock.now_ns()
        # a new dict each tick: the one in the record is never changed
        self._phases = {"imu": self._imu_ns, "bus_read": rs.io_ns, "sensors": t2 - t0, "policy": t3 - t2,
                        "safety": t4 - t3, "write": t5 - t4, "log": t6 - t5}
        self.tick += 1
        self.last_record = record
        return record

    def next_tick(self) -> TickRecord:
        """Wait for the next deadline (the scheduler's sleep, lateness and overrun accounting, stall
        detection, watchdog ping), then run one tick. ``run_for`` is this in a loop."""
        if self._next_deadline is None:
            self._next_deadline = self.clock.now_ns()
        self._next_deadline = self._wait(self._next_deadline)
        return self.tick_once()

    step = tick_once  # older name

    def _read_imu(self):
        t = self.clock.now_ns()
        reading = self._imu = self.imu.read()
        self._imu_ns = self.clock.now_ns() - t
        return reading

    def _keep_torque_off(self, rs) -> None:
        """Not allowed torque (latched, not yet up): a servo whose fresh read-back says torque is on (it
        missed the broadcast, or something else turned it on) gets torque off again: one quick round, at
        most every ``KEEP_OFF_INTERVAL_NS`` (0.5 s of the clock, at any rate), so a silent servo cannot stall the loop (and its watchdog pings)."""
        on = self._torque_readback(rs)
        if on is None or not self.robot.buses or self.state == State.SHUTDOWN:
            return
        now = self.clock.now_ns()
        if np.any(on) and now - self._last_keep_off >= KEEP_OFF_INTERVAL_NS:   # time, not ticks: any rate
            self._last_keep_off = now
            names = [n for n, v in zip(self.robot.names, on) if v]
            log.error("torque read back on while %s: %s; torque off again", self.state.value, ", ".join(names))
            self._torque_epoch = getattr(self.robot, "reads", 0)
            self.torque_problems = self.robot.deactivate(1)

    def _torque_readback(self, rs):
        """Per joint, torque_enable as read back: True/False where the joint answered this tick and its
        value was read after the last torque change, else False (unknown counts as not on here; a joint
        that is silent is the unresponsive trigger's business). None when nothing is fresh."""
        on = getattr(rs, "torque_enabled", None)
        if on is None or len(on) != len(self.robot.names):
            return None
        epoch = self._torque_epoch
        fresh = np.array([ok and getattr(rs.health.get(n), "tick", 0) > epoch
                          for n, ok in zip(self.robot.names, rs.responded)], dtype=bool)
        if not fresh.any():
            return None
        self._fresh_torque = fresh
        return on & fresh

    def _handle_command(self, cmd: Command, imu, rs) -> None:
        st = self.state
        if cmd.estop:
            if st != State.ESTOP:
                self._event(Event.ESTOP, f"e-stop from {cmd.source}")
            return
        if cmd.reset and st in LATCHED_STATES:
            problems = self._reset_check(self._tick_t, imu, rs)
            if problems:
                self._event(Event.RESET_REFUSED, f"reset refused (from {cmd.source}): {'; '.join(problems)}")
            else:
                self._event(Event.RESET, f"reset from {cmd.source}")
            return
        walk = cmd.fresh and cmd.mode == "walk"
        self._stand_pose = self.sit_pose if cmd.fresh and cmd.mode == "sit" else self.default_pose
        if st == State.RUNNING:
            if walk:
                self._stop_since = None
                self._command_vector = self._last_walk = self._policy_command(cmd)
                return
            # stale or told to stop: ramp the velocity command to zero while the policy keeps
            # walking, so it brakes as it was trained to; then stand
            now = self.clock.now_ns()
            if self._stop_since is None:
                self._stop_since = now
            left = 1.0 - (now - self._stop_since) / (self.config.safety.stop_ramp_s * 1e9)
            if left > 0:
                self._command_vector = self._last_walk * np.float32(left)
                return
            self._stop_since = None
            self._event(Event.HALT, "command stale" if not cmd.fresh else f"mode {cmd.mode}")
        elif st == State.STAND and walk:
            self._event(Event.WALK, f"walk command from {cmd.source}")
            if self.state == State.RUNNING:
                self._command_vector = self._last_walk = self._policy_command(cmd)
                return
        self._command_vector = np.zeros(3, dtype=np.float32)

    def _policy_command(self, cmd: Command) -> np.ndarray:
        """The operator's forward/left/turn as the policy's command vector, clamped to its trained ranges
        (the contract's command map: the one place a command is shaped for the policy)."""
        return self.policy.contract.command_map.apply(cmd.vx, cmd.vy, cmd.wz)

    def _reset_check(self, t_ns: int, imu, rs) -> list[str]:
        """What a reset must pass: the monitor's re-check (fresh sensors; the IMU and every servo good for
        ``reset_settle_ms``; per latched cause class, ticks on time, a jammed joint moved by hand) plus
        what needs the policy or the buses: a policy cause needs its smoke inference to pass, a torque
        cause (or an unverified torque off) a torque-off round that reads back off on every servo."""
        problems = self.monitor.reset_problems(imu, rs, t_ns, self._causes)
        kinds = {c.kind for c in self._causes}
        if POLICY in kinds:
            problems += self._policy_smoke()
        if TORQUE in kinds or self.torque_problems:
            self._torque_epoch = getattr(self.robot, "reads", 0)
            self.torque_problems = self.robot.deactivate(1)
            problems += [f"torque off not verified: {p}" for p in self.torque_problems]
        stored = self.supervisor.latch.check()   # no torque without a latch that persists
        if stored:
            problems.append(stored)
        if not problems and IMU_CALIB in kinds and not self._imu_recalibrated:
            problems.append(self._recalibrate_imu())
        return problems

    def _recalibrate_imu(self) -> str:
        """The gyro calibration the start-up could not do, with torque off (latched), once everything
        else a reset needs is clear; bounded to one attempt (the loop's thread is busy meanwhile: the
        watchdog's latched bound is 2 s). This reset is refused either way: its readings are from
        before the calibration, so the next one re-checks fresh ones. Returns the refusal's text."""
        t0 = self.clock.now_ns()
        seconds = min(self.config.imu.bias_seconds, RESET_CALIBRATION_MAX_S)
        budget = int((seconds + 0.25) * 1e9)
        try:
            bias = self.imu.estimate_gyro_bias(
                seconds=seconds, cancelled=lambda: self._stop_requests > 0 or self.clock.now_ns() - t0 > budget)
        except ImuError as e:
            return f"IMU calibration failed again: {e}"
        if bias is None:
            return "IMU calibration did not finish (keep the robot still), reset again"
        self._imu_recalibrated = True
        return "IMU calibrated with torque off (the start-up could not): send the reset again"

    def _policy_smoke(self) -> list[str]:
        """The load-time smoke inference (``policy.smoke_check``, control/smoke.py: zero, default-pose and
        seeded random observations within what the robot can report), and nothing else: a stricter
        check here (observations the robot never feeds, such as commands past the trained ranges)
        would refuse, at every reset, a policy the load accepted. Its problems, or []."""
        from .smoke import smoke_check
        check = getattr(self.policy, "smoke_check", None)
        try:
            if callable(check):
                check(self.config)
            else:   # a policy object without the method: the same check
                smoke_check(self.policy, self.config)
        except Exception as e:   # PolicyError (one line); onnxruntime raises its own types
            return [f"policy smoke inference: {e}"]
        return []

    def _check(self, t_ns: int, imu, rs, action):
        """The monitor's triggers for this tick (all of them where torque may be on, the ones that
        still mean something while latched); a cause is a FAULT. Returns the tracking error."""
        readback = self._torque_readback(rs)
        m = Measurement(t_ns, imu, rs, self.targets, action, bool(self.robot.active), readback,
                        self._fresh_torque if readback is not None else None)
        st = self.state
        cause = self.monitor.check(st, m) or self.monitor.check_latched(st, m)
        if action is not None and not (cause is not None and cause.kind == POLICY):
            self.last_action[:] = self.builder.action_observation(action)   # what the next tick observes
        if cause is not None:
            self.fault(cause)
        return self.monitor.tracking_error

    def _targets(self, action) -> np.ndarray | None:
        """This tick's targets: the pose schedule's during standup and shutdown (the loop raises the
        events), the policy's while running, the held pose while standing."""
        st = self.state
        now = self.clock.now_ns()
        if st == State.STANDUP:
            pose, done = self.poses.standup(now)
            if done:
                self._event(Event.STANDUP_DONE, "standup complete")
                cmd = self._cmd  # this tick's command: latest() is called once per tick (it hands out edges)
                if self.state == State.STAND and cmd is not None and cmd.fresh and cmd.mode == "walk" \
                        and not cmd.estop:
                    self._event(Event.WALK, "standup complete, walk command fresh")
            return pose
        if st == State.RUNNING and action is not None:
            return self.builder.targets(action, self.default_pose)
        if st == State.STAND:
            return self._stand_pose
        if st == State.SHUTDOWN:
            return self.poses.shutdown(now)
        return None

    # -- running ----------------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, on_tick=None) -> dict:
        """Start up, run until ``duration_s`` or a stop request, shut down. Every exit path ends with
        torque off, verified by read-back (problems in ``summary()['torque_off_problems']``).

        A run that does not end here (a crash, a watchdog SIGKILL, a power cut) leaves its session marker
        behind, and the next run starts latched: the robot never stands up again unasked after an unclean
        end. An exception out of the loop latches a FAULT naming it before it propagates."""
        latch = self.supervisor.latch
        self._begin_session = True
        clean = False
        try:
            self.start()
            end_ns = None if duration_s is None else self.clock.now_ns() + int(duration_s * 1e9)
            self._run_ticks(end_ns, on_tick)
            clean = True
        except StateStoreError:
            raise   # refused at start-up: nothing persisted, nothing to add
        except BaseException as e:
            latch.save(State.FAULT, [*self.supervisor.causes,
                                     f"internal error in the control loop: {type(e).__name__}: {e}"])
            raise
        finally:
            # every EXIT row turns torque off (verified) just before: that round is the final one, not
            # run twice (with silent servos each round takes ~0.25 s per bus)
            done = self._exit and self._torque_off_done
            self._exit = True   # the tick loop has ended, an exception's way too: the watchdog's end bound
            if not done:
                self._torque_off()
            self._final_torque_off = True
            self._final_record()
            if self.torque_problems:
                log.error("final torque off NOT verified (exit code %d): %s", EXIT_CODES["torque_unverified"],
                          "; ".join(self.torque_problems))
            else:
                log.info("final torque off verified: every servo reads back torque off")
            if clean:
                latch.end_session()   # after the final torque off: a run killed before it is unclean
            if self.notifier:
                self.notifier.stopping()
            summary = self.summary()
            log.info("run summary: %s", json.dumps(_loggable(summary), default=str, allow_nan=False))
            # the transitions after the last tick record travel with the summary
            self.observers.stop({**summary, "unrecorded_transitions": self._pending})
            self._pending = []
        return summary

    def _final_record(self) -> None:
        """One last record after the final torque off, so the log ends as the robot did: the torque
        authority off and the joints as read after it (their torque_enable from the read-back). Skipped
        when no tick ever ran (nothing to compare against); an error reading is not the run's error."""
        if self._imu is None or self._last_rs is None:
            return
        # on the ticks' schedule like any other record: the next free deadline (a torque off that took
        # longer than a period misses deadlines, counted as overruns like any late tick)
        now = self.clock.now_ns()
        scheduled = self._next_deadline if self._next_deadline is not None else now
        if now > scheduled + self.period_ns // 2:
            missed = (now - scheduled) // self.period_ns + 1
            self.stats.overruns += missed
            scheduled += missed * self.period_ns
        self.clock.sleep_until_ns(scheduled)
        t0 = self.clock.now_ns()
        try:
            rs = self.robot.read()
        except Exception:   # a dead port at exit: the last reading stands; the problems say the rest
            rs = self._last_rs
        record = TickRecord(
            tick=self.tick, scheduled_ns=scheduled, t_ns=t0, wall_ns=time.time_ns(),
            state=self.state.value, torque_on=bool(self.robot.active), faults=tuple(self.faults),
            transitions=tuple(self._pending), imu=self._imu, joints=rs, battery_v=self.battery_v,
            command=self._cmd or Command(source="none"), observation=None, action=None, targets=None,
            sent_counts=None, phases_ns=self._phases, inference_ns=0, overruns=self.stats.overruns)
        self._pending = []
        self.observers.tick(record)
        self.tick += 1
        self.last_record = record

    def run_for(self, seconds: float, on_tick=None) -> None:
        """Run ticks on the loop's clock for ``seconds`` (or until an exit), without starting or
        shutting down: tests and replay drive the loop with this after ``start()``."""
        self._run_ticks(self.clock.now_ns() + int(seconds * 1e9), on_tick, stop_at_end=False)

    def _run_ticks(self, end_ns, on_tick, stop_at_end: bool = True) -> None:
        if self._next_deadline is None:
            self._next_deadline = self.clock.now_ns()
        while not self._exit:
            if not stop_at_end and end_ns is not None and self.clock.now_ns() >= end_ns:
                return
            self._next_deadline = self._wait(self._next_deadline)
            if stop_at_end and end_ns is not None and self.clock.now_ns() >= end_ns and not self._duration_over:
                self._duration_over = True
                self._stop_requests += 1  # the end of --duration counts as one stop request
            if self._stop_requests > self._stops_handled:
                self._stops_handled = self._stop_requests
                self._event(Event.STOP, "stop requested")
                if self._exit:
                    break
            self.tick_once()
            if on_tick:
                on_tick(self.last_record)
            if self.state == State.SHUTDOWN and self.poses.shutdown_done(self.clock.now_ns()):
                self._event(Event.SHUTDOWN_DONE, "shutdown complete")

    def _wait(self, deadline: int) -> int:
        """Sleep to ``deadline``; record lateness; return the next deadline (skipping missed ones). The
        missed deadlines go to the monitor (stalls, repeated stalls, overruns): a stall is a FAULT where
        torque may be on, or a warning, as ``safety.stall_action`` says."""
        now = self.clock.now_ns()
        on_time = True
        if self.tick:
            self.stats.add(self._tick_start - self._deadline, self._phases, now - self._tick_start)
            self.stats.ticks += 1
            missed = 0
            if now > deadline + self.period_ns // 2:
                on_time = False
                missed = (now - deadline) // self.period_ns + 1
                self.stats.overruns += missed
                deadline += missed * self.period_ns
            cause = self.monitor.timing(now, missed, now - self._tick_start, self.state, self.tick)
            self.stats.consecutive_overruns = self.monitor.consecutive_late
            if cause is not None:
                if cause.kind == STALL:
                    self.stalls.append(cause.text)
                if cause.kind == STALL and (self.config.safety.stall_action != "fault"
                                              or self.state not in TORQUED_STATES):
                    log.warning("%s", cause.text)
                else:
                    self.fault(cause)
        # alive and on time: ping, in FAULT and ESTOP too, or a watchdog restart would stand the
        # robot back up and undo the latch (the latch also persists, so a restart starts latched)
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
        latched = self.supervisor.latched or bool(self.supervisor.causes)
        ended = ("estop" if self._latched_as == State.ESTOP or self.state == State.ESTOP else "fault") \
            if latched else "clean"
        return {
            "ticks": st.ticks, "overruns": st.overruns, "final_state": self.state.value,
            "ended": ended, "latched": latched, "causes": list(self.supervisor.causes),
            "faults": list(self.faults), "stalls": list(self.stalls),
            "torque_off_problems": list(self.torque_problems),
            # the final torque off (None until run() has done it): False gives its own exit code
            "torque_off_verified": (not self.torque_problems) if self._final_torque_off else None,
            "transitions": [(t.tick, t.old, t.new, t.reason) for t in self.transitions],
            "lateness_ms_p50": LoopStats.pct(late, 50), "lateness_ms_p99": LoopStats.pct(late, 99),
            "work_ms_p50": LoopStats.pct(work, 50), "work_ms_p99": LoopStats.pct(work, 99),
            "phase_ms_p50": {p: LoopStats.pct(np.array(v) / 1e6, 50) for p, v in st.phase_ns.items()},
            "battery_v": self.battery_v, "clamped": self.shaper.clamped, "rate_limited": self.shaper.rate_limited,
            "seconds": elapsed,
            "policy": {"rate_hz": self.policy.contract.rate_hz, "rate_source": self.policy.contract.rate_source,
                       "command": self.policy.contract.command_map.describe()},
        }


# how a run ended -> the process's exit code (2: refused to start, 1: internal error, from the CLI; 5: the
# watchdog ended the run, control/watchdog.py, which exits the process itself). 6 outranks every other
# code, the watchdog's and an internal error's included (daemon.run marks the exception)
EXIT_CODES = {"clean": 0, "fault": 3, "estop": 4, "torque_unverified": 6}


def exit_code(summary: dict) -> int:
    """The exit code of a run: an unverified final torque off outranks how it ended (a servo may still
    hold torque: the one thing the operator must be told)."""
    if summary.get("torque_off_verified") is False:
        return EXIT_CODES["torque_unverified"]
    return EXIT_CODES.get(summary.get("ended", "clean"), 1)


def _loggable(summary: dict) -> dict:
    """The summary as strict JSON (non-finite numbers as null, as the log writes them elsewhere)."""
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return clean(summary)


def _sha256(path) -> str:
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except (OSError, TypeError):
        return ""


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("spiderbot_rt")
    except Exception:  # not installed (a source tree on PYTHONPATH)
        return "0+unknown"
