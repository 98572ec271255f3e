"""Accelerometer calibration: a six-position fit of per-axis offset and scale (a_c = s * (a_u - b)),
kept in its own file (``imu.calibration_file``). Offset alone is not enough on cheap modules."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import yaml

from . import registers as R

# (label, sensor axis, sign): the axis that must point up
FACES = [("+X up", 0, 1), ("-X up", 0, -1), ("+Y up", 1, 1), ("-Y up", 1, -1), ("+Z up", 2, 1),
         ("-Z up", 2, -1)]


def fit(means: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """From the mean raw accel (m/s^2, sensor frame) in each face, offset and scale per axis."""
    offset, scale = np.zeros(3), np.ones(3)
    for axis in range(3):
        up = means[FACES[2 * axis][0]][axis]
        down = means[FACES[2 * axis + 1][0]][axis]
        if up - down < R.G:  # each should be about +g and -g
            raise ValueError(f"axis {'XYZ'[axis]}: +{up:.2f} / {down:.2f} m/s^2 do not look like +g and -g; "
                             "was the sensor turned as asked?")
        offset[axis] = (up + down) / 2
        scale[axis] = 2 * R.G / (up - down)
    return offset, scale


def save(path: str, offset: np.ndarray, scale: np.ndarray) -> None:
    data = {"accel_offset": [round(float(x), 5) for x in offset],
            "accel_scale": [round(float(x), 5) for x in scale]}
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".imu-cal-")
    with os.fdopen(fd, "w") as f:
        f.write("# written by spiderbot-rt imu calibrate (sensor frame; a_c = scale * (a - offset))\n")
        yaml.safe_dump(data, f)
    os.replace(tmp, path)


def load(path: str):
    """(offset, scale) or None when there is no file; a malformed file is an error naming it."""
    if not path or not os.path.exists(path):
        return None
    from ..yamlsrc import Section, load_yaml
    root = Section(load_yaml(path), "", path)
    out = []
    for key, default in (("accel_offset", [0, 0, 0]), ("accel_scale", [1, 1, 1])):
        v = root.get(key, list, default)
        if len(v) != 3 or not all(isinstance(x, (int, float)) for x in v):
            raise root.error(key, "expected [x, y, z]")
        out.append(np.array(v, dtype=float))
    root.finish()
    if np.any(out[1] <= 0.5) or np.any(out[1] >= 1.5):
        raise root.error("accel_scale", "implausible scale (outside 0.5..1.5); recalibrate")
    return out[0], out[1]


def six_face(dev, seconds: float, place, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """The six-position procedure: ``place(face)`` gets the sensor into each face (a person, or the
    simulated body turned), ``dev`` averages its raw accel there, and the offset/scale fit follows.
    ``progress(face, fraction)`` as each average runs."""
    from ..imu.mpu6050 import ImuError
    means = {}
    for face, _, _ in FACES:
        place(face)
        means[face] = dev.mean_raw_accel(seconds, (lambda frac, f=face: progress(f, frac)) if progress else None)
    try:
        return fit(means)
    except ValueError as e:
        raise ImuError(f"six-face calibration: {e}") from None
