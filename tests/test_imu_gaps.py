"""Attitude after gaps (issue 23 item 7): the simulated MPU-6050's FIFO overflows as the chip's does (a
1024-byte ring that overwrites its oldest bytes, so the count is not whole frames and reads start inside a
frame), the driver drops, resets and re-aligns it, counts the gap and re-seeds the attitude from the
accelerometer; the filter never integrates over a stale dt. Judged from the simulated chip's registers and
the world's true attitude, never from the driver's belief alone."""

from __future__ import annotations

import dataclasses
import errno
import math

import numpy as np
import pytest

from spiderbot_rt.imu import registers as R
from spiderbot_rt.imu.attitude import MahonyFilter
from spiderbot_rt.imu.mpu6050 import GAP_REINIT_NS, MPU6050, RESEED_SAMPLES

TICK_NS = 20_000_000


@pytest.fixture
def imu(world, config, clock):
    dev = MPU6050(world.imu, config.imu, clock)
    dev.start()
    dev.estimate_gyro_bias()
    return dev


def error_deg(reading, world) -> float:
    """Angle between the estimate's gravity and the simulated body's true gravity (both body frame)."""
    true = world.body.projected_gravity()
    return math.degrees(math.acos(float(np.clip(np.dot(reading.projected_gravity, true), -1.0, 1.0))))


def ticks(imu, clock, n):
    out = []
    for _ in range(n):
        clock.advance_ns(TICK_NS)
        out.append(imu.read())
    return out


def chip_count(world) -> int:
    regs = world.imu.regs
    world.imu._read_regs(R.FIFO_COUNTH, 2)  # the high byte loads the shadow registers, as on the chip
    return regs[R.FIFO_COUNTH] << 8 | regs[R.FIFO_COUNTH + 1]


def sane(reading) -> bool:
    """A still body: no gyro rate, 1 g. A frame read out of alignment mixes accel and gyro words (1 g is
    8192 LSB at +-4 g: 125 deg/s read as a gyro word), so this fails for any misaligned frame used."""
    return bool(np.all(np.abs(reading.gyro) < 0.05)) and abs(np.linalg.norm(reading.accel) - R.G) < 0.5


# -- the simulated chip's FIFO ------------------------------------------------------------------------
def test_sim_fifo_overflow_is_the_chips(world, imu, clock):
    """Overflow as the register map says: oldest bytes overwritten, count held at 1024 (not whole frames),
    FIFO_OFLOW_INT set until INT_STATUS is read, the next byte read from inside a frame; an empty FIFO
    repeats its last byte; only FIFO_RESET realigns."""
    chip = world.imu
    ticks(imu, clock, 5)
    chip.regs[R.INT_STATUS] = 0
    clock.advance_ns(1_000_000_000)   # nobody reads for a second: 200 frames into 1024 bytes
    assert chip_count(world) == R.FIFO_SIZE and R.FIFO_SIZE % R.FRAME_BYTES == 4
    assert chip.regs[R.INT_STATUS] & R.INT_FIFO_OFLOW and chip.overflowed_bytes > 0
    stream_phase = (chip.overflowed_bytes) % R.FRAME_BYTES
    assert stream_phase != 0                           # the oldest byte left is not a frame's first byte
    data = chip._read_regs(R.FIFO_R_W, R.FIFO_SIZE)    # nothing new within this read's start
    assert chip._read_regs(R.INT_STATUS, 1)[0] & R.INT_FIFO_OFLOW
    assert chip._read_regs(R.INT_STATUS, 1)[0] & R.INT_FIFO_OFLOW == 0    # cleared by the read
    # the frames the ring still holds start `stream_phase` bytes into one: realigned they are 1 g on z
    words = np.frombuffer(data[R.FRAME_BYTES - stream_phase:][:48], dtype=">i2").reshape(-1, 6)
    assert np.all(np.abs(words[:, 2] - 8192) < 400) and np.all(np.abs(words[:, 3:]) < 200)
    assert chip._read_regs(R.FIFO_R_W, 3) == bytes((data[-1],)) * 3   # empty: the last byte again
    # wrap-around: the ring keeps the newest bytes through many overflows and a partial drain
    clock.advance_ns(300_000_000)
    chip._read_regs(R.FIFO_R_W, 100)
    clock.advance_ns(700_000_000)
    assert chip_count(world) == R.FIFO_SIZE
    # the ring holds the stream's newest 1024 bytes: its oldest byte is the stream's byte number
    # (popped + overwritten) (the driver only ever popped whole frames before)
    phase = (R.FIFO_SIZE + 100 + chip.overflowed_bytes) % R.FRAME_BYTES
    assert phase != 0
    data = chip.fifo
    words = np.frombuffer(data[(R.FRAME_BYTES - phase) % R.FRAME_BYTES:][:120], dtype=">i2").reshape(-1, 6)
    assert np.all(np.abs(words[:, 2] - 8192) < 400) and np.all(np.abs(words[:, 3:]) < 200)
    chip._write_reg(R.USER_CTRL, R.USER_FIFO_EN | R.USER_FIFO_RESET)
    assert chip_count(world) == 0
    clock.advance_ns(TICK_NS)
    assert chip_count(world) == 48
    words = np.frombuffer(chip._read_regs(R.FIFO_R_W, 48), dtype=">i2").reshape(-1, 6)
    assert np.all(np.abs(words[:, 2] - 8192) < 400) and np.all(np.abs(words[:, 3:]) < 200)   # aligned


