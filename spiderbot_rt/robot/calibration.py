"""Joint calibration, kept apart from the robot description: per-joint zero (counts) and direction.

``config/calibration.yaml``::

    joints:
      FL_coxa: {zero: 515, direction: 1}
      FL_femur: {zero: 2048, direction: 1, homing_offset: -12}   # ST3215 may keep its zero in EEPROM
      ML_coxa: {zero: 512, direction: 1, counts_per_rad: 272.9}  # measured by `calibrate scale`
"""

from __future__ import annotations

import dataclasses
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


def load_calibration(path: str) -> dict[str, JointCalibration]:
    if not path or not os.path.exists(path):
        return {}
    root = Section(load_yaml(path), "", path)
    joints = root.section("joints")
    out = {}
    for name in joints.node:
        j = joints.section(name)
        lim = j.get("limits", list, None)
        out[name] = JointCalibration(
            zero=j.get("zero", int),
            direction=j.get("direction", int, 1, lambda v: None if v in (1, -1) else "must be 1 or -1"),
            homing_offset=j.get("homing_offset", int, None),
            limits=(float(lim[0]), float(lim[1])) if lim else None,
            counts_per_rad=j.get("counts_per_rad", float, None),
        )
        j.finish()
    root.finish()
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
    return apply_calibration(config, load_calibration(calibration_path(config)))
