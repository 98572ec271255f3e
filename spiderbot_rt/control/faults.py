"""The fault monitor: every safety trigger, with every counter, window and buffer it needs, and nothing else.

Pure: no I/O, no clock of its own, no supervisor. The loop hands it each tick's measurement (IMU reading,
servo reading, policy action, the targets the servos were last sent, torque read-back) with the
supervisor's state and the tick's time, and gets back a ``Cause`` or None; it hands it the scheduler's
timing (missed deadlines, the gap) the same way. ``reset()`` (the supervisor's UNLATCH action) clears
every counter and window, so a reset never trips on what led to the fault it cleared.

Counters count time as well as ticks. A silent servo makes its tick slow (reply allowance x retries), so
"5 ticks" can last 300 ms; a consecutive run (``Streak``) therefore fires when it reaches its ticks *or*
has lasted that many nominal periods. Intermittent faults are caught by windows (``Window``, "k of the
last n" in time): the time a condition held within the last ``window_ms``, each tick counting for the
interval since the one before, at most two periods. Limits in milliseconds mean the same at 40, 50 and 100 Hz.

Which triggers run where:

* torqued states (STANDUP, RUNNING, STAND, SHUTDOWN): ``check`` - all of them, but in SHUTDOWN not lost
  torque, tracking and jam (sitting down: the ramp's error; the exit turns torque off anyway);
* latched states (FAULT, ESTOP): ``check_latched`` - servo error bits (overheat included: the servo
  sets it from its own temperature against its EEPROM limit) and the battery: each new cause fires once
  (a held condition is one cause, not one per tick), so the table's (FAULT, FAULT) and (ESTOP, FAULT)
  rows record it;
* every state: ``sense`` keeps the IMU's staleness, the fresh battery figure and the runs a reset asks
  for (IMU healthy and fresh, every servo answering, ticks on time; joints moved by hand while torque is
  off); ``timing`` the missed deadlines.

``reset_problems`` is the re-check a reset (and the start-up) must pass, per latched cause class.
"""

from __future__ import annotations

import collections
import math
import re
from dataclasses import dataclass, field

import numpy as np

from ..feetech.tables import decode_error_bits
from .safety import State, action_problem, tilt_deg
from .supervisor import LATCHED_STATES as LATCHED
from .supervisor import TORQUED_STATES as TORQUED

# cause classes: what a reset must re-check for each (see FaultMonitor.reset_problems)
TILT, IMU, IMU_STALE, BUS, SILENT, BITS, TORQUE, BATTERY, OVERRUNS, STALL, TRACKING, JAM, POLICY, OTHER = (
    "tilt", "imu", "imu_stale", "bus", "silent", "bits", "torque", "battery", "overruns", "stall", "tracking",
    "jam", "policy", "other")
IMU_CALIB = "imu_calibration"   # the start-up's gyro calibration failed: a reset calibrates first (the loop's)
TIMING_KINDS = frozenset({OVERRUNS, STALL})
MOTION_KINDS = frozenset({TRACKING, JAM})


@dataclass(frozen=True)
class Cause:
    """Why a trigger fired: ``text`` (what the supervisor latches and the log shows), its class ``kind``
    and the joint (or bus) it names."""

    kind: str
    text: str
    joint: str | None = None
    key: object = field(default=None, compare=False, repr=False)   # a held condition's identity

    def __str__(self) -> str:
        return self.text


_CLASSIFY = [  # the texts this module writes, so a cause persisted as text (an earlier run's) keeps its class
    # the watchdog's (watchdog.py: "watchdog: <why> (loop thread at ...)"): the loop's thread stalled or
    # blocked, whatever its text names after that (a torque off, a frame): a stall, first
    (re.compile(r"^watchdog: "), STALL),
    (re.compile(r"servo (\w+) tracking error"), TRACKING),
    (re.compile(r"servo (\w+) does not follow"), JAM),
    (re.compile(r"non-finite policy output|policy output .* exceeds|policy smoke"), POLICY),
    (re.compile(r"consecutive overruns"), OVERRUNS),
    (re.compile(r"stall|deadlines missed"), STALL),
    (re.compile(r"servo (\w+) lost torque|torque o(n|ff)"), TORQUE),
    (re.compile(r"IMU calibration failed"), IMU_CALIB),
    (re.compile(r"IMU stale"), IMU_STALE),
    (re.compile(r"IMU"), IMU),
    (re.compile(r"servo (\w+) unresponsive|no answer"), SILENT),
    (re.compile(r"bus (\w+):"), BUS),
    (re.compile(r"servo (\w+) reports"), BITS),
    (re.compile(r"battery"), BATTERY),
    (re.compile(r"tilt"), TILT),
]


