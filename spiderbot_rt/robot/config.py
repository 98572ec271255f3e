"""The robot description (``config/spiderbot.yaml``): load, validate, report ``file:line: key: problem``.

Everything is validated on load, so a bad file fails before a servo moves. Calibration (zeros found by
``calibrate zero``) lives in its own file and overrides the zeros here (see ``robot.calibration``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass

from ..feetech.tables import BAUD_CODES, MAX_ID, Model, model_by_name
from ..yamlsrc import ConfigError, Section, load_yaml, read_section, setting, settings_of  # noqa: F401 (ConfigError: re-exported)

JOINT_NAMES = tuple(f"{leg}_{part}" for leg in ("FL", "ML", "RL", "FR", "MR", "RR") for part in ("coxa", "femur"))


# -- checks: each returns a problem or None -----------------------------------------------------------------
def _positive(v) -> str | None:
    return None if v > 0 else f"must be > 0, got {v}"


def _non_negative(v) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v}"


def _one_of(*options):
    def check(v):
        return None if v in options else f"must be one of {', '.join(map(str, options))}; got {v!r}"
    return check


def _within(lo, hi, unit: str = "", lo_open: bool = False):
    """lo <= v <= hi (lo < v with ``lo_open``); ``unit`` follows the range in the message."""
    shown = f"in ({lo}, {hi}]" if lo_open else f"{lo}..{hi}"

    def check(v):
        ok = (lo < v if lo_open else lo <= v) and v <= hi
        return None if ok else f"must be {shown}{' ' + unit if unit else ''}, got {v}"
    return check


def _ticks_within(rate_hz: float, seconds: float = 1.0, least: int = 1, nullable: bool = False):
    """A tick count on a safety key: at least ``least``, at most ``seconds`` of ticks at ``rate_hz`` (a
    trigger that waits longer is not a trigger)."""
    most = max(least, int(rate_hz * seconds))

    def check(v):
        if least <= v <= most:
            return None
        return (f"must be {least}..{most} ticks (at most {seconds:g} s at control.rate_hz {rate_hz:g}), got {v}"
                + ("; null switches this trigger off" if nullable and v > most else ""))
    return check


# A trigger switched off with an explicit ``null`` (never a huge number): the count it compares with.
TRIGGER_OFF = 2**62
NULLABLE_SAFETY = {"overrun_limit": "the overrun and stall triggers are off"}


def _safety_key(check=None, kind: type = float, *, ticks: float | None = None, least: int = 1):
    """A bounded safety key (issue #23: a limit out of reach is a trigger switched off). ``check`` bounds
    a value; ``ticks``: a tick count, at most that many seconds of ticks at control.rate_hz (read first,
    ``ctx["rate_hz"]``). An explicit ``null`` is refused, except for the keys in NULLABLE_SAFETY, where it
    switches the trigger off (TRIGGER_OFF; said at start-up, ``SafetyConfig.triggers_off``)."""
    def parse(s: Section, k: str, default, ctx):
        nullable = k in NULLABLE_SAFETY
        if k in s.node and s.node[k] is None:
            if not nullable:
                raise s.error(k, "null would switch this trigger off, and it cannot be: give a value")
            return TRIGGER_OFF
        c = check if ticks is None else _ticks_within(ctx.get("rate_hz", 50.0), ticks, least, nullable)
        return s.get(k, kind, default, c)
    return parse


def _sit_pose(s: Section, k: str, default, ctx) -> dict[str, float]:
    """``safety.sit_pose``: {joint: rad}, each within the joint's limits."""
    sub = s.section(k)
    out = {}
    for jn in sub.node:
        if jn not in ctx["joints"]:
            raise sub.error(jn, f"no joint {jn!r}")
        lo, hi = ctx["joints"][jn].limits
        out[jn] = sub.get(jn, float, check=_within(round(lo, 3), round(hi, 3), "rad (the joint's limits)"))
    return out


def _name_chunk(v) -> str | None:
    return None if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", v) else \
        f"must be 1-64 of A-Z a-z 0-9 _ - (teleop's \"to\" and fleet.name); got {v!r}"


# -- parsers for keys whose shape the plain types cannot say -------------------------------------------------
_WINDOW_MS = _within(0, 10000, "ms", lo_open=True)   # a trigger window: at most 10 s


def _window_limit(window_key: str, window_default: float):
    """A trigger window's limit: in (0, the window] (the window key is read, and checked, first)."""
    def parse(s: Section, k: str, default, ctx) -> float:
        w = s.get(window_key, float, window_default, _WINDOW_MS)
        v = s.get(k, float, default)
        if not (0 < v <= w and math.isfinite(v)):   # the default too, against a shorter window
            where = k if k in s.node else window_key
            raise s.error(where, f"{k} must be in (0, {window_key} = {w:g}], got {v:g}")
        return v
    return parse


def _vec3(what: str):
    def parse(s: Section, k: str, default, ctx) -> tuple[float, float, float]:
        v = s.get(k, list, list(default))
        if len(v) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise s.error(k, f"expected [x, y, z]{what}")
        if not all(math.isfinite(x) for x in v):
            raise s.error(k, "must be finite")
        return tuple(float(x) for x in v)
    return parse


def _mounting(s: Section, k: str, default, ctx):
    m = s.get(k, list, None)
    if m is None:
        return default
    try:
        rows = tuple(tuple(float(x) for x in row) for row in m)
        if len(rows) != 3 or any(len(r) != 3 for r in rows):
            raise ValueError
    except (TypeError, ValueError):
        raise s.error(k, "expected a 3x3 rotation matrix (sensor axes in body frame)") from None
    problem = _rotation_problem(rows)
    if problem:
        raise s.error(k, problem)
    return rows


def _rotation_problem(m) -> str | None:
    import numpy as np
    a = np.array(m, dtype=float)
    if not np.all(np.isfinite(a)):
        return "must be finite"
    if not np.allclose(a @ a.T, np.eye(3), atol=1e-6):
        return "not orthonormal (rows must be unit length and perpendicular)"
    if abs(np.linalg.det(a) - 1.0) > 1e-6:
        return "determinant is -1: a reflection, not a rotation (swap two axes or flip a sign)"
    return None


def _cpu_list(s: Section, k: str, default, ctx) -> tuple[int, ...]:
    v = s.get(k, list, list(default))
    if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in v):
        raise s.error(k, "expected a list of CPU numbers")
    return tuple(v)


def _endpoints(s: Section, k: str, default, ctx) -> tuple[str, ...]:
    v = s.get(k, list, list(default))
    if not all(isinstance(e, str) and "/" in e for e in v):
        raise s.error(k, "expected a list of zenoh endpoints like tcp/127.0.0.1:7447")
    return tuple(v)


def _fault_bits(s: Section, k: str, default, ctx) -> tuple[str, ...]:
    from ..feetech.tables import ERROR_BITS
    v = s.get(k, list, list(default))
    known = set(ERROR_BITS.values()) if isinstance(ERROR_BITS, dict) else set(ERROR_BITS)
    bad = [b for b in v if b not in known]
    if bad:
        raise s.error(k, f"unknown error bit {bad[0]!r} (known: {', '.join(sorted(known))})")
    return tuple(v)


def _joint_map(s: Section, k: str, default, ctx) -> dict:
    m = s.get(k, dict, {})
    for a, v in m.items():
        ok = isinstance(a, str) and (isinstance(v, str) or (
            isinstance(v, dict) and isinstance(v.get("joint"), str) and set(v) <= {"joint", "sign", "offset"}
            and v.get("sign", 1) in (1, -1) and isinstance(v.get("offset", 0.0), (int, float))))
        if not ok:
            raise s.error(k, "expected {config joint: MJCF joint name, or {joint: NAME, sign: 1|-1, offset: RAD}}")
    return dict(m)


def _policy_joint_map(s: Section, k: str, default, ctx) -> dict[str, str]:
    """{the policy's joint name: configured joint}, each configured joint once."""
    sub = s.section(k)
    out: dict[str, str] = {}
    for own in sub.node or {}:
        target = sub.get(own, str, check=lambda v: None if v in ctx["joints"] else
                         f"no configured joint {v!r} (joints: {', '.join(ctx['joints'])})")
        if target in out.values():
            raise sub.error(own, f"joint {target!r} is already mapped")
        out[str(own)] = target
    return out


def _command_map(s: Section, k: str, default, ctx) -> dict | None:
    m = s.get(k, dict, None)
    if m is None:
        return None
    for key, value in m.items():
        if key not in ("forward", "left", "turn") or not isinstance(value, str) or \
                not re.fullmatch(r"[+-]?(lin_vel_x|lin_vel_y|ang_vel_z)", value.replace(" ", "")):
            raise s.error(k, f"{key}: {value!r}: expected forward/left/turn: [+-]lin_vel_x|lin_vel_y|ang_vel_z")
    axes = [v.replace(" ", "").lstrip("+-") for v in m.values()]
    if sorted(m) != ["forward", "left", "turn"] or len(set(axes)) != 3:
        raise s.error(k, "needs forward, left and turn, each to a different policy axis")
    return dict(m)


def _command_ranges(s: Section, k: str, default, ctx) -> dict | None:
    m = s.get(k, dict, None)
    if m is None:
        return None
    for key, value in m.items():
        if key not in ("lin_vel_x", "lin_vel_y", "ang_vel_z") or not (
                isinstance(value, list) and len(value) == 2 and
                all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value)
                and value[0] <= value[1]):
            raise s.error(k, f"{key}: {value!r}: expected lin_vel_x|lin_vel_y|ang_vel_z: [min, max]")
    return dict(m)


