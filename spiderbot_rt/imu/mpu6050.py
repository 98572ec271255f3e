"""MPU-6050 driver over a register-access interface shaped like ``smbus2.SMBus`` (smbus2 itself, the
UNO Q bridge, or the simulator): probe, reset/wake, configuration, FIFO draining with overflow
recovery (or 14-byte bursts), SI units, mounting rotation, calibration, and a health monitor that the
safety layer reads.

Gaps. The FIFO holds 1024 bytes (85 frames, 425 ms at 200 Hz; 512 on MPU-6500 parts). When it overflows
the chip overwrites its oldest bytes and the read pointer lands inside a frame (register map
RM-MPU-6000A-00 rev 4.2, 4.31): every frame read after that mixes accelerometer and gyro words. A drain
therefore drops its frames and resets the FIFO (USER_CTRL FIFO_RESET, the only way to realign it) when
INT_STATUS says FIFO_OFLOW, when the count is at or one frame from full, or when the count is not a whole
number of frames (a read cut short took part of one). INT_STATUS is read *after* the data, so its
overflow bit covers an overflow while the host was descheduled between reading the count and the data.
Whenever fresh samples arrive after time they do not cover (an overflow, a FIFO or chip reset, a chip
that slept, I2C errors, a long tick in burst mode) that is a gap: counted in ``ImuHealth.gaps``; a gap
longer than ``GAP_REINIT_NS`` re-seeds the attitude from the accelerometer, averaged over the first
``RESEED_SAMPLES`` fresh samples (no gyro integration over the gap: the filter never sees it), and the
readings of those ticks say ``reinitialising`` and are unhealthy, so the safety layer's IMU-health trigger
sees them and its tilt trigger sees the accelerometer's attitude, never a stale integration.
"""

from __future__ import annotations

import errno
import logging
import math
import struct
from dataclasses import dataclass, field

import numpy as np

from ..timebase import Clock
from . import registers as R
from .attitude import MahonyFilter

log = logging.getLogger("spiderbot.imu")

FROZEN_FRAMES = 8           # identical consecutive frames before the data counts as frozen
MAX_CONSECUTIVE_ERRORS = 3  # I2C errors in a row before the IMU is unhealthy and re-initialised
MAX_REINITS = 5             # quick re-initialisation attempts in a row; then one per SLOW_REINIT_NS
SLOW_REINIT_NS = 1_000_000_000  # a sensor that stays bad is retried at this pace, never given up for good
HEALTH_CHECK_NS = 1_000_000_000
GAP_REINIT_NS = 200_000_000  # samples missing for longer than this: re-seed the attitude (see the docstring)
RESEED_SAMPLES = 8           # fresh samples averaged for a re-seed in FIFO mode (40 ms at 200 Hz: 2-3 ticks)
_FRAME = struct.Struct(">6h")  # one FIFO frame: accel x y z, gyro x y z, big-endian


from ..errors import SpiderbotError


class ImuError(SpiderbotError):
    """The IMU cannot be used: absent, unknown part, or it never came up. The message says why."""


@dataclass
class ImuCalibration:
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))   # rad/s, body frame
    accel_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s^2, sensor frame
    accel_scale: np.ndarray = field(default_factory=lambda: np.ones(3))


@dataclass
class ImuHealth:
    healthy: bool = False
    reason: str = "not started"
    i2c_errors: int = 0
    consecutive_errors: int = 0
    last_errno: int = 0
    reinits: int = 0
    fifo_overflows: int = 0
    frozen_frames: int = 0
    brownouts: int = 0
    fifo_misaligned: int = 0    # drains whose count was not a whole number of frames (FIFO reset)
    gaps: int = 0               # times fresh samples came after time they did not cover
    last_gap_ns: int = 0
    reseeds: int = 0            # gaps long enough to re-seed the attitude from the accelerometer


@dataclass
class ImuReading:
    t_ns: int
    gyro: np.ndarray            # rad/s, body frame, bias removed (latest sample)
    accel: np.ndarray           # m/s^2, body frame (latest sample)
    projected_gravity: np.ndarray
    temperature_c: float
    samples: int                # samples consumed this tick
    healthy: bool
    reason: str
    gap_ns: int = 0             # time without samples that this tick's samples came after (0: none)
    reinitialising: bool = False  # the attitude is being re-seeded after a gap: not an estimate to act on


