"""Mahony complementary filter (gyro integration corrected towards the accelerometer's gravity).

Conventions: the quaternion is q_world_body (w, x, y, z); body frame x forward, y left, z up.
``projected_gravity`` is gravity expressed in the body frame, (0, 0, -1) when level (mjlab).
"""

from __future__ import annotations

import math

import numpy as np


class MahonyFilter:
    def __init__(self, kp: float = 1.0, ki: float = 0.05):
        self.kp, self.ki = kp, ki
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.integral = np.zeros(3)
        self.initialised = False

    def reset_from_accel(self, accel: np.ndarray) -> None:
        """Start from the attitude the accelerometer implies (roll and pitch; yaw 0)."""
        ax, ay, az = accel / (np.linalg.norm(accel) or 1.0)
        roll = math.atan2(ay, az)
        pitch = math.atan2(-ax, math.hypot(ay, az))
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        self.q = np.array([cr * cp, sr * cp, cr * sp, -sr * sp])
        self.integral[:] = 0.0
        self.initialised = True

    def update(self, gyro: np.ndarray, accel: np.ndarray, dt: float) -> None:
        """One sample: gyro in rad/s, accel (specific force) in any unit, both in the body frame."""
        if not self.initialised:
            self.reset_from_accel(accel)
        w, x, y, z = self.q
        norm = math.sqrt(accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2)
        omega = gyro
        if norm > 1e-6:
            a = accel / norm
            # the "up" direction predicted by the current attitude, in the body frame
            vx = 2 * (x * z - w * y)
            vy = 2 * (w * x + y * z)
            vz = w * w - x * x - y * y + z * z
            e = np.array([a[1] * vz - a[2] * vy, a[2] * vx - a[0] * vz, a[0] * vy - a[1] * vx])
            if self.ki > 0:
                self.integral += self.ki * e * dt
            omega = gyro + self.kp * e + self.integral
        gx, gy, gz = omega * (0.5 * dt)
        q = np.array([w - x * gx - y * gy - z * gz,
                      x + w * gx + y * gz - z * gy,
                      y + w * gy - x * gz + z * gx,
                      z + w * gz + x * gy - y * gx])
        self.q = q / np.linalg.norm(q)

    def projected_gravity(self) -> np.ndarray:
        w, x, y, z = self.q
        up = np.array([2 * (x * z - w * y), 2 * (w * x + y * z), w * w - x * x - y * y + z * z])
        return -up

    def tilt_deg(self) -> float:
        g = self.projected_gravity()
        return math.degrees(math.acos(max(-1.0, min(1.0, -g[2]))))