# The paper's domain-randomization table (sim.randomization's keys and defaults; sim/physics/randomize.py)
DR_PAPER_RANGES = {
    "foot_friction": (0.3, 1.2),
    "encoder_bias_rad": (-0.015, 0.015),
    "base_com_xy": (-0.025, 0.025),
    "base_com_z": (-0.03, 0.03),
    "base_mass_kg": (-1.0, 1.0),
    "limb_mass_scale": (0.8, 1.2),
    "motor_zero_rad": (-0.035, 0.035),
    "pd_gain_scale": (0.8, 1.2),
    "armature_scale": (0.25, 2.0),
}
TERRAIN_LIMITS = {"slope": (0.0, 30.0), "rough": (0.0, 0.1), "step": (0.0, 0.1)}


def parse_terrain(spec: str) -> tuple[str, float | None]:
    """'slope:15' -> ('slope', 15.0); a ValueError with one clear line otherwise."""
    kind, _, arg = (spec or "flat").partition(":")
    kind = kind.strip().lower()
    if kind not in ("flat", "slope", "rough", "step"):
        raise ValueError(f"unknown terrain {spec!r} (flat | slope:DEG | rough[:AMP_M] | step:HEIGHT_M)")
    if not arg:
        if kind in ("slope", "step"):
            raise ValueError(f"terrain {kind} needs a value ({kind}:{'DEG' if kind == 'slope' else 'HEIGHT_M'})")
        return kind, None
    if kind == "flat":
        raise ValueError("terrain flat takes no value")
    try:
        v = float(arg)
    except ValueError:
        raise ValueError(f"terrain {spec!r}: {arg!r} is not a number") from None
    lo, hi = TERRAIN_LIMITS[kind]
    if not lo <= v <= hi:
        raise ValueError(f"terrain {spec!r}: {v:g} outside {lo:g}..{hi:g}")
    return kind, v