def classify(text) -> Cause:
    """A latched cause as a ``Cause`` (a ``Cause`` stays itself; a text, e.g. from the persisted latch of
    an earlier run, gets the class of the first pattern it matches, else ``other``)."""
    if isinstance(text, Cause):
        return text
    for pattern, kind in _CLASSIFY:
        m = pattern.search(text)
        if m:
            joint = m.group(1) if m.groups() and m.group(1) else None
            return Cause(kind, text, joint)
    return Cause(OTHER, text)


class Streak:
    """A consecutive run of a condition: fires when it reaches ``ticks`` ticks or has lasted ``ticks``
    nominal periods, counted from one period before its first tick (slow ticks count by their time; a
    gap before the run, such as a loop stall, does not). Plain Python: a few of these run every tick."""

    __slots__ = ("ticks", "period_ns", "limit_ns", "count", "start_ns")

    def __init__(self, ticks: int, period_ns: int):
        self.ticks = int(ticks)
        self.period_ns = int(period_ns)
        self.limit_ns = self.ticks * self.period_ns
        self.reset()

    def reset(self) -> None:
        self.count = 0
        self.start_ns = 0   # the run's start: one period before its first tick

    def update(self, bad: bool, t_ns: int) -> bool:
        if not bad:
            self.count = 0
            return False
        if not self.count:
            self.start_ns = t_ns - self.period_ns
        self.count += 1
        return self.count >= self.ticks or t_ns - self.start_ns >= self.limit_ns

    def duration_ns(self, t_ns: int) -> int:
        return t_ns - self.start_ns if self.count else 0


class StreakSet:
    """One ``Streak`` per channel (servo, bus), updated from the list of channels whose condition holds."""

    def __init__(self, ticks: int, period_ns: int, n: int):
        self.ticks = int(ticks)
        self.period_ns = int(period_ns)
        self.limit_ns = self.ticks * self.period_ns
        self.n = n
        self.reset()

    def reset(self) -> None:
        self.count = [0] * self.n
        self.start_ns = [0] * self.n

    def update(self, bad, t_ns: int) -> int:
        """``bad``: the channels whose condition holds this tick. Returns the first that fires, or -1."""
        if not bad:
            if any(self.count):
                self.count = [0] * self.n
            return -1
        first = -1
        count, start = self.count, self.start_ns
        for i in range(self.n):
            if i in bad:
                if not count[i]:
                    start[i] = t_ns - self.period_ns
                c = count[i] = count[i] + 1
                if first < 0 and (c >= self.ticks or t_ns - start[i] >= self.limit_ns):
                    first = i
            else:
                count[i] = 0
        return first

    def duration_ns(self, i: int, t_ns: int) -> int:
        return t_ns - self.start_ns[i] if self.count[i] else 0


class WindowSet:
    """"k of the last n" in time, per channel: the time a condition held within the last ``window_ns``
    (each tick stands for the interval since the one before, at most two periods: a slow tick counts
    more, a loop stall before it not as the condition's); a channel fires at ``limit_ns``."""

    def __init__(self, window_ns: int, limit_ns: int, period_ns: int, n: int = 1):
        self.window_ns = int(window_ns)
        self.limit_ns = int(limit_ns)
        self.period_ns = int(period_ns)
        self.n = n
        self.reset()

    def reset(self) -> None:
        self._q: collections.deque = collections.deque()   # (t_ns, dt_ns, channels)
        self.held_ns = [0] * self.n
        self._last: int | None = None

    def update(self, bad, t_ns: int) -> int:
        """``bad``: the channels whose condition holds this tick. Returns the channel over its limit that
        held longest, or -1."""
        dt = self.period_ns if self._last is None else min(max(0, t_ns - self._last), 2 * self.period_ns,
                                                           self.window_ns)
        self._last = t_ns
        held, q = self.held_ns, self._q
        if bad:
            bad = tuple(bad)
            q.append((t_ns, dt, bad))
            for i in bad:
                held[i] += dt
        while q and q[0][0] <= t_ns - self.window_ns:
            _, d, gone = q.popleft()
            for i in gone:
                held[i] -= d
        if not q:
            return -1
        best = -1
        for i in range(self.n):
            if held[i] >= self.limit_ns and (best < 0 or held[i] > held[best]):
                best = i
        return best


