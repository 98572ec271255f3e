"""Joint calibration, kept apart from the robot description: per-joint zero (counts) and direction.

``config/calibration.yaml``::

    joints:
      FL_coxa: {zero: 515, direction: 1}
      FL_femur: {zero: 2048, direction: 1, homing_offset: -12}   # ST3215 may keep its zero in EEPROM
      ML_coxa: {zero: 512, direction: 1, counts_per_rad: 272.9}  # measured by `calibrate scale`
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile

import yaml

from ..yamlsrc import ConfigError, Section, load_yaml
from .config import Config, JointConfig


@dataclasses.dataclass(frozen=True)
class JointCalibration:
    zero: int
    direction: int = 1
    homing_offset: int | None = None   # written to the ST3215 EEPROM instead of a software zero
    limits: tuple[float, float] | None = None
    counts_per_rad: float | None = None  # measured (calibrate scale); None: the model's nominal value


class CalibrationFileError(ConfigError):
    """Every problem of a calibration file at once, one ``path:line: key: problem`` line each."""

    def __init__(self, problems: list[ConfigError]):
        self.problems = problems
        first = problems[0]
        super().__init__(first.path, first.line, first.key, first.problem)
        self.args = ("\n".join(str(p) for p in problems),)

    def __str__(self) -> str:
        return self.args[0]


def load_calibration(path: str, config: Config | None = None) -> dict[str, JointCalibration]:
    """The calibration file, validated like the robot description. With ``config`` each entry is also
    checked against its joint: known name, zero within the servo's counts, limits inside the range the
    servo can reach from that zero (limits outside it would defeat the joint-limit clamp)."""
    if not path or not os.path.exists(path):
        return {}
    root = Section(load_yaml(path), "", path)
    joints = root.section("joints")
    problems: list[ConfigError] = []
    out = {}

    def attempt(fn):
        try:
            return fn()
        except ConfigError as e:
            problems.append(e)
            return None

    for name in joints.node:
        j = attempt(lambda: joints.section(name))
        if j is None:
            continue
        joint = config.joints.get(name) if config is not None else None
        if config is not None and joint is None:
            problems.append(joints.error(name, f"no joint {name!r} in the robot description"))
            continue
        pmax = joint.model.position_max if joint else None
        zero = attempt(lambda: j.get("zero", int, check=lambda v: None if pmax is None or 0 <= v <= pmax
                                     else f"{v} is outside the servo's counts 0..{pmax}"))
        direction = attempt(lambda: j.get("direction", int, 1,
                                          lambda v: None if v in (1, -1) else "must be 1 or -1"))
        homing = attempt(lambda: j.get("homing_offset", int, None,
                                       lambda v: None if -2047 <= v <= 2047 else "must be -2047..2047"))
        lim = attempt(lambda: j.get("limits", list, None))
        limits = None
        if lim is not None:
            if len(lim) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in lim):
                problems.append(j.error("limits", "expected [min, max] in radians"))
            else:
                lo, hi = float(lim[0]), float(lim[1])
                if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                    problems.append(j.error("limits", f"need finite min < max, got [{lo}, {hi}]"))
                else:
                    limits = (lo, hi)
        if joint is not None and limits is not None and zero is not None and direction is not None:
            span = dataclasses.replace(joint, zero=zero, direction=direction)
            reach = sorted((span.to_rad(0), span.to_rad(joint.model.position_max)))
            outside = [v for v in limits if not reach[0] <= v <= reach[1]]
            if outside:
                problems.append(j.error("limits", f"{outside[0]} rad is outside {name}'s physical range "
                                                  f"[{reach[0]:+.2f}, {reach[1]:+.2f}] rad from zero {zero}"))
                limits = None
        cpr = attempt(lambda: j.get("counts_per_rad", float, None,
                                    lambda v: None if math.isfinite(v) and v > 0 else "must be a positive number"))
        attempt(j.finish)
        if zero is not None and direction is not None:
            out[name] = JointCalibration(zero=zero, direction=direction, homing_offset=homing, limits=limits,
                                         counts_per_rad=cpr)
    attempt(root.finish)
    if problems:
        raise CalibrationFileError(problems)
    return out


def save_calibration(path: str, cal: dict[str, JointCalibration]) -> None:
    """Atomic write (temp file + rename): a crash never leaves half a calibration."""
    data = {"joints": {}}
    for name, c in cal.items():
        entry = {"zero": int(c.zero), "direction": int(c.direction)}
        if c.homing_offset is not None:
            entry["homing_offset"] = int(c.homing_offset)
        if c.limits is not None:
            entry["limits"] = [round(float(c.limits[0]), 4), round(float(c.limits[1]), 4)]
        if c.counts_per_rad is not None:
            entry["counts_per_rad"] = round(float(c.counts_per_rad), 2)
        data["joints"][name] = entry
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".calibration-", dir=directory)
    try:
        with os.fdopen(fd, "w") as f:
            f.write("# written by spiderbot-rt calibrate\n")
            yaml.safe_dump(data, f, sort_keys=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def apply_calibration(config: Config, cal: dict[str, JointCalibration]) -> Config:
    """A config whose joints use the calibrated zero/direction/limits."""
    joints: dict[str, JointConfig] = {}
    for name, j in config.joints.items():
        c = cal.get(name)
        if c is None:
            joints[name] = j
            continue
        if not 0 <= c.zero <= j.model.position_max:
            raise ConfigError(config.calibration_file or "calibration", None, f"joints.{name}.zero",
                              f"{c.zero} outside 0..{j.model.position_max}")
        joints[name] = dataclasses.replace(j, zero=c.zero, direction=c.direction,
                                           limits=c.limits or j.limits,
                                           counts_per_rad=c.counts_per_rad or j.counts_per_rad)
    return dataclasses.replace(config, joints=joints)


def calibration_path(config: Config) -> str:
    return config.resolve(config.calibration_file) if config.calibration_file else ""


def load_robot_config(path: str) -> Config:
    """The robot description with its calibration file applied: what every command runs on."""
    from .config import load_config
    config = load_config(path)
    return apply_calibration(config, load_calibration(calibration_path(config), config))