def _terrain(s: Section, k: str, default, ctx) -> str:
    v = s.get(k, str, default)
    try:
        parse_terrain(v)
    except ValueError as e:
        raise s.error(k, str(e)) from None
    return v


def _randomization(s: Section, k: str, default, ctx) -> dict:
    m = s.get(k, dict, {})
    out = {}
    for key, v in m.items():
        if key not in DR_PAPER_RANGES:
            raise s.error(k, f"unknown key {key!r} (keys: {', '.join(DR_PAPER_RANGES)})")
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v) and v[0] <= v[1]):
            raise s.error(k, f"{key}: expected [lo, hi] with lo <= hi")
        out[key] = (float(v[0]), float(v[1]))
    return out


def _passive_joints(s: Section, k: str, default, ctx) -> tuple["PassiveJoint", ...]:
    out = []
    pj = s.section(k)
    for name in pj.node:
        p = pj.section(name)
        coupling_s = p.section("coupling", required=True)
        coupling = {}
        for jn, _ in coupling_s.items():
            if jn not in ctx["joints"]:
                raise coupling_s.error(jn, f"no actuated joint {jn!r}")
            coupling[jn] = coupling_s.get(jn, float)
        out.append(PassiveJoint(name, coupling, p.get("offset", float, 0.0)))
        p.finish()
    return tuple(out)


def _fleet_name(s: Section, k: str, default, ctx) -> str:
    # one zenoh key chunk, and not the fleet-wide one; defaults to the config's robot name
    return s.get(k, str, ctx["robot"], lambda v: None if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", v) and v != "fleet"
                 else f"must be 1-64 of A-Z a-z 0-9 _ - (a zenoh key chunk) and not 'fleet'; got {v!r}")


# -- the sections -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BusConfig:
    name: str
    port: str = setting(doc="a device such as /dev/spiderbot/servo_left, or sim://<name> for the simulator")
    baud: int = setting(1_000_000, _one_of(*BAUD_CODES.values()), doc="Feetech's table: 1000000 ... 38400")
    retries: int = setting(2, _non_negative, doc="re-sends of an exchange whose reply is missing or corrupt")
    reply_allowance_ms: float = setting(3.0, _positive, doc="servo turnaround + USB round trip added to the "
                                        "wire time of each exchange (the floor of the measured allowance)")
    goal_speed: int = setting(0, _within(0, 32767, "counts/s"), doc="the servos' goal_speed register while running "
                              "(0: the servo's maximum); the standup's speed limit still holds during the standup")
    acceleration: int = setting(0, _within(0, 254), doc="the STS acceleration register of the bus's ST3215s "
                                "(0: left as the servo has it)")


@dataclass(frozen=True)
class JointConfig:
    name: str
    bus: str
    id: int
    model: Model
    direction: int
    zero: int                    # raw counts at the joint's 0 rad (the policy's convention)
    limits: tuple[float, float]  # rad
    counts_per_rad: float

    def to_counts(self, rad: float) -> int:
        c = int(round(self.zero + self.direction * rad * self.counts_per_rad))
        return max(0, min(self.model.position_max, c))

    def to_rad(self, counts: float) -> float:
        return self.direction * (counts - self.zero) / self.counts_per_rad


# the keys of joints.<name>, read by _joints (they depend on the model): name -> doc
JOINT_KEYS = {
    "bus": "the bus the servo is on",
    "id": f"servo ID, 0..{MAX_ID}",
    "model": "sc15 or st3215",
    "direction": "+1 or -1: the servo's positive way is the policy's",
    "zero": "raw counts at the joint's 0 rad in the policy's convention",
    "limits": "[min, max] rad",
    "counts_per_rad": "optional; the model's nominal value otherwise (measure the SC15 with calibrate scale)",
}


