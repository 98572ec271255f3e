"""MPU-6050 driver, filter and health against the register-level simulated sensor."""

import errno
import math

import numpy as np
import pytest

from spiderbot_rt.imu import registers as R
from spiderbot_rt.imu.mpu6050 import MPU6050, ImuError


@pytest.fixture
def imu(world, config, clock):
    dev = MPU6050(world.imu, config.imu, clock)
    dev.start()
    return dev


def run(imu, clock, seconds, tick_ns=20_000_000):
    reading = None
    for _ in range(int(seconds * 1e9 / tick_ns)):
        clock.advance_ns(tick_ns)
        reading = imu.read()
    return reading


def test_probe_configures_registers(world, imu):
    regs = world.imu.regs
    assert imu.part == "MPU-6050"
    assert regs[R.PWR_MGMT_1] == R.CLK_PLL_X
    assert regs[R.SMPLRT_DIV] == 4 and regs[R.CONFIG] == 2       # 1 kHz / 5 = 200 Hz, DLPF 2
    assert regs[R.GYRO_CONFIG] == 1 << 3 and regs[R.ACCEL_CONFIG] == 1 << 3
    assert regs[R.USER_CTRL] & R.USER_FIFO_EN and regs[R.FIFO_EN] == R.FIFO_EN_GYRO_ACCEL


def test_fifo_drained_once_per_tick_with_real_counts(world, imu, clock):
    clock.advance_ns(20_000_000)
    assert (world.imu.regs[R.FIFO_COUNTH] << 8 | world.imu.regs[R.FIFO_COUNTH + 1]) in (0, 48)
    r = imu.read()
    assert r.samples == 4 and r.healthy  # 200 Hz over 20 ms
    assert len(world.imu.fifo) == 0


def test_level_body_reads_gravity_down(world, imu, clock):
    r = run(imu, clock, 1.0)
    assert np.allclose(r.projected_gravity, [0, 0, -1], atol=0.01)
    assert np.allclose(r.accel, [0, 0, R.G], atol=0.3)


def test_20_degree_tilt_reported_within_1_degree(world, imu, clock):
    imu.estimate_gyro_bias()
    run(imu, clock, 1.0)
    world.body.roll = math.radians(20)
    r = run(imu, clock, 8.0)
    expected = world.body.projected_gravity()
    err = math.degrees(math.acos(np.clip(np.dot(r.projected_gravity, expected), -1, 1)))
    assert err < 1.0
    assert r.projected_gravity[1] == pytest.approx(-math.sin(math.radians(20)), abs=0.02)


def test_constant_gyro_bias_removed(world, imu, clock):
    bias = imu.estimate_gyro_bias()
    assert np.degrees(bias) == pytest.approx(world.imu.gyro_bias_dps, abs=0.1)
    r = run(imu, clock, 0.5)
    rates = []
    for _ in range(50):
        clock.advance_ns(20_000_000)
        rates.append(imu.read().gyro)
    assert np.all(np.abs(np.degrees(np.mean(rates, axis=0))) < 0.2)


def test_gyro_bias_waits_while_moving_then_gives_up(world, config, clock):
    dev = MPU6050(world.imu, config.imu, clock)
    dev.start()
    world.body.rate = np.array([0.0, 0.0, 0.5])
    world.imu.gyro_noise_dps = 3.0
    with pytest.raises(ImuError, match="never stood still"):
        dev.estimate_gyro_bias()


def test_rotation_rate_in_body_frame_with_mounting(world, config, clock):
    import dataclasses
    # sensor mounted rotated 90 degrees about z: sensor x = body y
    m = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    world.imu.mounting = np.array(m)
    dev = MPU6050(world.imu, dataclasses.replace(config.imu, mounting=m), clock)
    dev.start()
    dev.estimate_gyro_bias()
    world.body.rate = np.array([0.3, 0.0, 0.0])
    r = run(dev, clock, 0.2)
    assert r.gyro == pytest.approx([0.3, 0.0, 0.0], abs=0.01)


