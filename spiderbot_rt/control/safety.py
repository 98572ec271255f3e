"""The safety layer's pieces: the states (the transitions between them are the supervisor's table,
``supervisor.py``), the tilt and action checks (the triggers themselves, with their counters and
windows, are the FaultMonitor's: ``faults.py``), and the shaping of every target that reaches a servo
(joint limits, maximum change per tick).
"""

from __future__ import annotations

import math
from enum import Enum

import numpy as np


class State(str, Enum):
    INIT = "INIT"
    IMU_CALIBRATION = "IMU_CALIBRATION"
    STANDUP = "STANDUP"
    RUNNING = "RUNNING"
    STAND = "STAND"
    FAULT = "FAULT"
    ESTOP = "ESTOP"
    SHUTDOWN = "SHUTDOWN"


_MIN, _MAX, _COUNT = np.minimum, np.maximum, np.add.reduce   # per tick: C calls, no Python wrappers


class TargetShaper:
    """Clamp to joint limits, then limit the change from the previous commanded target."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, max_step: float):
        self.lower, self.upper, self.max_step = lower, upper, max_step
        self.previous: np.ndarray | None = None
        self.clamped = 0
        self.rate_limited = 0

    def reset(self, pose: np.ndarray) -> None:
        self.previous = np.clip(pose, self.lower, self.upper)

    def shape(self, targets: np.ndarray) -> np.ndarray:
        # np.clip's own definition, as two ufunc calls (np.clip goes through three Python frames a call)
        limited = _MIN(_MAX(targets, self.lower), self.upper)
        self.clamped += int(_COUNT(limited != targets))
        if self.previous is not None:
            step = _MIN(_MAX(limited - self.previous, -self.max_step), self.max_step)
            out = self.previous + step
            self.rate_limited += int(_COUNT(out != limited))
        else:
            out = limited
        self.previous = out
        return out


def tilt_deg(projected_gravity: np.ndarray) -> float:
    g = projected_gravity / (np.linalg.norm(projected_gravity) or 1.0)
    return math.degrees(math.acos(max(-1.0, min(1.0, -float(g[2])))))


def action_problem(action: np.ndarray, max_abs: float) -> str | None:
    if not np.all(np.isfinite(action)):
        bad = [i for i, a in enumerate(action) if not math.isfinite(a)]
        return f"non-finite policy output at action index {bad}"
    peak = float(np.max(np.abs(action))) if action.size else 0.0
    if peak > max_abs:
        return f"policy output {peak:.2f} exceeds |action| <= {max_abs:g}"
    return None