@dataclass(frozen=True)
class PassiveJoint:
    """A joint the policy observes but no servo drives (the 4-bar tibia): q = offset + sum(k_i * q_i)."""

    name: str
    coupling: dict[str, float]
    offset: float = 0.0


@dataclass(frozen=True)
class ImuConfig:
    transport: str = setting("smbus", _one_of("smbus", "bridge", "sim"),
                             doc="smbus (/dev/i2c-N), bridge (the UNO Q MCU) or sim")
    i2c_bus: int = setting(1, _non_negative, doc="N of /dev/i2c-N")
    address: int = setting(0x68, _one_of(0x68, 0x69), doc="0x68, or 0x69 with AD0 high")
    bridge_socket: str = setting("/var/run/arduino-router.sock", doc="arduino-router's unix socket")
    bridge_period_ms: float = setting(20.0, _within(5, 1000, "ms"), doc="how often the UNO Q sketch pushes a batch "
                                      "(its PERIOD_MS; the transport's staleness limits scale with it)")
    sample_rate_hz: int = setting(200, _within(4, 1000, "Hz"), doc="the chip's FIFO rate")
    dlpf: int = setting(2, _within(0, 6), doc="digital low-pass filter setting, 0..6")
    gyro_range_dps: int = setting(500, _one_of(250, 500, 1000, 2000), doc="full scale, deg/s")
    accel_range_g: int = setting(4, _one_of(2, 4, 8, 16), doc="full scale, g")
    fifo: bool = setting(True, doc="read samples through the FIFO (false: the latest registers)")
    mounting: tuple[tuple[float, ...], ...] = setting(
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), parse=_mounting,
        doc="R_body_sensor, a 3x3 rotation (validated)")
    calibration_file: str = setting("", doc="accelerometer offset and scale (imu calibrate writes it)")
    filter_kp: float = setting(1.0, _non_negative, doc="attitude filter's proportional gain")
    filter_ki: float = setting(0.05, _non_negative, doc="attitude filter's integral gain")
    bias_seconds: float = setting(1.0, _positive, doc="still time for the start-up gyro bias estimate")
    bias_retries: int = setting(5, _non_negative, doc="bias estimates retried while the robot is moved")


@dataclass(frozen=True)
class PolicyConfig:
    file: str = setting("", doc="ONNX policy; builtin:demo_tripod is the bundled demo")
    base_lin_vel_substitute: str = setting("", _one_of("", "zero"), doc='"zero" feeds zeros to a policy that '
                                           'observes base_lin_vel (an explicit choice); "" refuses it')
    passive_joints: tuple[PassiveJoint, ...] = setting((), parse=_passive_joints,
                                                       doc="{name: {coupling: {joint: k}, offset}}: joints the "
                                                           "policy observes but no servo drives")
    contract: str | dict | None = setting(None, kind=(str, dict), doc="a contract: a shipped name, paper (the "
                                          "paper layout that fits), a .yaml file or inline; for a file without "
                                          "mjlab metadata, and what the metadata lack (rate, clips, ranges, frame)")
    joint_map: dict[str, str] = setting(factory=dict, parse=_policy_joint_map,
                                        doc="{the policy's joint name: configured joint}")
    rate_hz: float | None = setting(None, _within(1, 1000, "Hz"), kind=float, nullable=True,
                                    doc="the rate the policy was trained at, over the contract's")
    allow_rate_mismatch: bool = setting(False, doc="run at control.rate_hz even when the policy declares "
                                        "another rate (refused otherwise)")
    command_map: dict | None = setting(None, parse=_command_map,
                                       doc="{forward|left|turn: [+-]lin_vel_x|lin_vel_y|ang_vel_z}: the "
                                           "operator's axes to the policy's; default the contract's")
    command_ranges: dict | None = setting(None, parse=_command_ranges,
                                          doc="{lin_vel_x|lin_vel_y|ang_vel_z: [min, max]}: the policy's trained "
                                              "ranges, over the contract's")