@pytest.mark.parametrize("who,ok", [(0x70, True), (0x98, True), (0x72, True), (0x12, False)])
def test_clone_whoami(world, config, clock, who, ok):
    world.imu.whoami = who
    world.imu.power_on()
    dev = MPU6050(world.imu, config.imu, clock)
    if ok:
        dev.start()
        assert dev.part == R.CLONES[who]
        assert run(dev, clock, 0.2).healthy
    else:
        with pytest.raises(ImuError, match="WHO_AM_I reads 0x12"):
            dev.start()


def test_wrong_address_is_a_clear_error(world, config, clock):
    import dataclasses
    dev = MPU6050(world.imu, dataclasses.replace(config.imu, address=0x69), clock)
    with pytest.raises(ImuError, match="no MPU-6050 at 0x69: ENXIO"):
        dev.start()


@pytest.mark.parametrize("code", [errno.EIO, errno.ETIMEDOUT, errno.ENXIO])
def test_i2c_errors_detected_and_recovered(world, imu, clock, code):
    run(imu, clock, 0.2)
    world.imu.faults.errno, world.imu.faults.count = code, 1
    clock.advance_ns(20_000_000)
    r = imu.read()
    assert not r.healthy and errno.errorcode[code] in r.reason
    assert run(imu, clock, 0.1).healthy
    assert imu.health.i2c_errors == 1


def test_persistent_i2c_errors_reinitialise_boundedly(world, imu, clock):
    world.imu.faults.errno, world.imu.faults.count = errno.EIO, 10**6
    r = run(imu, clock, 0.5)
    assert not r.healthy
    assert imu.health.reinits == 5   # the quick attempts, in the first half second
    r = run(imu, clock, 5.0)  # errors go on: then one attempt a second, no more
    assert not r.healthy and 5 + 4 <= imu.health.reinits <= 5 + 6
    n = imu.health.reinits
    world.imu.faults.count = 0
    assert run(imu, clock, 1.2).healthy  # the bus is back: healthy again (at most one more re-init)
    assert imu.health.reinits <= n + 1


def test_a_reinit_cut_short_is_retried_until_the_chip_is_back(world, imu, clock):
    """A link that dies in the middle of a re-initialisation leaves the chip reset and asleep; once the
    link is back, a later (slow) re-initialisation wakes it, however long the outage was."""
    run(imu, clock, 0.2)
    world.imu.faults.errno, world.imu.faults.count = errno.EIO, 10**6
    run(imu, clock, 3.0)              # long past the quick attempts
    world.imu.brown_out()             # what a reset cut short leaves: configuration gone, asleep
    world.imu.faults.count = 0
    r = run(imu, clock, 2.5)
    assert r.healthy, r.reason
    assert imu.health.brownouts >= 1


def test_frozen_data_detected(world, imu, clock):
    run(imu, clock, 0.2)
    world.imu.faults.frozen = True
    r = run(imu, clock, 0.2)
    assert not r.healthy and "frozen" in r.reason
    world.imu.faults.frozen = False
    assert run(imu, clock, 0.1).healthy


def test_brownout_to_sleep_detected_and_reinitialised(world, imu, clock):
    run(imu, clock, 0.5)
    world.imu.brown_out()
    r = run(imu, clock, 1.2)
    assert imu.health.brownouts == 1 and imu.health.reinits == 1
    assert world.imu.regs[R.PWR_MGMT_1] == R.CLK_PLL_X
    assert run(imu, clock, 0.2).healthy


def test_all_zero_frames_flagged(world, imu, clock):
    run(imu, clock, 0.2)
    world.imu.regs[R.PWR_MGMT_1] = R.PWR_SLEEP  # asleep: nothing new, burst reads zeros
    imu.fifo_mode = False
    world.imu.regs[R.ACCEL_XOUT_H:R.ACCEL_XOUT_H + 14] = bytes(14)
    clock.advance_ns(20_000_000)
    r = imu.read()
    assert not r.healthy and "all-zero" in r.reason


