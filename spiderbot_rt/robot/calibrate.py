"""Calibration against the robot: zero (reference pose), range (moved by hand), direction (nudged and
confirmed), verify (servo EEPROM and calibration against the files). Writes go to the calibration file,
never to the robot description."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..feetech.tables import BAUD_TO_CODE, STS
from .calibration import JointCalibration
from .config import Config
from .hardware import Robot

RANGE_MARGIN_RAD = 0.05


from ..errors import SpiderbotError


class CalibrationError(SpiderbotError):
    """Calibration cannot be done as asked (a joint that did not move, a servo that did not answer)."""


def zero(robot: Robot, use_homing_offset: bool = False) -> dict[str, JointCalibration]:
    """Counts of every joint in the reference pose become its zero. With ``use_homing_offset`` the ST3215s
    store the zero in their EEPROM homing offset instead (present then reads 2048 in the pose)."""
    state = robot.read()
    missing = [n for n, ok in zip(robot.names, state.responded) if not ok]
    if missing:
        raise CalibrationError(f"no reply from {', '.join(missing)}")
    out = {}
    for i, j in enumerate(robot.joints):
        counts = int(state.counts[i])
        if use_homing_offset and j.model.family is STS:
            bus = robot.buses[j.bus]
            actual = counts + bus.read(j.id, "homing_offset")  # present = actual - offset
            offset = max(-2047, min(2047, actual - 2048))      # sign-magnitude, bit 11
            bus.write(j.id, "homing_offset", offset)            # EEPROM: unlocked and re-locked
            out[j.name] = JointCalibration(zero=bus.read(j.id, "present_position"), direction=j.direction,
                                           homing_offset=offset)
        else:
            out[j.name] = JointCalibration(zero=counts, direction=j.direction)
    return out


class RangeRecorder:
    """Min and max of every joint while it is moved by hand (torque off)."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.lo = np.full(len(robot.names), np.inf)
        self.hi = np.full(len(robot.names), -np.inf)
        self.last = np.full(len(robot.names), np.nan)

    def sample(self) -> np.ndarray:
        """Read every joint once; returns the positions (nan where a servo did not answer)."""
        s = self.robot.read()
        pos = np.where(s.responded, s.position, np.nan)
        self.lo = np.fmin(self.lo, pos)
        self.hi = np.fmax(self.hi, pos)
        self.last = pos
        return pos

    def proposal(self, margin: float = RANGE_MARGIN_RAD) -> dict[str, tuple[float, float]]:
        out = {}
        for i, name in enumerate(self.robot.names):
            if not (math.isfinite(self.lo[i]) and math.isfinite(self.hi[i])) or self.hi[i] - self.lo[i] < 2 * margin:
                raise CalibrationError(f"{name} did not move (range {self.lo[i]:.3f}..{self.hi[i]:.3f} rad): "
                                   "move every joint through its range")
            out[name] = (round(float(self.lo[i] + margin), 4), round(float(self.hi[i] - margin), 4))
        return out


def nudge(robot: Robot, joint_name: str, step_rad: float = 0.1, torque_limit: float = 0.2, settle=None) -> float:
    """Torque on at a low limit, move one joint +step from where it is, return the measured change."""
    i = robot.index[joint_name]
    start = robot.read()
    j = robot.joints[i]
    bus = robot.buses[j.bus]
    here = int(start.counts[i])
    bus.write(j.id, "goal_position", here)
    if j.model.family is STS:
        bus.write(j.id, "torque_limit", int(torque_limit * 1000))
    bus.write(j.id, "torque_enable", 1)
    try:
        bus.write(j.id, "goal_position", j.to_counts(start.position[i] + step_rad))
        if settle:
            settle()
        moved = robot.read().position[i] - start.position[i]
        bus.write(j.id, "goal_position", here)
        if settle:
            settle()
        return float(moved)
    finally:
        bus.write(j.id, "torque_enable", 0)


def check_moves(robot: Robot, joint_name: str, step_rad: float = 0.1, settle=None) -> float:
    """Nudge one joint; the measured change, or CalibrationError when it moved less than a quarter of
    the step (blocked, torque limit too low, not powered)."""
    moved = nudge(robot, joint_name, step_rad, settle=settle)
    if abs(moved) < step_rad / 4:
        raise CalibrationError(f"{joint_name} moved only {moved:+.3f} rad of {step_rad} (blocked? torque "
                               "limit too low? not powered?)")
    return moved


def positive_direction_hint(joint_name: str) -> str:
    """What the policy's positive direction looks like, for the person watching the nudge."""
    if "coxa" in joint_name:
        return "coxa: positive = leg swings forward (counter-clockwise seen from above)"
    return "femur: positive = foot lifts"