# -- the driver through an overflow -------------------------------------------------------------------
def test_attitude_through_a_fifo_overflow_level(world, imu, clock):
    """A 1 s stall overflows the FIFO (misaligned): the driver drops it, resets and re-aligns, counts the
    gap, says reinitialising for the re-seed's ticks, and the estimate never leaves the level body."""
    ticks(imu, clock, 25)
    clock.advance_ns(1_000_000_000)
    assert chip_count(world) % R.FRAME_BYTES != 0 and world.imu.regs[R.INT_STATUS] & R.INT_FIFO_OFLOW
    readings = ticks(imu, clock, 25)
    h = imu.health
    assert h.fifo_overflows == 1 and h.gaps == 1 and h.reseeds == 1
    assert h.last_gap_ns > GAP_REINIT_NS
    first = readings[0]
    assert first.gap_ns > 900_000_000 and first.reinitialising and not first.healthy
    assert "reinitialising" in first.reason and "FIFO overflow" in first.reason
    # the chip was reset: whole frames again, none lost after it
    assert chip_count(world) % R.FRAME_BYTES == 0
    re = [r for r in readings if r.reinitialising]
    assert 1 <= len(re) <= 3 and all(not r.healthy for r in re)       # 8 samples: 1 burst + 4 + 3
    assert sum(r.samples for r in re) >= RESEED_SAMPLES
    assert all(r.healthy and not r.reinitialising for r in readings[len(re):])
    assert all(sane(r) for r in readings)
    assert max(error_deg(r, world) for r in readings) < 0.5


def test_attitude_after_a_gap_is_the_bodys_not_the_stale_one(world, imu, clock):
    """The body turns 30 degrees while nobody reads (the FIFO overflows meanwhile): the re-seed gives the
    new attitude as soon as it completes; holding the old one (no re-seed) would still be ~29 degrees off."""
    ticks(imu, clock, 25)
    clock.advance_ns(500_000_000)
    world.body.roll = math.radians(30)          # nothing integrated this: the samples it came in are lost
    clock.advance_ns(500_000_000)
    readings = ticks(imu, clock, 10)
    done = [r for r in readings if not r.reinitialising]
    assert imu.health.reseeds == 1 and len(done) >= 7
    assert all(error_deg(r, world) < 1.0 for r in done)
    assert all(error_deg(r, world) < 1.0 for r in readings)  # the re-seeding ticks show the accelerometer's


def test_an_overflow_during_the_drain_is_caught_by_int_status_after_the_data(world, imu, clock):
    """The host is descheduled for 0.8 s between reading FIFO_COUNT and the data: the FIFO overflows under
    it, the bytes read start inside a frame. INT_STATUS, read after the data, says so: the frames are
    dropped (none reaches the filter or the reading) and the FIFO is reset."""
    ticks(imu, clock, 25)
    world.imu.faults.stall_reg, world.imu.faults.stall_ns = R.FIFO_R_W, 800_000_000
    readings = ticks(imu, clock, 20)
    assert world.imu.faults.stall_ns == 0                      # the stall happened, inside the drain
    assert imu.health.fifo_overflows == 1 and imu.health.reseeds == 1
    assert readings[0].reinitialising and "INT_STATUS" in readings[0].reason
    assert all(sane(r) for r in readings)
    assert max(error_deg(r, world) for r in readings) < 0.5


