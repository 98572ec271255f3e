"""Each fault of a session log as a person asks about it: when (tick, seconds), which joint (or bus),
which value against which threshold, and the cause as the daemon said it.

A fault is a ``/state`` record of a latching transition: into FAULT or ESTOP, or a cause latched without
a state change (a second fault while latched, one during the shutdown). The daemon writes its causes as
sentences (``control/loop.py``, ``control/faults.py``); ``parse_cause`` reads the joint, the value and
the threshold back out of them, with the thresholds' config keys from the config the run logged. Where a
``/state`` record carries a structured ``cause`` (``{"kind", "joint", "value", "threshold", ...}``) its
fields are taken as they are and the sentence only fills what they leave out.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

LATCHED = ("FAULT", "ESTOP")


@dataclass
class FaultEvent:
    tick: int
    t_s: float | None      # seconds since the first tick (None: the tick has no /timing record)
    state: str             # the state it latched into (FAULT, ESTOP; SHUTDOWN for a fault while stopping)
    kind: str              # tilt, imu, imu_stale, bus, silent, bits, torque, battery, overruns, stall,
    #                        tracking, jam, policy, estop, startup, earlier_run, other
    joint: str | None
    bus: str | None
    value: str | None      # what was measured, with its unit
    threshold: str | None  # what it was held against, with its unit and the config key
    reason: str            # the daemon's sentence

    def as_dict(self) -> dict:
        return asdict(self)


def _key(safety: dict, name: str, unit: str = "") -> str:
    v = safety.get(name)
    if v is None:
        return f"safety.{name}"
    return f"{v:g}{' ' + unit if unit else ''} (safety.{name})" if isinstance(v, (int, float)) \
        else f"{v} (safety.{name})"


_F = r"([-+]?[0-9]*\.?[0-9]+)"
# (pattern, kind, value, threshold); value and threshold are functions of the match and the run's safety config
_PATTERNS = [
    (rf"servo (?P<joint>\w+) tracking error {_F} rad > {_F} for (\d+) ticks", "tracking",
     lambda m, s: f"{m.group(2)} rad", lambda m, s: f"{m.group(3)} rad for {m.group(4)} ticks "
                                                    "(safety.max_tracking_error_rad, tracking_ticks)"),
    (rf"servo (?P<joint>\w+) tracking error over {_F} rad for (\d+) ms of the last {_F} ms", "tracking",
     lambda m, s: f"over {m.group(2)} rad for {m.group(3)} ms", lambda m, s: f"{m.group(2)} rad, within "
                                                                             f"{m.group(4)} ms"),
    (rf"servo (?P<joint>\w+) does not follow its target: moved {_F} rad while the target swept {_F} rad "
     rf"over (\d+) ticks", "jam",
     lambda m, s: f"moved {m.group(2)} rad of a {m.group(3)} rad sweep",
     lambda m, s: (f"{float(s['stuck_fraction']) * float(m.group(3)):.2f} rad "
                   f"({s['stuck_fraction']:g} of the sweep, safety.stuck_fraction)")
     if isinstance(s.get("stuck_fraction"), (int, float)) else "safety.stuck_fraction of the sweep"),
    (r"servo (?P<joint>\w+) unresponsive for (\d+) ms of the last ([0-9.]+) ms", "silent",
     lambda m, s: f"silent {m.group(2)} ms of {m.group(3)} ms", lambda m, s: "the window (safety)"),
    (r"servo (?P<joint>\w+) unresponsive for (\d+) ticks", "silent",
     lambda m, s: f"silent {m.group(2)} ticks", lambda m, s: _key(s, "unresponsive_ticks", "ticks")),
    (r"servo (?P<joint>\w+) reports (.+)", "bits",
     lambda m, s: f"error bits {m.group(2)}",
     lambda m, s: "any of " + ", ".join(s["fault_bits"]) + " (safety.fault_bits)"
     if isinstance(s.get("fault_bits"), list) else "safety.fault_bits"),
    (r"servo (?P<joint>\w+) lost torque", "torque",
     lambda m, s: "torque off (read back)", lambda m, s: "torque on while it should hold"),
    (r"bus (?P<bus>\w+): port failed for (\d+) ticks", "bus",
     lambda m, s: f"port failed {m.group(2)} ticks", lambda m, s: _key(s, "unresponsive_ticks", "ticks")),
    (rf"tilt {_F} deg > {_F}(?: for (\d+) ticks)?", "tilt", lambda m, s: f"{m.group(1)} deg",
     lambda m, s: f"{m.group(2)} deg" + (f" for {m.group(3)} ticks" if m.group(3) else "")
     + " (safety.max_tilt_deg" + (", tilt_ticks)" if m.group(3) else ")")),
    (rf"battery {_F} V below {_F} V(?: for (\d+) ticks)?", "battery", lambda m, s: f"{m.group(1)} V",
     lambda m, s: f"{m.group(2)} V" + (f" for {m.group(3)} ticks" if m.group(3) else "")
     + " (safety.battery_cutoff_v" + (", battery_ticks)" if m.group(3) else ")")),
    (r"(\d+) consecutive overruns", "overruns", lambda m, s: f"{m.group(1)} late ticks in a row",
     lambda m, s: _key(s, "overrun_limit", "ticks")),
    (r"stall of (\d+) ms at tick \d+: (\d+) deadlines missed", "stall",
     lambda m, s: f"{m.group(1)} ms, {m.group(2)} deadlines missed",
     lambda m, s: _key(s, "overrun_limit", "deadlines")),
    (r"(\d+) deadlines missed within the last second", "stall",
     lambda m, s: f"{m.group(1)} deadlines missed in 1 s",
     lambda m, s: f"{2 * s['overrun_limit']} (2 x safety.overrun_limit)"
     if isinstance(s.get("overrun_limit"), int) else "2 x safety.overrun_limit"),
    (r"non-finite policy output at action index (\[[^\]]*\])", "policy",
     lambda m, s: f"non-finite at action index {m.group(1)}", lambda m, s: "finite"),
    (rf"policy output {_F} exceeds \|action\| <= {_F}", "policy", lambda m, s: f"|action| {m.group(1)}",
     lambda m, s: f"{m.group(2)} (safety.max_abs_action)"),
    (r"IMU stale: no new sample for (\d+) ticks", "imu_stale", lambda m, s: f"no new sample {m.group(1)} ticks",
     lambda m, s: _key(s, "imu_stale_ticks", "ticks")),
    (r"IMU stale for (\d+) ms of the last ([0-9.]+) ms", "imu_stale",
     lambda m, s: f"stale {m.group(1)} ms of {m.group(2)} ms", lambda m, s: "the window (safety)"),
    (r"IMU unhealthy: (.+)", "imu", lambda m, s: m.group(1), lambda m, s: "healthy"),
    (r"IMU unhealthy for (\d+) ms of the last ([0-9.]+) ms", "imu",
     lambda m, s: f"unhealthy {m.group(1)} ms of {m.group(2)} ms", lambda m, s: "the window (safety)"),
    (r"IMU calibration failed: (.+)", "imu", lambda m, s: m.group(1), lambda m, s: "a still, fresh IMU"),
    (r"e-stop from (\S+)", "estop", lambda m, s: f"e-stop from {m.group(1)}", lambda m, s: None),
    (r"torque on failed: (.+)", "torque", lambda m, s: m.group(1), lambda m, s: "every servo torqued"),
    (r"internal error", "other", lambda m, s: None, lambda m, s: None),
]
_COMPILED = [(re.compile(p), kind, value, threshold) for p, kind, value, threshold in _PATTERNS]


def parse_cause(reason: str, safety: dict | None = None) -> dict:
    """``{kind, joint, bus, value, threshold}`` from a cause sentence; ``kind`` is ``other`` and the rest
    None where no pattern knows it. ``safety``: the run's ``safety`` config section (thresholds' values)."""
    s = safety or {}
    out = {"kind": "other", "joint": None, "bus": None, "value": None, "threshold": None}
    text = reason or ""
    # a start that found the robot latched names the earlier run's first cause (control.persist.restart_reason;
    # the older wording too); a start-up check lists what it found
    m = re.match(r"latched (?:by|from) an earlier run(?: \([^)]*\))?: (.*)", text)
    if m:
        inner_text = re.split(r" \(send a reset| \(\+\d+ more|\. To clear it", m.group(1))[0]
        inner = parse_cause(inner_text, s)
        return {**inner, "kind": "earlier_run" if inner["kind"] == "other" else inner["kind"]}
    if text.startswith("start-up check: "):
        inner = parse_cause(text[len("start-up check: "):], s)
        return {**inner, "kind": "startup" if inner["kind"] == "other" else inner["kind"]}
    for pattern, kind, value, threshold in _COMPILED:
        m = pattern.search(text)
        if m:
            groups = m.groupdict()
            return {"kind": kind, "joint": groups.get("joint"), "bus": groups.get("bus"),
                    "value": value(m, s), "threshold": threshold(m, s)}
    return out


def is_latching(msg: dict) -> bool:
    """A ``/state`` record that latched a cause: into FAULT or ESTOP, or a cause latched in place."""
    return bool(msg.get("reason")) and (msg.get("to") in LATCHED or msg.get("from") == msg.get("to"))


def event(msg: dict, t_s: float | None, safety: dict | None = None) -> FaultEvent:
    parsed = parse_cause(msg.get("reason", ""), safety)
    given = msg.get("cause")
    if isinstance(given, dict):  # a structured cause in the log wins where it says something
        parsed.update({k: given[k] for k in ("kind", "joint", "bus", "value", "threshold")
                       if given.get(k) is not None})
        for k in ("value", "threshold"):
            if parsed[k] is not None and not isinstance(parsed[k], str):
                unit = given.get("unit")
                parsed[k] = f"{parsed[k]:g}{' ' + unit if unit else ''}" if isinstance(parsed[k], (int, float)) \
                    else str(parsed[k])
    if parsed["kind"] == "other" and msg.get("to") == "ESTOP":
        parsed["kind"] = "estop"
    return FaultEvent(tick=int(msg.get("tick", 0)), t_s=t_s, state=str(msg.get("to")), reason=msg.get("reason", ""),
                      **parsed)


def safety_config(meta: dict) -> dict:
    """The ``safety`` section of the config a log carries (empty if it carries none)."""
    import yaml
    # libyaml's parser where the wheel has it (same result, a fraction of the CPU: plots and info parse it)
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        logged = yaml.load(meta.get("config", {}).get("yaml", ""), Loader=loader) or {}
    except yaml.YAMLError:
        return {}
    s = logged.get("safety", {}) if isinstance(logged, dict) else {}
    return s if isinstance(s, dict) else {}