def verify(robot: Robot, config: Config, cal: dict[str, JointCalibration]) -> list[str]:
    """Differences between the servos' EEPROM and the files. Empty when everything agrees."""
    problems = robot.verify()
    for j in robot.joints:
        bus = robot.buses[j.bus]
        try:
            if bus.read(j.id, "lock") != 1:
                problems.append(f"{j.name}: EEPROM is unlocked (Lock = 0)")
            baud_code = bus.read(j.id, "baud_rate")
            if baud_code != BAUD_TO_CODE[config.buses[j.bus].baud]:
                problems.append(f"{j.name}: baud code {baud_code}, the bus runs {config.buses[j.bus].baud}")
            c = cal.get(j.name)
            if j.model.family is STS:
                offset = bus.read(j.id, "homing_offset")
                want = c.homing_offset if c and c.homing_offset is not None else None
                if want is not None and offset != want:
                    problems.append(f"{j.name}: homing offset {offset} in EEPROM, {want} in the calibration")
                if bus.read(j.id, "phase") & 0x10:
                    problems.append(f"{j.name}: multi-turn feedback (phase bit 4) is set")
            lo, hi = bus.read(j.id, "min_angle_limit"), bus.read(j.id, "max_angle_limit")
            for v in j.limits:
                c_ = j.to_counts(v)
                if not (lo == 0 and hi == 0) and not lo <= c_ <= hi:
                    problems.append(f"{j.name}: limit {v:+.3f} rad ({c_} counts) is outside the servo's angle "
                                    f"limits {lo}..{hi}")
        except Exception as e:  # a servo that stops answering mid-check is a finding too
            problems.append(f"{j.name}: {e}")
    return problems


def diff(old: dict[str, JointCalibration], new: dict[str, JointCalibration]) -> list[str]:
    lines = []
    for name, c in new.items():
        o = old.get(name)
        if o != c:
            lines.append(f"  {name}: {_fmt(o)} -> {_fmt(c)}")
    return lines


def _fmt(c: JointCalibration | None) -> str:
    if c is None:
        return "(none)"
    parts = [f"zero {c.zero}", f"direction {c.direction:+d}"]
    if c.homing_offset is not None:
        parts.append(f"homing offset {c.homing_offset}")
    if c.counts_per_rad is not None:
        parts.append(f"{c.counts_per_rad:.1f} counts/rad")
    if c.limits:
        parts.append(f"limits [{c.limits[0]:+.3f}, {c.limits[1]:+.3f}]")
    return ", ".join(parts)


def merge(old: dict[str, JointCalibration], config: Config, **per_joint) -> dict[str, JointCalibration]:
    """The calibration with some fields replaced per joint (e.g. limits={name: (lo, hi)})."""
    out = {}
    for name, j in config.joints.items():
        base = old.get(name) or JointCalibration(zero=j.zero, direction=j.direction)
        changes = {k: v[name] for k, v in per_joint.items() if name in v}
        out[name] = dataclasses.replace(base, **changes)
    return out


SCALE_TOLERANCE = 0.03  # a measured scale this far outside the sources' range means the marks were misread


def scale_from_marks(joint, counts_a: float, counts_b: float, angle_rad: float) -> tuple[float, str]:
    """Counts per radian from two marks ``angle_rad`` apart; refuses a value outside the model's
    documented range (``Model.counts_per_rev_range``, widened by SCALE_TOLERANCE). Returns (counts per
    rad, a sentence comparing it with the nominal value and the sources)."""
    if angle_rad <= 0:
        raise CalibrationError("the angle between the marks must be positive")
    moved = abs(counts_b - counts_a)
    if moved < 20:
        raise CalibrationError(f"{joint.name} moved only {moved:.0f} counts between the marks")
    cpr = moved / angle_rad
    lo, hi = (x / (2 * math.pi) for x in joint.model.counts_per_rev_range)
    if not lo * (1 - SCALE_TOLERANCE) <= cpr <= hi * (1 + SCALE_TOLERANCE):
        raise CalibrationError(f"{joint.name}: {cpr:.1f} counts/rad is outside {lo:.1f}..{hi:.1f} for a "
                               f"{joint.model.name} (marks misplaced, or the angle is not "
                               f"{math.degrees(angle_rad):.1f} deg?)")
    nominal = joint.model.counts_per_rad
    deg_per_1024 = 1024 / cpr * 180 / math.pi
    return cpr, (f"{joint.name}: {cpr:.1f} counts/rad ({deg_per_1024:.0f} deg per 1024 counts), "
                 f"{(cpr / nominal - 1) * 100:+.1f} % from the nominal {nominal:.1f}")