def test_a_read_cut_short_misaligns_and_is_realigned(world, imu, clock):
    """A FIFO read fails after 5 bytes left the chip: every later frame would start 5 bytes in. The count
    is not whole frames: the driver resets the FIFO; a short gap, so no re-seed and no unhealthy tick
    beyond the I2C error's own."""
    ticks(imu, clock, 25)
    world.imu.faults.cut_fifo_read_after = 5
    clock.advance_ns(TICK_NS)
    r = imu.read()
    assert not r.healthy and "EIO" in r.reason
    assert chip_count(world) % R.FRAME_BYTES != 0             # the chip is misaligned now
    readings = ticks(imu, clock, 50)
    assert imu.health.fifo_misaligned == 1 and imu.health.gaps == 1 and imu.health.reseeds == 0
    assert all(r.healthy and not r.reinitialising for r in readings)
    assert all(sane(r) for r in readings)
    assert max(error_deg(r, world) for r in readings) < 0.5
    assert chip_count(world) % R.FRAME_BYTES == 0


def test_fifo_that_held_the_whole_stall_is_not_a_gap(world, imu, clock):
    """0.3 s without a read at 200 Hz is 720 bytes: the FIFO holds every sample, so nothing is lost and
    nothing is re-seeded (the samples are integrated at their own period)."""
    ticks(imu, clock, 25)
    clock.advance_ns(300_000_000)
    r = ticks(imu, clock, 1)[0]
    assert r.samples >= 60 and r.healthy and r.gap_ns == 0
    assert imu.health.gaps == 0 and imu.health.fifo_overflows == 0


def test_chip_asleep_for_a_second_is_a_gap(world, imu, clock):
    """A brown-out: no samples for about a second, then the chip is re-initialised; the samples that
    follow come after a gap long enough to re-seed."""
    ticks(imu, clock, 25)
    world.imu.brown_out()
    readings = ticks(imu, clock, 80)
    assert imu.health.brownouts == 1 and imu.health.reseeds == 1
    assert any(r.reinitialising for r in readings) and readings[-1].healthy


# -- dt -----------------------------------------------------------------------------------------------
def test_filter_clamps_dt():
    """One sample of 2 rad/s over a stale dt of 1 s turns the estimate by at most 2 * MAX_DT rad; NaN or
    negative dt integrates nothing."""
    level = (0.0, 0.0, 9.81)
    f = MahonyFilter(kp=0.0, ki=0.0)
    f.reset_from_accel(level)
    f.update((2.0, 0.0, 0.0), level, 1.0)
    assert f.tilt_deg() == pytest.approx(math.degrees(2.0 * MahonyFilter.MAX_DT), rel=0.01)
    for bad in (float("nan"), -1.0, 0.0):
        g = MahonyFilter(kp=0.0, ki=0.0)
        g.reset_from_accel(level)
        g.update((2.0, 0.0, 0.0), level, bad)
        assert g.tilt_deg() == 0.0


def test_burst_mode_integrates_the_time_between_reads_capped(world, config, clock):
    """Burst mode has one sample per read: it stands for the time since the last one, at most MAX_DT. A
    body vibrating at 1.5 rad/s (sampled at its peak) read 150 ms late turns the estimate by no more than
    the cap allows; a 1 s stall re-seeds instead."""
    dev = MPU6050(world.imu, dataclasses.replace(config.imu, fifo=False), clock)
    dev.start()
    dev.estimate_gyro_bias()
    ticks(dev, clock, 25)
    dev.filter.kp = dev.filter.ki = 0.0        # what the gyro alone does with the dt it is given
    world.body.rate = np.array([1.5, 0.0, 0.0])
    clock.advance_ns(150_000_000)
    r = dev.read()
    world.body.rate = np.zeros(3)
    assert dev.health.gaps == 1 and dev.health.reseeds == 0 and r.gap_ns == pytest.approx(100_000_000, abs=2e6)
    assert error_deg(r, world) == pytest.approx(math.degrees(1.5 * MahonyFilter.MAX_DT), abs=0.3)
    dev.filter.kp = config.imu.filter_kp
    ticks(dev, clock, 250)
    clock.advance_ns(1_000_000_000)
    world.body.roll = math.radians(20)
    r = dev.read()
    assert r.reinitialising and dev.health.reseeds == 1 and error_deg(r, world) < 1.0
    r = ticks(dev, clock, 1)[0]
    assert r.healthy and error_deg(r, world) < 1.0


