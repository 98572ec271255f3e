"""The float Mahony filter and sample conversion match the vector formulation they replaced."""

import math

import numpy as np

from spiderbot_rt.imu.attitude import MahonyFilter


def _reference_update(q, integral, gyro, accel, dt, kp, ki):
    w, x, y, z = q
    omega = gyro
    a = accel / np.linalg.norm(accel)
    v = np.array([2 * (x * z - w * y), 2 * (w * x + y * z), w * w - x * x - y * y + z * z])
    e = np.cross(a, v)
    integral = integral + ki * e * dt
    omega = gyro + kp * e + integral
    gx, gy, gz = omega * (0.5 * dt)
    q = np.array([w - x * gx - y * gy - z * gz, x + w * gx + y * gz - z * gy,
                  y + w * gy - x * gz + z * gx, z + w * gz + x * gy - y * gx])
    return q / np.linalg.norm(q), integral


def test_float_filter_matches_the_vector_formulation():
    rng = np.random.default_rng(3)
    f = MahonyFilter(kp=1.0, ki=0.05)
    f.reset_from_accel(np.array([0.5, -0.3, 9.6]))
    q, integral = f.q, f.integral
    for _ in range(500):
        gyro = rng.normal(0, 0.5, 3)
        accel = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 1.0, 3)
        f.update(tuple(gyro), tuple(accel), 0.005)
        q, integral = _reference_update(q, integral, gyro, accel, 0.005, 1.0, 0.05)
    assert np.allclose(f.q, q, atol=1e-12) and np.allclose(f.integral, integral, atol=1e-12)
    w, x, y, z = q
    up = np.array([2 * (x * z - w * y), 2 * (w * x + y * z), w * w - x * x - y * y + z * z])
    assert np.allclose(f.projected_gravity(), -up)
    assert math.isclose(f.tilt_deg(), math.degrees(math.acos(up[2])), abs_tol=1e-9)


def test_conversion_matches_the_matrix_formulation(config):
    from spiderbot_rt.imu.mpu6050 import MPU6050
    from spiderbot_rt.sim.world import SimWorld
    world = SimWorld(config, register=False)
    imu = MPU6050(world.imu, config.imu, world.clock)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    imu.mounting = rot
    imu.cal.accel_offset, imu.cal.accel_scale = np.array([0.1, -0.2, 0.3]), np.array([1.01, 0.99, 1.02])
    imu.cal.gyro_bias = np.array([0.01, 0.02, -0.03])
    words = (1200, -3400, 16000, 250, -125, 32000)
    g, a = imu._convert(words)
    acc = (np.array(words[:3]) * imu.accel_scale - imu.cal.accel_offset) * imu.cal.accel_scale
    assert np.allclose(a, rot @ acc)
    assert np.allclose(g, rot @ (np.array(words[3:]) * imu.gyro_scale) - imu.cal.gyro_bias)