@dataclass(frozen=True)
class SafetyConfig:
    # every key bounded (_safety_key): no value silently switches its trigger off; tick counts within
    # about a second of ticks at control.rate_hz
    standup_s: float = setting(3.0, parse=_safety_key(_within(0, 30, "s", lo_open=True)),
                               doc="ramp from the sitting pose to the default pose, (0, 30] s")
    standup_torque_limit: float = setting(0.35, _within(0, 1, lo_open=True), doc="torque limit while standing up")
    max_tilt_deg: float = setting(45.0, parse=_safety_key(_within(0, 90, "deg", lo_open=True)),
                                  doc="tilt beyond this ..., (0, 90] deg")
    tilt_ticks: int = setting(5, parse=_safety_key(kind=int, ticks=1.0), doc="... for this many ticks: FAULT")
    max_step_rad: float = setting(0.12, parse=_safety_key(_within(0, 0.5, "rad", lo_open=True)),
                                  doc="largest change of a joint target per tick, (0, 0.5] rad")
    max_abs_action: float = setting(10.0, parse=_safety_key(_within(0, 100, lo_open=True)),
                                    doc="a raw action beyond this: FAULT (and the load-time smoke inference), (0, 100]")
    unresponsive_ticks: int = setting(5, parse=_safety_key(kind=int, ticks=1.0),
                                      doc="a servo silent this many ticks: FAULT")
    # a 2S LiPo: 3.0 V/cell is its damage floor, 3.8 V/cell its storage level (a higher cutoff trips a
    # healthy pack under load)
    battery_cutoff_v: float = setting(6.6, parse=_safety_key(_within(6.0, 7.6, "V")),
                                      doc="2S LiPo at 3.3 V/cell under load ..., 6.0..7.6 V")
    battery_ticks: int = setting(50, parse=_safety_key(kind=int, ticks=2.0),
                                 doc="... for this many ticks: FAULT (at most 2 s of ticks: a pack sags slowly)")
    overrun_limit: int = setting(10, parse=_safety_key(kind=int, ticks=1.0),
                                 doc="one gap missing more deadlines than this is a stall; null: the overrun "
                                     "and stall triggers off")
    command_timeout_s: float = setting(0.5, parse=_safety_key(_within(0, 5, "s", lo_open=True)),
                                       doc="a command older than this is stale, (0, 5] s")
    stop_ramp_s: float = setting(0.5, parse=_safety_key(_within(0, 5, "s")),
                                 doc="a stale command's velocity ramps to zero over this, 0..5 s")
    on_shutdown: str = setting("sit", _one_of("sit", "torque_off"), doc="sit, or torque_off at once")
    shutdown_s: float = setting(2.0, parse=_safety_key(_within(0, 10, "s", lo_open=True)),
                                doc="stand, then sit, within this, (0, 10] s")
    sit_pose: dict[str, float] = setting(factory=dict, parse=_sit_pose,
                                         doc="{joint: rad} over the default pose (teleop mode sit too), within "
                                             "the joints' limits")
    fault_bits: tuple[str, ...] = setting(("voltage", "overheat", "overload", "overcurrent"),
                                          parse=_fault_bits, doc="servo error bits that FAULT")
    stall_action: str = setting("fault", _one_of("fault", "warn"), doc="what a stall does")
    imu_stale_ticks: int = setting(5, parse=_safety_key(kind=int, ticks=1.0),
                                   doc="ticks without a new IMU sample: the IMU is unhealthy")
    max_tracking_error_rad: float = setting(0.35, parse=_safety_key(_within(0, 1.5, "rad", lo_open=True)),
                                            doc="|target - measured| while torqued ..., (0, 1.5] rad")
    tracking_ticks: int = setting(25, parse=_safety_key(kind=int, ticks=1.0),
                                  doc="... for this many ticks: FAULT (jammed or limp joint)")
    stuck_ticks: int = setting(50, parse=_safety_key(kind=int, ticks=2.0, least=2),
                               doc="a target that swept stuck_sweep_rad over this many ticks (2 to 2 s of ticks) ...")
    stuck_sweep_rad: float = setting(0.2, parse=_safety_key(_within(0, 1.5, "rad", lo_open=True)),
                                     doc="... (the sweep, (0, 1.5] rad) ...")
    stuck_fraction: float = setting(0.25, parse=_safety_key(lambda v: None if 0 < v < 1 else "must be in (0, 1)"),
                                    doc="... while the joint moved less than this share of it: jammed")
    standup_speed_rad_s: float = setting(1.0, parse=_safety_key(_within(0, 10, "rad/s", lo_open=True)),
                                         doc="goal-speed limit during standup, (0, 10] rad/s")
    reset_battery_margin_v: float = setting(0.2, parse=_safety_key(_within(0, 1, "V")),
                                            doc="a reset needs the battery this far above the cutoff, 0..1 V")
    torque_retries: int = setting(3, parse=_safety_key(_within(1, 10), kind=int),
                                  doc="torque on/off rounds before a servo is reported unverified, 1..10")
    watchdog_periods: int = setting(12, parse=_safety_key(kind=int, ticks=1.0, least=2),
                                    doc="no tick for this many control periods (2 to 1 s of them): the watchdog "
                                        "turns torque off and exits 5")
    state_dir: str = setting("", doc='where the latch persists ("": $SPIDERBOT_STATE_DIR, '
                                     'the robot: /var/lib/spiderbot if it exists; the simulator: it if writable; else ~/.local/state/spiderbot)')
    # windows ("k of the last n" in time): a trigger also fires when its condition held this long within
    # the last window, so intermittent faults trip (milliseconds: the same at any rate)
    unresponsive_window_ms: float = setting(1000.0, _WINDOW_MS, doc="a servo silent for ...")
    unresponsive_window_limit_ms: float = setting(300.0, parse=_window_limit("unresponsive_window_ms", 1000.0),
                                                  doc="... this long within that window: FAULT")
    imu_window_ms: float = setting(500.0, _WINDOW_MS, doc="the IMU unhealthy for ...")
    imu_window_limit_ms: float = setting(200.0, parse=_window_limit("imu_window_ms", 500.0),
                                         doc="... this long within that window: FAULT")
    imu_stale_window_ms: float = setting(1000.0, _WINDOW_MS, doc="no new IMU sample for ...")
    imu_stale_window_limit_ms: float = setting(250.0, parse=_window_limit("imu_stale_window_ms", 1000.0),
                                               doc="... this long within that window: FAULT")
    tracking_window_ms: float = setting(2000.0, _WINDOW_MS, doc="a joint over max_tracking_error_rad for ...")
    tracking_window_limit_ms: float = setting(1000.0, parse=_window_limit("tracking_window_ms", 2000.0),
                                              doc="... this long within that window: FAULT")
    reset_settle_ms: float = setting(500.0, _within(0, 5000, "ms", lo_open=True),
                                     doc="a reset needs the IMU and every servo good (after a stall: the ticks on "
                                         "time) this long")

    @property
    def triggers_off(self) -> tuple[str, ...]:
        """What an explicit ``null`` switched off (logged at start-up)."""
        return tuple(f"safety.{k}: null: {why}" for k, why in NULLABLE_SAFETY.items() if getattr(self, k) == TRIGGER_OFF)


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = setting(50.0, _within(1, 1000, "Hz"), doc="the control loop's rate")
    realtime_priority: int = setting(0, _within(0, 99), doc="SCHED_FIFO priority when > 0 (systemd usually "
                                                            "sets it instead)")
    cpu_affinity: tuple[int, ...] = setting((), parse=_cpu_list, doc="CPUs for the loop's process")
    lock_memory: bool = setting(True, doc="mlockall (MCL_ONFAULT)")
    # while the daemon runs, ask the kernel (PM QoS, /dev/cpu_dma_latency) to keep idle CPUs in states
    # they leave within this many us; None: no request. 0 keeps them out of deep idle (power collapse on
    # an A53, a descheduled vCPU on a VM), where a wake-up costs latency and the caches' contents
    cpu_wakeup_latency_us: int | None = setting(0, lambda v: None if 0 <= v <= 1_000_000 else
                                                "0..1000000 us, or null for no request",
                                                kind=int, nullable=True,
                                                doc="PM QoS wake-up latency request; null: no request")