# -- a physics run through a stall --------------------------------------------------------------------
def _physics_run(host_stall: bool):
    """The daemon's loop on the physics world (simulated clock), standing, with stalls only warned about
    (so the IMU's own triggers are what could fault); a 0.8 s stall: the scenario's ``loop stall`` (the
    tick blocks in its bus I/O), or the host descheduled inside the IMU's drain, between FIFO_COUNT and
    the data. Returns (runtime, world, per-tick (true tilt, estimated tilt, reading))."""
    pytest.importorskip("mujoco")
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.robot.config import load_config
    from spiderbot_rt.sim import scenario
    from spiderbot_rt.sim.worlds import create_world
    from spiderbot_rt.timebase import SimClock
    from conftest import CONFIG
    c = load_config(CONFIG)
    c = dataclasses.replace(c, sim=dataclasses.replace(c.sim, world="physics"),
                            safety=dataclasses.replace(c.safety, stall_action="warn"))
    clock = SimClock()
    world = create_world(c, clock)
    rt = runtime.build(c, clock=clock, world=world, commands=FixedCommand(Command(source="test")))
    rows = []

    def each(record):
        _, q = world.base_pose()
        true = math.degrees(math.acos(min(1.0, 1 - 2 * (q[1] ** 2 + q[2] ** 2))))
        est = math.degrees(math.acos(float(np.clip(-record.imu.projected_gravity[2], -1, 1))))
        rows.append((true, est, record.imu, record.state))

    try:
        rt.loop.start()
        rt.loop.run_for(c.safety.standup_s + 1.0, None)
        if host_stall:
            world.at(clock.now_ns() / 1e9 + 0.5, lambda w: setattr(w.imu.faults, "stall_reg", R.FIFO_R_W) or
                     setattr(w.imu.faults, "stall_ns", 800_000_000))
        else:
            scenario.apply(rt, scenario.parse(["0.5s loop stall 0.8"], c))
        rt.loop.run_for(3.0, each)
        return rt, world, rows
    except BaseException:
        rt.close()
        world.close()
        raise


@pytest.mark.parametrize("host_stall", [False, True], ids=["loop-stall", "stall-inside-the-drain"])
def test_physics_stall_gives_no_false_tilt(host_stall):
    rt, world, rows = _physics_run(host_stall)
    try:
        loop = rt.loop
        assert loop.stalls and "stall of" in loop.stalls[0]            # the stall happened
        h = loop.imu.health
        assert h.fifo_overflows == 1 and h.gaps == 1 and h.reseeds == 1
        assert any(r.reinitialising for _, _, r, _ in rows)
        assert sum(1 for _, _, r, _ in rows if not r.healthy) <= 3      # below the IMU trigger's 5 ticks
        worst = max(abs(est - true) for true, est, _, _ in rows)
        assert max(true for true, _, _, _ in rows) < 2.0                # the body stayed level
        assert worst < 1.0, worst                                       # and so did the estimate
        assert all(st == "RUNNING" for *_, st in rows) and not loop.faults
        assert all(sane(r) or not r.healthy for _, _, r, _ in rows)
    finally:
        rt.close()
        world.close()


@pytest.mark.parametrize("late_ms,reseed", [(240, False), (260, True)])
def test_reseed_threshold(world, config, clock, late_ms, reseed):
    """Pinned in numbers, not the constant: burst mode read ``late_ms`` after the last read leaves
    late_ms - 50 (the dt cap) uncovered; a re-seed takes more than 200 ms uncovered. Moving the threshold
    or the cap by one 20 ms tick fails one side."""
    dev = MPU6050(world.imu, dataclasses.replace(config.imu, fifo=False), clock)
    dev.start()
    ticks(dev, clock, 5)
    clock.advance_ns(late_ms * 1_000_000)
    r = dev.read()
    assert dev.health.gaps == 1 and r.gap_ns == pytest.approx((late_ms - 50) * 1e6, abs=1e6)
    assert r.reinitialising is reseed and dev.health.reseeds == int(reseed) and r.healthy is not reseed