def test_fifo_overflow_recovers(world, imu, clock):
    run(imu, clock, 0.1)
    clock.advance_ns(2_000_000_000)  # a stall: 400 samples into a 1024-byte FIFO
    r = imu.read()
    assert imu.health.fifo_overflows == 1
    assert r.samples == 1  # fell back to one burst this tick
    r = run(imu, clock, 0.2)
    assert r.healthy and r.samples == 4
    assert np.allclose(r.projected_gravity, [0, 0, -1], atol=0.02)


def test_burst_mode_fallback(world, config, clock):
    import dataclasses
    dev = MPU6050(world.imu, dataclasses.replace(config.imu, fifo=False), clock)
    dev.start()
    r = run(dev, clock, 1.0)
    assert r.healthy and r.samples == 1
    assert r.temperature_c == pytest.approx(30.0, abs=0.1)


def test_six_position_accel_calibration_round_trip(config, clock, tmp_path):
    import dataclasses
    from spiderbot_rt.imu import calibration as icl
    from spiderbot_rt.sim.world import SimWorld
    cfg = dataclasses.replace(config, sim=dataclasses.replace(config.sim, imu_accel_bias_g=(0.06, -0.04, 0.08),
                                                              imu_accel_scale=(1.03, 0.97, 1.05)))
    world = SimWorld(cfg, clock, register=False)
    dev = MPU6050(world.imu, cfg.imu, clock)
    dev.start()
    poses = {"+X up": (0, -math.pi / 2), "-X up": (0, math.pi / 2), "+Y up": (math.pi / 2, 0),
             "-Y up": (-math.pi / 2, 0), "+Z up": (0, 0), "-Z up": (math.pi, 0)}
    means = {}
    for label, (roll, pitch) in poses.items():
        world.body.roll, world.body.pitch = roll, pitch
        means[label] = dev.mean_raw_accel(1.0)
    offset, scale = icl.fit(means)
    assert offset == pytest.approx(np.array([0.06, -0.04, 0.08]) * R.G, abs=0.02)
    assert scale == pytest.approx(1 / np.array([1.03, 0.97, 1.05]), abs=0.003)
    path = str(tmp_path / "imu_cal.yaml")
    icl.save(path, offset, scale)
    calibrated = MPU6050(world.imu, cfg.imu, clock)
    calibrated.start(path)
    world.body.roll, world.body.pitch = 0.0, 0.0
    r = run(calibrated, clock, 0.5)
    assert np.linalg.norm(r.accel) == pytest.approx(R.G, abs=0.05)
    world.body.roll = math.pi / 2
    r = run(calibrated, clock, 0.5)
    assert r.accel[1] == pytest.approx(R.G, abs=0.05)


def test_malformed_imu_calibration_file_is_named(world, config, clock, tmp_path):
    p = tmp_path / "imu_cal.yaml"
    p.write_text("accel_offset: [0, 0]\n")
    dev = MPU6050(world.imu, config.imu, clock)
    from spiderbot_rt.yamlsrc import ConfigError
    with pytest.raises(ConfigError, match="imu_cal.yaml:1: accel_offset: expected"):
        dev.start(str(p))


def test_imu_calibrate_cli_rehearsal(tmp_path):
    import shutil
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from conftest import CONFIG
    cfg = tmp_path / "robot.yaml"
    shutil.copy(CONFIG, cfg)
    r = CliRunner().invoke(main, ["imu", "calibrate", "--sim", "--yes", "--seconds", "0.5", "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "imu_calibration.yaml").exists()
    assert "scale 1.00" in r.output


def test_a_flaky_sensor_is_not_reinitialised_more_than_once_a_second(world, imu, clock):
    """A connector that fails three reads in four: each re-initialisation (160 ms on the loop's thread)
    is followed by a good read, which must not buy five more quick attempts."""
    run(imu, clock, 0.2)
    t0 = clock.now_ns()
    for k in range(500):   # 10 s of 50 Hz reads, and the re-initialisations' own sleeps
        world.imu.faults.errno, world.imu.faults.count = (errno.EIO, 1) if k % 4 else (0, 0)
        clock.advance_ns(20_000_000)
        imu.read()
    elapsed_s = (clock.now_ns() - t0) / 1e9
    assert 5 < imu.health.reinits <= 5 + elapsed_s + 1