@dataclass(frozen=True)
class TeleopConfig:
    enabled: bool = setting(True, doc="the UDP teleop server")
    bind: str = setting("", doc='"" = loopback, or all interfaces when a key is configured')
    port: int = setting(8830, _within(0, 65535), doc="UDP port")
    key_file: str = setting("", doc="the shared HMAC key (legacy; see keys_file)")
    allow_unauthenticated: bool = setting(False, doc="unsigned datagrams on a non-loopback bind")
    max_packet_bytes: int = setting(512, _positive, doc="longer datagrams are dropped")
    max_rate_hz: float = setting(200.0, _positive, doc="per sender")
    max_senders: int = setting(64, _positive, doc="identities tracked at once (least recently accepted evicted)")
    clock_window_s: float = setting(60.0, _positive, doc="with a key: |seq (sender clock) - robot clock| at most")
    state_dir: str = setting("", doc='replay state; "": $STATE_DIRECTORY, /var/lib/spiderbot or ~/.local/state')
    keys_file: str = setting("", doc="per-operator Ed25519 public keys with roles (a key table; not with key_file)")
    reset_by: str = setting("latcher", _one_of("latcher", "operator"),
                            doc="who clears an e-stop: latcher (the key that latched it, or a supervisor) | operator")
    console_socket: str = setting("", doc='without a key: the console (AF_UNIX, mode 600) that may drive and '
                                  'reset; "": <state_dir>/teleop.sock')


@dataclass(frozen=True)
class FleetConfig:
    """The Zenoh fleet link (``spiderbot_rt.fleet``): off unless configured."""

    enabled: bool = setting(False, doc="the Zenoh fleet link (extra fleet)")
    name: str = setting("", parse=_fleet_name, doc="key chunk under spiderbot/<name>/...; default: robot")
    mode: str = setting("", _one_of("", "peer", "client"),
                        doc='peer (LAN mesh) or client (through a router); "": zenoh_config\'s, else peer')
    listen: tuple[str, ...] = setting((), parse=_endpoints, doc="zenoh endpoints, e.g. tcp/0.0.0.0:7447")
    connect: tuple[str, ...] = setting((), parse=_endpoints, doc="e.g. tcp/192.168.1.10:7447 (the router)")
    multicast_scouting: bool = setting(False, doc="zenoh's UDP multicast discovery")
    zenoh_config: str = setting("", doc="a zenoh JSON5 config file (TLS, access control), applied first")
    status_hz: float = setting(5.0, _within(0, 50, lo_open=True), doc="status publications per second")
    tick_hz: float = setting(10.0, _within(0, 50, "(0: off)"), doc="decimated tick records per second")
    allow_unauthenticated: bool = setting(False, doc="accept fleet commands without teleop keys")


