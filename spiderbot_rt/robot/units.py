"""Register values in physical units for people (``servo read``): counts -> rad/deg at a joint, voltage in
volts, load in percent. Raw values stay raw on the wire and in logs; this is display only."""

from __future__ import annotations

import math

POSITION_REGISTERS = ("present_position", "goal_position", "min_angle_limit", "max_angle_limit")


def physical(name: str, raw: int, model, joint=None) -> str:
    """'' when the register has no physical reading; else e.g. '+0.153 rad (+8.8 deg) at FL_coxa'."""
    if name in POSITION_REGISTERS:
        if joint is not None:
            rad = joint.to_rad(raw)
            return f"{rad:+.3f} rad ({math.degrees(rad):+.1f} deg) at {joint.name}"
        deg = raw / model.counts_per_rad * 180 / math.pi
        return f"{deg:.1f} deg from count 0"
    if name == "present_voltage":
        return f"{raw / 10:.1f} V"
    if name in ("present_temperature", "max_temperature"):
        return f"{raw} C"
    if name in ("present_load", "torque_limit", "max_torque"):
        return f"{raw / 10:.1f} %"
    if name in ("present_speed", "goal_speed"):
        return f"{raw / model.counts_per_rad:+.2f} rad/s"
    if name == "present_current":
        return f"{raw * 6.5:.0f} mA"
    if name == "homing_offset":
        return f"{raw / model.counts_per_rad:+.3f} rad"
    return ""