class Window(WindowSet):
    """A ``WindowSet`` of one channel: ``update(bad, t)`` -> whether it fires; ``held`` its time."""

    def __init__(self, window_ns: int, limit_ns: int, period_ns: int):
        super().__init__(window_ns, limit_ns, period_ns, 1)

    def update(self, bad: bool, t_ns: int) -> bool:   # type: ignore[override]
        return super().update((0,) if bad else (), t_ns) == 0

    @property
    def held(self) -> int:
        return self.held_ns[0]


@dataclass
class Measurement:
    """What one tick measured and what it had commanded, as the monitor needs it."""

    t_ns: int
    imu: object                       # imu.mpu6050.ImuReading
    joints: object                    # robot.hardware.RobotState
    targets: np.ndarray               # the targets last sent (rad), the tracking reference
    action: np.ndarray | None = None  # this tick's raw policy output (RUNNING)
    torque_active: bool = False       # the robot's torque authority (Robot.active)
    torque_readback: np.ndarray | None = None  # per joint torque on as read back after the last change
    torque_fresh: np.ndarray | None = None     # per joint: that read-back is fresh


def _lasted(count: int, ticks: int, duration_ns: int) -> str:
    """How long a run lasted, as its trigger saw it: ``5 ticks``, or ``220 ms (2 ticks)`` when its time
    reached the limit first (slow ticks)."""
    return f"{count} ticks" if count >= ticks else f"{duration_ns / 1e6:.0f} ms ({count} ticks)"


def _ms(ms: float) -> int:
    return int(round(ms * 1e6))