@dataclass(frozen=True)
class LoggingConfig:
    dir: str = setting("logs", doc="MCAP session logs (relative to the config)")
    enabled: bool = setting(True, doc="record a log")
    flush_s: float = setting(1.0, _positive, doc="longest time a record waits in memory")
    rotate_mb: float = setting(512.0, _positive, doc="a new file after this size ...")
    rotate_s: float = setting(3600.0, _positive, doc="... or this time")
    queue_size: int = setting(1024, _positive, doc="records the writer may fall behind before new ones are "
                                                   "dropped and counted")
    servo_health_hz: float = setting(5.0, _positive, doc="servo health records per second")
    writer: str = setting("process", _one_of("process", "thread"),
                          doc="process (encode and write in a child process) or thread (in the daemon)")


@dataclass(frozen=True)
class SimConfig:
    turnaround_us: float = setting(100.0, _non_negative, doc="simulated servo turnaround")
    usb_latency_us: float = setting(500.0, _non_negative, doc="simulated USB latency, each way")
    imu_whoami: int = setting(0x68, doc="WHO_AM_I of the simulated IMU (clones answer others)")
    imu_gyro_noise_dps: float = setting(0.05, _non_negative, doc="gyro noise, deg/s")
    imu_accel_noise_g: float = setting(0.004, _non_negative, doc="accelerometer noise, g")
    imu_gyro_bias_dps: tuple[float, float, float] = setting((0.8, -0.5, 0.3), parse=_vec3(" in deg/s"),
                                                            doc="gyro bias [x, y, z], deg/s")
    imu_accel_bias_g: tuple[float, float, float] = setting((0.0, 0.0, 0.0), parse=_vec3(""),
                                                           doc="accelerometer bias [x, y, z], g")
    imu_accel_scale: tuple[float, float, float] = setting((1.0, 1.0, 1.0), parse=_vec3(""),
                                                          doc="accelerometer scale [x, y, z]")
    battery_v: float = setting(8.2, _positive, doc="the simulated pack's open-circuit voltage")
    battery_internal_ohm: float = setting(0.08, _non_negative, doc="the pack's internal resistance")
    seed: int = setting(1, doc="noise and fault seed")
    world: str = setting("kinematic", _one_of("kinematic", "physics"),
                         doc="kinematic, or physics (MuJoCo: the physics extra)")
    physics_model: str = setting("", doc='MJCF path (relative to the config); "": the packaged model')
    physics_joint_map: dict = setting(factory=dict, parse=_joint_map,
                                      doc="config joint -> MJCF joint (default: same name)")
    physics_imu_site: str = setting("imu", doc="the MJCF site the simulated MPU-6050 is mounted at")
    spring: bool = setting(True, doc="physics: the 4-bar's spring (false: the unsprung robot)")
    payload_kg: float = setting(0.0, _non_negative, doc="physics: a payload on the body, kg")
    terrain: str = setting("flat", parse=_terrain, doc="physics: flat | slope:DEG | rough[:AMP_M] | step:HEIGHT_M")
    randomize: bool = setting(False, doc="physics: one seeded draw of the paper's domain randomization")
    randomization: dict = setting(factory=dict, parse=_randomization,
                                  doc="physics: {key: [lo, hi]} over the paper's DR table (sim/physics/randomize.py)")
    profile: str = setting("default", _one_of("default", "worst"),
                           doc="default, or worst (real-hardware timing and quirks, sim/world.py)")


@dataclass(frozen=True)
class Config:
    path: str
    buses: dict[str, BusConfig]
    joints: dict[str, JointConfig]
    imu: ImuConfig
    policy: PolicyConfig
    safety: SafetyConfig
    control: ControlConfig
    teleop: TeleopConfig
    logging: LoggingConfig
    sim: SimConfig
    calibration_file: str = ""
    fleet: FleetConfig = FleetConfig()
    robot: str = "spiderbot"        # this robot's name: teleop datagrams are addressed to it ("to")

    def joints_on(self, bus: str) -> list[JointConfig]:
        return [j for j in self.joints.values() if j.bus == bus]

    def resolve(self, p: str) -> str:
        """Paths in the config are relative to the config file; for the config packaged with
        spiderbot_rt (no --config given) relative to the user's state directory, never into the
        installed package."""
        if not p or os.path.isabs(p) or p.startswith("builtin:"):
            return p
        here = os.path.dirname(os.path.realpath(self.path))
        if os.path.realpath(os.path.abspath(self.path)) == os.path.realpath(PACKAGED_CONFIG) and \
                os.path.basename(os.path.dirname(os.path.abspath(self.path))) == "data":
            here = os.path.join(os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state"),
                                "spiderbot", "config")
        return os.path.normpath(os.path.join(here, p))

    def with_ports(self, ports: dict[str, str]) -> "Config":
        buses = {n: dataclasses.replace(b, port=ports.get(n, b.port)) for n, b in self.buses.items()}
        return dataclasses.replace(self, buses=buses)


# section name -> class, in the file's order: the one list the reader, the reference and its test share
SECTIONS = {"imu": ImuConfig, "policy": PolicyConfig, "safety": SafetyConfig, "control": ControlConfig,
            "teleop": TeleopConfig, "fleet": FleetConfig, "logging": LoggingConfig, "sim": SimConfig}