def errno_name(e: int) -> str:
    return errno.errorcode.get(e, str(e))


class MPU6050:
    def __init__(self, bus, config, clock: Clock):
        """``config`` has the fields of the robot description's ``imu`` section (robot.config.ImuConfig)."""
        self.bus = bus
        self.settings = config   # the imu section
        self.clock = clock
        self.addr = config.address
        self.whoami = 0
        self.part = ""
        self.mounting = np.array(config.mounting, dtype=float)
        self.cal = ImuCalibration()
        self.health = ImuHealth()
        self.filter = MahonyFilter(config.filter_kp, config.filter_ki)
        self.dt = 1.0 / config.sample_rate_hz
        self.gyro_scale = math.radians(1.0 / R.GYRO_LSB_PER_DPS[config.gyro_range_dps])
        self.accel_scale = R.G / R.ACCEL_LSB_PER_G[config.accel_range_g]
        self._last_frame = b""
        self._same_frames = 0
        self._next_check_ns = 0
        self._quick_reinits = 0          # re-initialisations since the sensor was last well for a while
        self._next_slow_reinit_ns = 0
        self._healthy_since_ns: int | None = None
        self._gyro = np.zeros(3)
        self._accel = np.array([0.0, 0.0, R.G])
        self.temperature_c = float("nan")
        self.fifo_mode = config.fifo
        self._period_ns = int(1e9 / config.sample_rate_hz)
        self._last_fresh_ns: int | None = None  # when the samples consumed last were current
        self._fifo_lost = ""                    # why the last drain dropped the FIFO ("" if it did not)
        self._reseed_left = 0                   # fresh samples still to average for a re-seed
        self._reseed_sum = [0.0, 0.0, 0.0]
        self._reseed_n = 0
        self._reseed_why = ""

    # -- bring-up -----------------------------------------------------------------------------------
    def probe(self) -> int:
        try:
            who = self.bus.read_byte_data(self.addr, R.WHO_AM_I)
        except OSError as e:
            raise ImuError(f"no MPU-6050 at 0x{self.addr:02X}: {errno_name(e.errno)} ({e.strerror}); "
                           "check wiring, the i2c bus number and the address (AD0)") from None
        if who == R.GENUINE:
            self.part = "MPU-6050"
        elif who in R.CLONES:
            self.part = R.CLONES[who]
            log.warning("WHO_AM_I 0x%02X: %s, not a genuine MPU-6050; configuring it as such", who, self.part)
        else:
            raise ImuError(f"WHO_AM_I reads 0x{who:02X} at 0x{self.addr:02X}: not an MPU-6050 or a known "
                           f"clone (0x68, {', '.join(f'0x{k:02X}' for k in R.CLONES)})")
        self.whoami = who
        return who

    def initialise(self) -> None:
        """Reset, wake on the PLL, configure rate/DLPF/ranges, start the FIFO."""
        b, a = self.bus, self.addr
        b.write_byte_data(a, R.PWR_MGMT_1, R.PWR_RESET)
        self.clock.sleep_ns(100_000_000)  # the kernel driver waits 100 ms after DEVICE_RESET
        b.write_byte_data(a, R.PWR_MGMT_1, R.CLK_PLL_X)
        b.write_byte_data(a, R.SIGNAL_PATH_RESET, 0x07)
        self.clock.sleep_ns(60_000_000)  # gyro start-up
        gyro_out = 8000 if self.settings.dlpf in (0, 7) else 1000
        b.write_byte_data(a, R.SMPLRT_DIV, max(0, round(gyro_out / self.settings.sample_rate_hz) - 1))
        b.write_byte_data(a, R.CONFIG, self.settings.dlpf)
        b.write_byte_data(a, R.GYRO_CONFIG, R.GYRO_FS_SEL[self.settings.gyro_range_dps] << 3)
        b.write_byte_data(a, R.ACCEL_CONFIG, R.ACCEL_AFS_SEL[self.settings.accel_range_g] << 3)
        if self.whoami in R.MPU6500_FAMILY:
            b.write_byte_data(a, R.ACCEL_CONFIG2, self.settings.dlpf)  # separate accel DLPF on 6500 parts
        b.write_byte_data(a, R.INT_ENABLE, R.INT_FIFO_OFLOW)
        if self.fifo_mode:
            self._reset_fifo()
        self._same_frames = 0
        self._next_check_ns = self.clock.now_ns() + HEALTH_CHECK_NS
        if self._last_fresh_ns is None:
            self._last_fresh_ns = self.clock.now_ns()

    def _reset_fifo(self) -> None:
        b, a = self.bus, self.addr
        b.write_byte_data(a, R.USER_CTRL, 0)
        b.write_byte_data(a, R.FIFO_EN, 0)
        b.write_byte_data(a, R.USER_CTRL, R.USER_FIFO_RESET)
        b.write_byte_data(a, R.FIFO_EN, R.FIFO_EN_GYRO_ACCEL)
        b.write_byte_data(a, R.USER_CTRL, R.USER_FIFO_EN)

    def start(self, calibration_file: str = "") -> None:
        from .calibration import load
        cal = load(calibration_file)
        if cal is not None:
            self.cal.accel_offset, self.cal.accel_scale = cal
        self.probe()
        self.initialise()
        self.health.healthy = True
        self.health.reason = "ok"

    # -- samples ------------------------------------------------------------------------------------
    def _constants(self) -> tuple:
        """The conversion's constants as plain floats, taken once per read (calibration may change
        them between reads): per-sample math on floats beats numpy on 3-vectors several times over."""
        return (tuple(tuple(r) for r in self.mounting.tolist()), self.gyro_scale, self.accel_scale,
                tuple(np.asarray(self.cal.accel_offset, dtype=float).tolist()),
                tuple(np.asarray(self.cal.accel_scale, dtype=float).tolist()),
                tuple(np.asarray(self.cal.gyro_bias, dtype=float).tolist()))

    @staticmethod
    def _convert_floats(words, c) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Raw words -> (gyro rad/s, accel m/s^2) in the body frame, as float tuples."""
        ax, ay, az, gx, gy, gz = words
        (m0, m1, m2), gs, as_, (ox, oy, oz), (sx, sy, sz), (bx, by, bz) = c
        ax, ay, az = (ax * as_ - ox) * sx, (ay * as_ - oy) * sy, (az * as_ - oz) * sz
        gx, gy, gz = gx * gs, gy * gs, gz * gs
        gyro = (m0[0] * gx + m0[1] * gy + m0[2] * gz - bx, m1[0] * gx + m1[1] * gy + m1[2] * gz - by,
                m2[0] * gx + m2[1] * gy + m2[2] * gz - bz)
        accel = (m0[0] * ax + m0[1] * ay + m0[2] * az, m1[0] * ax + m1[1] * ay + m1[2] * az,
                 m2[0] * ax + m2[1] * ay + m2[2] * az)
        return gyro, accel

    def _convert(self, words) -> tuple[np.ndarray, np.ndarray]:
        gyro, accel = self._convert_floats(words, self._constants())
        return np.array(gyro), np.array(accel)

    def _frame_checks(self, raw: bytes) -> str | None:
        if raw == b"\x00" * len(raw):
            return "all-zero frame (chip asleep?)"
        if raw == b"\xff" * len(raw):
            return "all-0xFF frame (bus or power fault)"
        if raw == self._last_frame:
            self._same_frames += 1
            if self._same_frames >= FROZEN_FRAMES:
                return f"frozen data ({self._same_frames + 1} identical frames)"
        else:
            self._same_frames = 0
            self._last_frame = raw
        return None

    def _read_block(self, reg: int, n: int) -> bytes:
        if n <= 32:
            return bytes(self.bus.read_i2c_block_data(self.addr, reg, n))
        from smbus2 import i2c_msg
        w, r = i2c_msg.write(self.addr, [reg]), i2c_msg.read(self.addr, n)
        self.bus.i2c_rdwr(w, r)
        return bytes(r)

    def _drain(self) -> list[bytes]:
        """Whole 12-byte frames from the FIFO, oldest first. When they cannot be trusted (overflow, or a
        count that is not whole frames: see the module docstring) they are dropped, the FIFO is reset, the
        reason is left in ``_fifo_lost`` and one burst (the current sample) is returned instead."""
        self._fifo_lost = ""
        hi, lo = self._read_block(R.FIFO_COUNTH, 2)  # high byte first: it loads both shadow registers
        count = (hi << 8) | lo
        h = self.health
        lost = ""
        if count >= R.FIFO_SIZE - R.FRAME_BYTES:
            lost = f"FIFO overflow (count {count})"
        elif count % R.FRAME_BYTES:
            lost = f"FIFO misaligned (count {count} is not whole {R.FRAME_BYTES}-byte frames)"
        data = bytearray()
        if not lost:
            remaining = count
            while remaining:
                n = min(remaining, 240)
                data += self._read_block(R.FIFO_R_W, n)
                remaining -= n
        # after the data: the bit (cleared by the last read) covers everything up to now, including an
        # overflow between the count and the data reads, which would have misaligned these frames
        status = self.bus.read_byte_data(self.addr, R.INT_STATUS)
        if status & R.INT_FIFO_OFLOW and not lost:
            lost = "FIFO overflow (INT_STATUS)"
        if lost:
            if "misaligned" in lost:
                h.fifo_misaligned += 1
            else:
                h.fifo_overflows += 1
            self._fifo_lost = lost
            self._reset_fifo()
            return [self._burst()[:6] + self._burst_cache[8:14]]
        return [bytes(data[i:i + 12]) for i in range(0, len(data), 12)]

    def _gap(self, now: int, covered_ns: int, lost: str, tolerance_ns: int) -> int:
        """Account for the fresh samples of this read: they cover ``covered_ns`` up to ``now``. Returns the
        time they leave uncovered since the last fresh samples when that is a gap (samples were dropped,
        or more than ``tolerance_ns`` is uncovered; else 0), and starts a re-seed when it is longer than
        GAP_REINIT_NS."""
        last, self._last_fresh_ns = self._last_fresh_ns, now
        missing = 0 if last is None else now - last - covered_ns
        if not lost and missing <= tolerance_ns:
            return 0  # FIFO: the sample clock's jitter against the host's
        h = self.health
        h.gaps += 1
        h.last_gap_ns = max(0, missing)
        if missing > GAP_REINIT_NS:
            why = lost or ("no samples" if self.fifo_mode else "no read")
            self._reseed_left = RESEED_SAMPLES if self.fifo_mode else 1
            self._reseed_sum, self._reseed_n = [0.0, 0.0, 0.0], 0
            self._reseed_why = f"{missing / 1e6:.0f} ms gap ({why})"
            h.reseeds += 1
            log.warning("IMU: %s; re-seeding the attitude from the accelerometer", self._reseed_why)
        return max(0, missing)

    def _reseed(self, accel) -> None:
        """One fresh sample towards the re-seed: the attitude is the accelerometer's mean so far."""
        s = self._reseed_sum
        s[0] += accel[0]
        s[1] += accel[1]
        s[2] += accel[2]
        self._reseed_n += 1
        self._reseed_left -= 1
        n = self._reseed_n
        self.filter.reset_from_accel((s[0] / n, s[1] / n, s[2] / n), keep_integral=True)

    def _burst(self) -> bytes:
        raw = self._read_block(R.ACCEL_XOUT_H, 14)
        self._burst_cache = raw
        t = struct.unpack(">h", raw[6:8])[0]
        self.temperature_c = t / 340.0 + 36.53
        return raw

    def read(self) -> ImuReading:
        """Everything new since the last call: filter updated once per sample; health refreshed."""
        now = self.clock.now_ns()
        h = self.health
        consumed = 0
        problem = None
        gap_ns = 0
        reseeding = bool(self._reseed_left)
        try:
            if now >= self._next_check_ns:
                self._check_alive()
                self._next_check_ns = now + HEALTH_CHECK_NS
            if self.fifo_mode:
                frames = self._drain()
                dt = self.dt  # FIFO samples are one sample period apart, however late they are read
                if frames:  # (a dropped FIFO leaves one burst: the current sample, one period)
                    gap_ns = self._gap(self.clock.now_ns(), len(frames) * self._period_ns, self._fifo_lost,
                                       int(MahonyFilter.MAX_DT * 1e9))
            else:
                raw = self._burst()
                frames = [raw[:6] + raw[8:14]]
                t = self.clock.now_ns()
                last = self._last_fresh_ns
                # one sample per read: it stands for the time since the last one, at most MAX_DT (the
                # filter clamps dt there too); what the cap cuts off is a gap
                dt = self.dt if last is None else min((t - last) / 1e9, MahonyFilter.MAX_DT)
                gap_ns = self._gap(t, int(dt * 1e9) if last is not None else 0, "", 0)
            if frames:
                c = self._constants()
                update, convert, unpack = self.filter.update, self._convert_floats, _FRAME.unpack
                for raw in frames:
                    problem = self._frame_checks(raw) or problem
                    gyro, accel = convert(unpack(raw), c)
                    if self._reseed_left:
                        reseeding = True
                        self._reseed(accel)  # no gyro integration across the gap
                    else:
                        update(gyro, accel, dt)
                    consumed += 1
                self._gyro, self._accel = np.array(gyro), np.array(accel)
            h.consecutive_errors = 0
        except OSError as e:
            h.i2c_errors += 1
            h.consecutive_errors += 1
            h.last_errno = e.errno or 0
            problem = f"I2C error {errno_name(h.last_errno)}"
            if h.consecutive_errors >= MAX_CONSECUTIVE_ERRORS:
                self._reinitialise(problem)
        except ImuError as e:
            problem = str(e)
            self._reinitialise(problem)
        if consumed == 0 and problem is None and self.fifo_mode and h.healthy:
            problem = None  # a tick faster than the sample rate can legitimately find nothing new
        if problem and "frozen" in problem:
            h.frozen_frames += 1
        if problem is None and reseeding:
            problem = f"reinitialising: attitude re-seeded from the accelerometer after a {self._reseed_why}"
        h.healthy = problem is None
        if not h.healthy:
            self._healthy_since_ns = None
        elif self._healthy_since_ns is None:
            self._healthy_since_ns = now
        elif now - self._healthy_since_ns >= SLOW_REINIT_NS:
            # well again for a while: a new problem gets the quick attempts again (a flaky connector
            # that is good for one read between failures does not)
            self._quick_reinits = 0
        h.reason = problem or ("ok" if h.healthy else h.reason)
        return ImuReading(now, self._gyro.copy(), self._accel.copy(), self.filter.projected_gravity(),
                          self.temperature_c, consumed, h.healthy, h.reason, gap_ns, reseeding)

    def _check_alive(self) -> None:
        """About once a second: a brown-out leaves the chip asleep with its configuration gone."""
        pwr = self.bus.read_byte_data(self.addr, R.PWR_MGMT_1)
        who = self.bus.read_byte_data(self.addr, R.WHO_AM_I)
        if who != self.whoami:
            raise ImuError(f"WHO_AM_I changed to 0x{who:02X}")
        if pwr & R.PWR_SLEEP:
            self.health.brownouts += 1
            raise ImuError("SLEEP bit set (brown-out?)")
        if not self.fifo_mode:
            return
        self._burst()  # temperature, once a second

    def _reinitialise(self, why: str) -> None:
        """Re-initialise the chip: up to MAX_REINITS times in a row, then at most once per
        SLOW_REINIT_NS for as long as the problem lasts (a re-init cut short by a dead link can leave
        the chip reset and asleep: only another re-init brings it back once the link is)."""
        h = self.health
        now = self.clock.now_ns()
        if self._quick_reinits >= MAX_REINITS and now < self._next_slow_reinit_ns:
            h.healthy = False
            return
        if self._quick_reinits >= MAX_REINITS:
            self._next_slow_reinit_ns = now + SLOW_REINIT_NS
        else:
            self._quick_reinits += 1
            if self._quick_reinits == MAX_REINITS:
                self._next_slow_reinit_ns = now + SLOW_REINIT_NS
        h.reinits += 1
        log.warning("IMU: %s; re-initialising (%d)", why, h.reinits)
        try:
            self.initialise()
            h.consecutive_errors = 0
        except OSError as e:
            h.last_errno = e.errno or 0

    # -- calibration --------------------------------------------------------------------------------
    def mean_raw_accel(self, seconds: float, progress=None) -> np.ndarray:
        """Mean accelerometer reading in the sensor frame without calibration (m/s^2), for the fit."""
        saved = self.cal.accel_offset.copy(), self.cal.accel_scale.copy()
        self.cal.accel_offset, self.cal.accel_scale = np.zeros(3), np.ones(3)
        samples = []
        try:
            # settle first: the FIFO still holds samples from before the robot was turned (and held)
            self.clock.sleep_ns(250_000_000)
            if self.fifo_mode:
                self._drain()
            end = self.clock.now_ns() + int(seconds * 1e9)
            while self.clock.now_ns() < end:
                self.clock.sleep_ns(20_000_000)
                for raw in (self._drain() if self.fifo_mode else [self._burst()[:6] + self._burst_cache[8:]]):
                    words = struct.unpack(">6h", raw)
                    samples.append(np.array(words[:3], dtype=float) * self.accel_scale)
                if progress:
                    progress(1.0 - max(0, end - self.clock.now_ns()) / (seconds * 1e9))
        finally:
            self.cal.accel_offset, self.cal.accel_scale = saved
            self._last_fresh_ns = self.clock.now_ns()  # these drains consumed the FIFO: not a gap
        if not samples:
            raise ImuError("no samples while calibrating")
        return np.mean(samples, axis=0)

    def estimate_gyro_bias(self, progress=None, cancelled=None) -> np.ndarray | None:
        """Average the gyro while the robot is still; retry (bounded) while it moves.

        ``cancelled()`` is polled every 20 ms: when it returns True the estimate stops and None is
        returned (a stop request during calibration must not wait for it). An I2C error that leaves too
        few samples is reported as such, with its errno, not as motion."""
        last_error: OSError | None = None
        for attempt in range(self.settings.bias_retries + 1):
            gyros, accels = [], []
            end = self.clock.now_ns() + int(self.settings.bias_seconds * 1e9)
            saved = self.cal.gyro_bias.copy()
            self.cal.gyro_bias = np.zeros(3)
            errors = 0
            while self.clock.now_ns() < end:
                if cancelled is not None and cancelled():
                    self.cal.gyro_bias = saved
                    return None
                self.clock.sleep_ns(20_000_000)
                try:
                    for raw in (self._drain() if self.fifo_mode else [self._burst()[:6] + self._burst_cache[8:]]):
                        g, a = self._convert(struct.unpack(">6h", raw))
                        gyros.append(g)
                        accels.append(a)
                except OSError as e:
                    errors += 1
                    last_error = e
                    continue
                if progress:
                    progress(attempt, 1.0 - (end - self.clock.now_ns()) / (self.settings.bias_seconds * 1e9))
            self.cal.gyro_bias = saved
            if len(gyros) < 10:
                if errors and last_error is not None:
                    raise ImuError(f"gyro bias: I2C errors during calibration ({errors} failed reads, last "
                                   f"{errno_name(last_error.errno or 0)}: {last_error.strerror or last_error})")
                continue
            g = np.array(gyros)
            if not np.any(np.ptp(g, axis=0)) and not np.any(np.ptp(np.array(accels), axis=0)):
                # a real sensor's noise never repeats to the last bit for a second: the output is frozen
                raise ImuError(f"gyro bias: IMU output frozen ({len(gyros)} identical samples)")
            a = np.linalg.norm(np.array(accels), axis=1)
            still = (g.std(axis=0) < math.radians(1.0)).all() and abs(a.mean() - R.G) < 0.05 * R.G
            if still:
                self.cal.gyro_bias = g.mean(axis=0)
                self.filter.reset_from_accel(np.array(accels[-1]))
                self._last_fresh_ns, self._reseed_left = self.clock.now_ns(), 0  # seeded: no gap
                return self.cal.gyro_bias
            log.warning("IMU: robot moving during gyro bias estimation; waiting (%d/%d)", attempt + 1,
                        self.settings.bias_retries + 1)
            self.clock.sleep_ns(500_000_000)
        raise ImuError("gyro bias: the robot never stood still "
                       f"({self.settings.bias_retries + 1} attempts of {self.settings.bias_seconds} s)")
