"""MPU-6050 driver over a register-access interface shaped like ``smbus2.SMBus`` (smbus2 itself, the
UNO Q bridge, or the simulator): probe, reset/wake, configuration, FIFO draining with overflow
recovery (or 14-byte bursts), SI units, mounting rotation, calibration, and a health monitor that the
safety layer reads.
"""

from __future__ import annotations

import errno
import logging
import math
import os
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


def errno_name(e: int) -> str:
    return errno.errorcode.get(e, str(e))


class MPU6050:
    def __init__(self, bus, config, clock: Clock):
        """``config`` has the fields of the robot description's ``imu`` section (robot.config.ImuConfig)."""
        self.bus = bus
        self.cfg = config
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
        gyro_out = 8000 if self.cfg.dlpf in (0, 7) else 1000
        b.write_byte_data(a, R.SMPLRT_DIV, max(0, round(gyro_out / self.cfg.sample_rate_hz) - 1))
        b.write_byte_data(a, R.CONFIG, self.cfg.dlpf)
        b.write_byte_data(a, R.GYRO_CONFIG, R.GYRO_FS_SEL[self.cfg.gyro_range_dps] << 3)
        b.write_byte_data(a, R.ACCEL_CONFIG, R.ACCEL_AFS_SEL[self.cfg.accel_range_g] << 3)
        if self.whoami in R.MPU6500_FAMILY:
            b.write_byte_data(a, R.ACCEL_CONFIG2, self.cfg.dlpf)  # separate accel DLPF on 6500 parts
        b.write_byte_data(a, R.INT_ENABLE, R.INT_FIFO_OFLOW)
        if self.fifo_mode:
            self._reset_fifo()
        self._same_frames = 0
        self._next_check_ns = self.clock.now_ns() + HEALTH_CHECK_NS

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
        """Whole 12-byte frames from the FIFO; on overflow, reset it and fall back to one burst."""
        status = self.bus.read_byte_data(self.addr, R.INT_STATUS)
        hi, lo = self._read_block(R.FIFO_COUNTH, 2)
        count = (hi << 8) | lo
        if status & R.INT_FIFO_OFLOW or count >= R.FIFO_SIZE - R.FRAME_BYTES:
            # alignment is lost once the FIFO has overwritten its oldest bytes: start clean
            self.health.fifo_overflows += 1
            self._reset_fifo()
            return [self._burst()[:6] + self._burst_cache[8:14]]
        frames = count // R.FRAME_BYTES
        if frames == 0:
            return []
        data = bytearray()
        remaining = frames * R.FRAME_BYTES
        while remaining:
            n = min(remaining, 240)
            data += self._read_block(R.FIFO_R_W, n)
            remaining -= n
        return [bytes(data[i:i + 12]) for i in range(0, len(data), 12)]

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
        try:
            if now >= self._next_check_ns:
                self._check_alive()
                self._next_check_ns = now + HEALTH_CHECK_NS
            if self.fifo_mode:
                frames = self._drain()
            else:
                raw = self._burst()
                frames = [raw[:6] + raw[8:14]]
            if frames:
                c = self._constants()
                update, convert, unpack, dt = self.filter.update, self._convert_floats, _FRAME.unpack, self.dt
                for raw in frames:
                    problem = self._frame_checks(raw) or problem
                    gyro, accel = convert(unpack(raw), c)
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
                          self.temperature_c, consumed, h.healthy, h.reason)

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
        if not samples:
            raise ImuError("no samples while calibrating")
        return np.mean(samples, axis=0)

    def estimate_gyro_bias(self, progress=None, cancelled=None) -> np.ndarray | None:
        """Average the gyro while the robot is still; retry (bounded) while it moves.

        ``cancelled()`` is polled every 20 ms: when it returns True the estimate stops and None is
        returned (a stop request during calibration must not wait for it). An I2C error that leaves too
        few samples is reported as such, with its errno, not as motion."""
        last_error: OSError | None = None
        for attempt in range(self.cfg.bias_retries + 1):
            gyros, accels = [], []
            end = self.clock.now_ns() + int(self.cfg.bias_seconds * 1e9)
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
                    progress(attempt, 1.0 - (end - self.clock.now_ns()) / (self.cfg.bias_seconds * 1e9))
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
                return self.cal.gyro_bias
            log.warning("IMU: robot moving during gyro bias estimation; waiting (%d/%d)", attempt + 1,
                        self.cfg.bias_retries + 1)
            self.clock.sleep_ns(500_000_000)
        raise ImuError("gyro bias: the robot never stood still "
                       f"({self.cfg.bias_retries + 1} attempts of {self.cfg.bias_seconds} s)")