TOP_LEVEL_KEYS = {
    "robot": "this robot's name (teleop datagrams are addressed to it): 1-64 of A-Z a-z 0-9 _ -",
    "buses": "{name: bus}, at least one",
    "joints": "{name: joint}, 12 actuated joints",
    "calibration_file": "zeros, directions and limits written by calibration, applied over the joints",
}


def load_config(path: str, text: str | None = None) -> Config:
    root = Section(load_yaml(path, text), "", path)
    robot = root.get("robot", str, "spiderbot", _name_chunk)
    buses = _buses(root.section("buses", required=True))
    joints = _joints(root.section("joints", required=True), buses)
    context = {"joints": joints, "robot": robot}
    sections = {}
    for name in sorted(SECTIONS, key=lambda n: n != "control"):   # control first: the safety keys' tick
        sections[name] = read_section(root.section(name), SECTIONS[name], context)   # bounds follow its rate
        if name == "control":
            context["rate_hz"] = sections[name].rate_hz
    config = Config(path=path, buses=buses, joints=joints, calibration_file=root.get("calibration_file", str, ""),
                    robot=robot, **sections)
    root.finish()
    return config


def _buses(s: Section) -> dict[str, BusConfig]:
    if not s.node:
        raise s.error(None, "at least one bus is required")
    return {name: read_section(s.section(name), BusConfig, name=name) for name in s.node}


def _joints(s: Section, buses: dict[str, BusConfig]) -> dict[str, JointConfig]:
    out: dict[str, JointConfig] = {}
    seen: dict[tuple[str, int], str] = {}
    for name in s.node:
        j = s.section(name)
        bus = j.get("bus", str, check=lambda v: None if v in buses else
                    f"no bus {v!r} (buses: {', '.join(buses)})")
        sid = j.get("id", int, check=lambda v: None if 0 <= v <= MAX_ID else f"must be 0..{MAX_ID}")
        if (bus, sid) in seen:
            raise j.error("id", f"ID {sid} is already used by {seen[(bus, sid)]} on bus {bus}")
        seen[(bus, sid)] = name
        model_name = j.get("model", str)
        try:
            model = model_by_name(model_name)
        except KeyError as e:
            raise j.error("model", str(e.args[0])) from None
        direction = j.get("direction", int, 1, _one_of(1, -1))
        zero = j.get("zero", int, model.center,
                     lambda v: None if 0 <= v <= model.position_max else f"must be 0..{model.position_max}")
        lim = j.get("limits", list)
        if len(lim) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in lim):
            raise j.error("limits", "expected [min, max] in radians")
        lo, hi = float(lim[0]), float(lim[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise j.error("limits", f"need finite min < max, got [{lo}, {hi}]")
        cpr = j.get("counts_per_rad", float, model.counts_per_rad, _positive)
        span = model.position_max / cpr
        for v in (lo, hi):
            c = zero + direction * v * cpr
            if not 0 <= c <= model.position_max:
                raise j.error("limits", f"{v} rad is outside the servo's range from zero {zero} "
                                        f"({model.name} spans {span:.2f} rad)")
        out[name] = JointConfig(name, bus, sid, model, direction, zero, (lo, hi), cpr)
        j.finish()
    if not out:
        raise s.error(None, "no joints configured")
    return out


def reference() -> list[tuple[str, str, str]]:
    """Every key of the robot description as (dotted key, default, doc): what the README's configuration
    reference lists (``tests/test_config.py`` compares the two)."""
    rows = [(k, "", doc) for k, doc in TOP_LEVEL_KEYS.items()]
    for f in settings_of(BusConfig):
        rows.append((f"buses.<name>.{f.name}", _shown(f), f.metadata["doc"]))
    for k, doc in JOINT_KEYS.items():
        rows.append((f"joints.<name>.{k}", "", doc))
    for section, cls in SECTIONS.items():
        for f in settings_of(cls):
            rows.append((f"{section}.{f.name}", _shown(f), f.metadata["doc"]))
    return rows


def _shown(f) -> str:
    from ..yamlsrc import field_default
    d = field_default(f)
    if f.metadata.get("required"):
        return "(required)"
    if isinstance(d, bool):
        return "true" if d else "false"
    if d is None:
        return "null"
    if isinstance(d, str):
        return f'"{d}"'
    if isinstance(d, tuple):
        return "[" + ", ".join(_shown_value(x) for x in d) + "]"
    if isinstance(d, dict):
        return "{}"
    return _shown_value(d)


def _shown_value(v) -> str:
    if isinstance(v, tuple):
        return "[" + ", ".join(_shown_value(x) for x in v) + "]"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)


PACKAGED_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "spiderbot.yaml")


def default_config_path() -> str:
    """$SPIDERBOT_CONFIG, /etc/spiderbot/spiderbot.yaml, or the config shipped with the package (a copy
    of config/spiderbot.yaml)."""
    env = os.environ.get("SPIDERBOT_CONFIG")
    if env:
        return env
    for candidate in ("/etc/spiderbot/spiderbot.yaml",):
        if os.path.exists(candidate):
            return candidate
    return PACKAGED_CONFIG