class FaultMonitor:
    def __init__(self, safety, names, joint_bus, period_ns: int, *, fifo_imu: bool = False):
        """``safety``: the config's safety section; ``names``: joints in the robot's order;
        ``joint_bus``: the bus of each joint; ``fifo_imu``: the IMU reports its FIFO's sample count (0:
        no new sample)."""
        s = self.safety = safety
        self.names = tuple(names)
        self.joint_bus = tuple(joint_bus)
        self.buses = tuple(dict.fromkeys(joint_bus))
        self.period_ns = int(period_ns)
        self.fifo_imu = fifo_imu
        n = len(self.names)
        p = self.period_ns
        self.tilt = Streak(s.tilt_ticks, p)
        self.imu_bad = Streak(s.tilt_ticks, p)
        self.stale = Streak(s.imu_stale_ticks, p)
        self.battery = Streak(s.battery_ticks, p)
        self.bus = StreakSet(s.unresponsive_ticks, p, len(self.buses))
        self.silent = StreakSet(s.unresponsive_ticks, p, n)
        self.tracking = Streak(s.tracking_ticks, p)
        self.imu_window = Window(_ms(s.imu_window_ms), _ms(s.imu_window_limit_ms), p)
        self.stale_window = Window(_ms(s.imu_stale_window_ms), _ms(s.imu_stale_window_limit_ms), p)
        self.silent_window = WindowSet(_ms(s.unresponsive_window_ms), _ms(s.unresponsive_window_limit_ms), p, n)
        self.tracking_window = WindowSet(_ms(s.tracking_window_ms), _ms(s.tracking_window_limit_ms), p, n)
        self.health_max_age = 2 * max(5, n)   # ticks: the rotating health read covers every servo within this
        self.settle_ns = _ms(s.reset_settle_ms)
        self._stuck_n = int(s.stuck_ticks)
        self.stale_ticks = 0
        self._stale_now = False
        self.battery_v = float("nan")
        self.tracking_error: np.ndarray | None = None
        self._last_frame = None
        self._imu_ok_since: int | None = None
        self._servos_ok_since: int | None = None
        self._on_time_since: int | None = None
        self._latch_t: int | None = None
        self._hand_lo = np.full(n, np.inf)
        self._hand_hi = np.full(n, -np.inf)
        self.reset()

    def reset(self) -> None:
        """Clear every counter, window and buffer a trigger keeps (the UNLATCH action). What a reset's
        re-check needs (the runs of good ticks, the fresh battery, the IMU's last frame) is measurement,
        not a count toward a fault, and stays."""
        for c in (self.tilt, self.imu_bad, self.stale, self.battery, self.bus, self.silent, self.tracking,
                  self.imu_window, self.stale_window, self.silent_window, self.tracking_window):
            c.reset()
        self.consecutive_late = 0
        self._missed: collections.deque = collections.deque()   # (t_ns, missed deadlines), the last second
        self._missed_sum = 0
        self._track_buf = np.zeros((2, self._stuck_n, len(self.names)))
        self._track_fill = 0
        self._active: set = set()   # latched-state causes already recorded (a held condition fires once)

    # -- every tick, every state ---------------------------------------------------------------------
    def sense(self, imu, rs, t_ns: int, *, torque_off: bool = False) -> None:
        """Staleness, the fresh battery figure and the runs of good ticks a reset asks for.
        ``torque_off``: the servos are known off (latched): joint motion now is a hand's."""
        stale = self._frame_stale(imu)
        self.stale_ticks = self.stale_ticks + 1 if stale else 0
        self._stale_now = stale
        volts = self._fresh_volts(rs)
        self.battery_v = min(volts) if volts else float("nan")
        imu_ok = bool(imu.healthy) and not stale
        if not imu_ok:
            self._imu_ok_since = None
        elif self._imu_ok_since is None:
            self._imu_ok_since = t_ns
        servos_ok = bool(rs.responded.all()) and not getattr(rs, "bus_errors", {})
        if not servos_ok:
            self._servos_ok_since = None
        elif self._servos_ok_since is None:
            self._servos_ok_since = t_ns
        if torque_off and self._latch_t is None:
            self._latch_t = t_ns
        # a hand's motion counts once the robot has settled after torque went off (a leg sagging under
        # gravity right after the fault is not a joint shown to move freely)
        if torque_off and t_ns - self._latch_t >= self.settle_ns:
            seen = rs.responded
            self._hand_lo[seen] = np.minimum(self._hand_lo[seen], rs.position[seen])
            self._hand_hi[seen] = np.maximum(self._hand_hi[seen], rs.position[seen])

    def begin_latch(self) -> None:
        """Entering a latched state: joint motion from ``reset_settle_ms`` after now (torque off) is what
        a hand did."""
        self._latch_t = None
        self._hand_lo[:] = np.inf
        self._hand_hi[:] = -np.inf

    def hand_moved(self) -> np.ndarray:
        return np.where(np.isfinite(self._hand_lo), self._hand_hi - self._hand_lo, 0.0)

    def _frame_stale(self, imu) -> bool:
        """No new sample this tick (FIFO mode), or a frame identical to the last one (a frozen chip still
        answers, but noise never repeats to the last bit)."""
        if self.fifo_imu and imu.samples == 0:
            return True
        frame = (tuple(imu.accel), tuple(imu.gyro))
        same = frame == self._last_frame
        self._last_frame = frame
        return same

    def _fresh_volts(self, rs) -> list[float]:
        """Supply voltages of the servos that answered this tick, read within ``health_max_age`` ticks: a
        silent servo's last figure is never carried forward."""
        now, age, health = getattr(rs, "tick", 0), self.health_max_age, rs.health
        return [h.voltage for name, ok in zip(self.names, rs.responded.tolist())
                if ok and (h := health.get(name)) is not None and 0 <= now - h.tick <= age and h.tick >= 0
                and math.isfinite(h.voltage)]

    # -- the scheduler's timing ----------------------------------------------------------------------
    def timing(self, now_ns: int, missed: int, gap_ns: int, state: State, tick: int = 0) -> Cause | None:
        """After each tick: ``missed`` deadlines (0: on time), ``gap_ns`` from the tick's start to now.
        One gap that misses more than ``overrun_limit`` deadlines is a stall (said in every state: the
        caller faults only where torque may be on, as ``stall_action`` says); in torqued states so are more
        than twice that many missed within the last second, and ``overrun_limit`` late ticks in a row
        (overruns)."""
        s = self.safety
        if missed:
            self._on_time_since = None
            self.consecutive_late += 1
        else:
            self.consecutive_late = 0
            if self._on_time_since is None:
                self._on_time_since = now_ns
        q = self._missed
        if missed:
            q.append((now_ns, missed))
            self._missed_sum += missed
        while q and q[0][0] <= now_ns - 1_000_000_000:
            self._missed_sum -= q.popleft()[1]
        if missed > s.overrun_limit:
            return Cause(STALL, f"stall of {gap_ns / 1e6:.0f} ms at tick {tick}: {missed} deadlines missed")
        if state not in TORQUED:
            return None
        if self._missed_sum > 2 * s.overrun_limit:
            lost = self._missed_sum
            q.clear()
            self._missed_sum = 0
            return Cause(STALL, f"{lost} deadlines missed within the last second (repeated stalls)")
        if self.consecutive_late >= s.overrun_limit:
            return Cause(OVERRUNS, f"{self.consecutive_late} consecutive overruns")
        return None

    # -- torqued states ----------------------------------------------------------------------------------
    def check(self, state: State, m: Measurement) -> Cause | None:
        """Every trigger, in the states where torque may be on (None elsewhere). Every counter and window
        is updated every tick (a trigger later in the list still counts this tick); the first cause in
        the list below wins. Sets ``tracking_error`` (rad per joint while torque is active, else None)."""
        self.tracking_error = None
        if state not in TORQUED:
            return None
        s = self.safety
        imu, rs, t = m.imu, m.joints, m.t_ns
        found: list[Cause] = []
        add = found.append
        if m.action is not None:
            problem = action_problem(m.action, s.max_abs_action)
            if problem:
                add(Cause(POLICY, problem))
        tilt = tilt_deg(imu.projected_gravity)
        if self.tilt.update(tilt > s.max_tilt_deg, t):
            add(Cause(TILT, f"tilt {tilt:.0f} deg > {s.max_tilt_deg:g} for {s.tilt_ticks} ticks"))
        unhealthy = not imu.healthy
        if self.imu_bad.update(unhealthy, t):
            add(Cause(IMU, f"IMU unhealthy: {imu.reason}"))
        if self.imu_window.update(unhealthy, t):
            add(Cause(IMU, f"IMU unhealthy for {self.imu_window.held / 1e6:.0f} ms of the last "
                           f"{s.imu_window_ms:g} ms (intermittent; last: {imu.reason or 'healthy'})"))
        stale = self._stale_now
        if self.stale.update(stale, t):
            lasted = _lasted(self.stale.count, s.imu_stale_ticks, self.stale.duration_ns(t))
            add(Cause(IMU_STALE, f"IMU stale: no new sample for {lasted}"))
        if self.stale_window.update(stale, t):
            add(Cause(IMU_STALE, f"IMU stale for {self.stale_window.held / 1e6:.0f} ms of the last "
                                 f"{s.imu_stale_window_ms:g} ms (intermittent)"))
        bus_errors = getattr(rs, "bus_errors", {})
        failed = [k for k, b in enumerate(self.buses) if b in bus_errors] if bus_errors else ()
        k = self.bus.update(failed, t)
        if k >= 0:
            b = self.buses[k]
            lasted = _lasted(self.bus.count[k], s.unresponsive_ticks, self.bus.duration_ns(k, t))
            add(Cause(BUS, f"bus {b}: port failed for {lasted} ({bus_errors[b]})", b))
        # silent servos; a failed bus is named as its bus
        silent = () if rs.responded.all() else \
            [i for i, ok in enumerate(rs.responded.tolist()) if not ok and self.joint_bus[i] not in bus_errors]
        i = self.silent.update(silent, t)
        if i >= 0:
            lasted = _lasted(self.silent.count[i], s.unresponsive_ticks, self.silent.duration_ns(i, t))
            add(Cause(SILENT, f"servo {self.names[i]} unresponsive for {lasted}", self.names[i]))
        i = self.silent_window.update(silent, t)
        if i >= 0:
            add(Cause(SILENT, f"servo {self.names[i]} unresponsive for {self.silent_window.held_ns[i] / 1e6:.0f}"
                              f" ms of the last {s.unresponsive_window_ms:g} ms (intermittent)", self.names[i]))
        bits = self._error_bits(rs, bus_errors)
        if bits:
            add(bits)
        if m.torque_readback is not None and m.torque_active and state != State.SHUTDOWN:
            limp = [n for n, on, f in zip(self.names, m.torque_readback, m.torque_fresh) if f and not on]
            if limp:
                add(Cause(TORQUE, f"servo {limp[0]} lost torque (reset or brown-out?)"
                          + (f" and {len(limp) - 1} more" if len(limp) > 1 else ""), limp[0]))
        battery = self._battery(t)
        if battery:
            add(battery)
        if m.torque_active:
            error = np.abs(m.targets - rs.position)
            error[~np.asarray(rs.responded, dtype=bool)] = 0.0
            self.tracking_error = error
            if state != State.SHUTDOWN:   # sitting down: an error is the ramp's, and a jam no longer matters
                found += self._tracking(error, t)
                jam = self._stuck_joint(m.targets, rs)
                if jam:
                    add(jam)
        return self._first(found)

    def _first(self, found: list[Cause]) -> Cause | None:
        """The cause this tick reports; a latched-state condition it names is recorded as held."""
        if not found:
            return None
        cause = found[0]
        if cause.key is not None:
            self._active.add(cause.key)
        return cause

    def _tracking(self, error: np.ndarray, t: int) -> list[Cause]:
        s = self.safety
        out = []
        over = np.flatnonzero(error > s.max_tracking_error_rad).tolist()
        if self.tracking.update(bool(over), t):
            worst = int(np.argmax(error))
            out.append(Cause(TRACKING, f"servo {self.names[worst]} tracking error {error[worst]:.2f} rad > "
                                       f"{s.max_tracking_error_rad:g} for {s.tracking_ticks} ticks (jammed or limp)",
                             self.names[worst]))
        i = self.tracking_window.update(over, t)
        if i >= 0:
            out.append(Cause(TRACKING, f"servo {self.names[i]} tracking error over {s.max_tracking_error_rad:g} rad "
                                       f"for {self.tracking_window.held_ns[i] / 1e6:.0f} ms of the last "
                                       f"{s.tracking_window_ms:g} ms (jammed or limp)", self.names[i]))
        return out

    def _error_bits(self, rs, bus_errors) -> Cause | None:
        """The first servo whose status reports a bit in ``fault_bits`` not yet recorded as held (servos
        on a failed bus are that bus's business)."""
        if not rs.error_bits.any():
            return None
        for i, bits in enumerate(rs.error_bits.tolist()):
            if not bits or self.joint_bus[i] in bus_errors:
                continue
            bad = [b for b in decode_error_bits(int(bits)) if b in self.safety.fault_bits]
            key = (BITS, i, tuple(bad))
            if bad and key not in self._active:
                return Cause(BITS, f"servo {self.names[i]} reports {', '.join(bad)}", self.names[i], key)
        return None

    def _battery(self, t_ns: int) -> Cause | None:
        s = self.safety
        if not math.isfinite(self.battery_v):
            return None
        low = self.battery_v < s.battery_cutoff_v
        if not low:
            self._active.discard(BATTERY)
        if self.battery.update(low, t_ns) and BATTERY not in self._active:
            return Cause(BATTERY, f"battery {self.battery_v:.2f} V below {s.battery_cutoff_v:g} V for "
                                  f"{s.battery_ticks} ticks", None, BATTERY)
        return None

    def _stuck_joint(self, targets, rs) -> Cause | None:
        """A joint whose target swept at least ``stuck_sweep_rad`` in the older half of the last
        ``stuck_ticks`` ticks while the joint moved less than ``stuck_fraction`` of that in the whole
        window: jammed. (A jam under a gait that swings around the jammed angle never holds a large
        error for long; this sees it anyway.)"""
        s = self.safety
        n = self._stuck_n
        k = self._track_fill % n
        self._track_buf[0, k] = targets
        self._track_buf[1, k] = rs.position
        self._track_fill += 1
        if self._track_fill < n or not rs.responded.all():
            return None
        # the target's sweep in the older half of the window: the joint had at least half a window to
        # follow it (a fresh step of the target with the joint still accelerating is lag, not a jam)
        order = (np.arange(n) + self._track_fill) % n          # oldest first
        older, buf = self._track_buf[0][order[: n // 2]], self._track_buf[1]
        sweep = np.maximum.reduce(older, axis=0) - np.minimum.reduce(older, axis=0)   # np.ptp, as C calls
        moved = np.maximum.reduce(buf, axis=0) - np.minimum.reduce(buf, axis=0)
        bad = (sweep >= s.stuck_sweep_rad) & (moved < s.stuck_fraction * sweep)
        if not bad.any():
            return None
        i = int(np.argmax(np.where(bad, sweep - moved, -1.0)))
        return Cause(JAM, f"servo {self.names[i]} does not follow its target: moved {moved[i]:.2f} rad while "
                          f"the target swept {sweep[i]:.2f} rad over {n} ticks (jammed?)", self.names[i])

    # -- latched states --------------------------------------------------------------------------------
    def check_latched(self, state: State, m: Measurement) -> Cause | None:
        """The triggers that still mean something with torque off: servo error bits (overheat, voltage,
        ...) and the battery. Each condition is reported once while it holds, again when it comes back
        (None outside latched states)."""
        if state not in LATCHED:
            return None
        rs = m.joints
        for key in [k for k in self._active if k != BATTERY]:   # a condition that cleared may fire again
            i, bad = key[1], key[2]
            if rs.responded[i] and not set(bad) <= set(decode_error_bits(int(rs.error_bits[i]))):
                self._active.discard(key)
        found = [self._error_bits(rs, getattr(rs, "bus_errors", {})), self._battery(m.t_ns)]
        return self._first([c for c in found if c is not None])

    # -- the re-check a reset (and the start-up) must pass ----------------------------------------------
    def reset_problems(self, imu, rs, t_ns: int, causes=(), *, settle: bool = True) -> list[str]:
        """What stands in the way of torque, from this tick's fresh readings plus, with ``settle`` (a
        reset), runs of good ticks: the IMU healthy and fresh, and every servo answering, for
        ``reset_settle_ms``; and per latched cause class (``causes``: Cause or text): stalls and
        overruns need the ticks on time for as long; a tracking or jam cause needs its joint moved by
        hand (torque off) through at least ``stuck_sweep_rad``, counted from ``reset_settle_ms`` after
        the latch. The policy's smoke
        inference and the torque read-back are the loop's (they need the policy and the buses)."""
        s = self.safety
        problems = []
        if imu is None or rs is None:
            return ["no sensor reading"]
        if not imu.healthy:
            problems.append(f"IMU unhealthy: {imu.reason}")
        elif self.stale_ticks >= s.imu_stale_ticks:
            problems.append(f"IMU stale: no new sample for {self.stale_ticks} ticks")
        tilt = tilt_deg(imu.projected_gravity)
        if tilt > s.max_tilt_deg:
            problems.append(f"tilt {tilt:.0f} deg > {s.max_tilt_deg:g}")
        for bus, why in getattr(rs, "bus_errors", {}).items():
            problems.append(f"bus {bus}: {why}")
        silent = [n for n, ok in zip(self.names, rs.responded) if not ok]
        if silent:
            problems.append(f"no answer from {', '.join(silent)}")
        for i, bits in enumerate(rs.error_bits):
            bad = [b for b in decode_error_bits(int(bits)) if b in s.fault_bits] if bits else []
            if bad:
                problems.append(f"servo {self.names[i]} reports {', '.join(bad)}")
        need = s.battery_cutoff_v + s.reset_battery_margin_v
        if not math.isfinite(self.battery_v):
            problems.append("battery voltage unknown (no fresh reading)")
        elif self.battery_v < need:
            problems.append(f"battery {self.battery_v:.2f} V below {need:g} V "
                            f"(cutoff {s.battery_cutoff_v:g} V + {s.reset_battery_margin_v:g} V margin)")
        if not settle:
            return problems
        settle_ms = s.reset_settle_ms
        for what, since in (("IMU healthy and fresh", self._imu_ok_since),
                            ("every servo answering", self._servos_ok_since)):
            held = 0 if since is None else t_ns - since
            if held < self.settle_ns:   # one text while it lasts: a held reset button logs it once
                problems.append(f"{what} for less than the {settle_ms:g} ms a reset needs")
        kinds = [classify(c) for c in causes]
        if any(c.kind in TIMING_KINDS for c in kinds):
            held = 0 if self._on_time_since is None else t_ns - self._on_time_since
            if held < self.settle_ns:
                problems.append(f"ticks on time for less than the {settle_ms:g} ms a stall or overrun cause "
                                "needs")
        moved = self.hand_moved()
        for c in kinds:
            if c.kind not in MOTION_KINDS:
                continue
            joints = [c.joint] if c.joint in self.names else list(self.names)
            for j in joints:
                i = self.names.index(j)
                if moved[i] < s.stuck_sweep_rad:
                    problems.append(f"{c.kind} cause: move {j} by hand (torque is off) through at least "
                                    f"{s.stuck_sweep_rad:g} rad to show it is free")
                    break
        return problems
