"""The mjlab policy contract as written into the ONNX ``metadata_props`` (mjlab 1.0 to 1.6), and its
verification against the robot description.

Every value is a string. Lists are CSV (``,``), per-dimension values inside one term joined with ``;``
(1.5.1+), numbers formatted ``{:.3f}``; ``action_scale`` is a bare float when it was a scalar. Exports
from git between PR #903 and 1.5.1 wrote ``observation_term_clip`` as Python list text ``[-inf, inf]``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

KNOWN_TERMS = ("base_lin_vel", "base_ang_vel", "projected_gravity", "joint_pos", "joint_vel", "actions",
               "command")
COMMAND_DIMS = {"twist": 3, "base_velocity": 3}


from ..errors import SpiderbotError


class ContractError(SpiderbotError, ValueError):
    """The policy and the robot disagree; the message says exactly what differs."""


@dataclass
class ObsTerm:
    name: str
    dim: int
    scale: np.ndarray          # per-dim
    clip: tuple[float, float]  # (-inf, inf) when none
    history: int = 1           # frames (mjlab history_length 0 means 1 frame)

    @property
    def size(self) -> int:
        return self.dim * self.history


@dataclass
class PolicyContract:
    joint_names: list[str]            # all non-free joints, natural order (actuated and passive)
    default_joint_pos: np.ndarray     # for joint_names
    action_joint_names: list[str]     # actuated joints, action order
    action_scale: np.ndarray          # per action
    terms: list[ObsTerm]
    command_names: list[str] = field(default_factory=lambda: ["twist"])
    stiffness: np.ndarray | None = None
    damping: np.ndarray | None = None
    variant: str = ""
    run_path: str = ""

    @property
    def obs_dim(self) -> int:
        return sum(t.size for t in self.terms)

    @property
    def act_dim(self) -> int:
        return len(self.action_joint_names)

    def offsets(self) -> dict[str, tuple[int, int]]:
        out, i = {}, 0
        for t in self.terms:
            out[t.name] = (i, i + t.size)
            i += t.size
        return out

    def default_for(self, names: list[str]) -> np.ndarray:
        idx = {n: i for i, n in enumerate(self.joint_names)}
        return np.array([self.default_joint_pos[idx[n]] for n in names])

    def describe(self) -> str:
        lines = [f"variant: {self.variant}", f"run_path: {self.run_path or '-'}",
                 f"observation: {self.obs_dim} floats", f"action: {self.act_dim} joints"]
        for name, (a, b) in self.offsets().items():
            t = next(t for t in self.terms if t.name == name)
            scale = "1" if np.all(t.scale == 1) else ",".join(f"{s:g}" for s in t.scale)
            clip = "none" if not np.isfinite(t.clip).any() else f"[{t.clip[0]:g}, {t.clip[1]:g}]"
            lines.append(f"  [{a:3d}:{b:3d}] {name:18s} dim {t.dim:2d} x{t.history} scale {scale} clip {clip}")
        lines.append("joints (default pos, rad):")
        for n, q in zip(self.joint_names, self.default_joint_pos):
            act = self.action_joint_names.index(n) if n in self.action_joint_names else None
            extra = f"action {act}, scale {self.action_scale[act]:g}" if act is not None else "passive"
            lines.append(f"  {n:12s} {q:+.3f}  {extra}")
        return "\n".join(lines)


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",")] if value.strip() else []


def _floats(items: list[str], key: str) -> list[float]:
    try:
        return [float(x) for x in items]
    except ValueError as e:
        raise ContractError(f"metadata {key}: not a number list ({e})") from None


def _term_dims(name: str, n_joints: int, act_dim: int, command_names: list[str]) -> int:
    if name in ("base_lin_vel", "base_ang_vel", "projected_gravity"):
        return 3
    if name in ("joint_pos", "joint_vel"):
        return n_joints
    if name == "actions":
        return act_dim
    if name == "command":
        return sum(COMMAND_DIMS.get(c, 3) for c in command_names) or 3
    raise ContractError(f"observation term {name!r} is not supported (supported: {', '.join(KNOWN_TERMS)})")


def parse_metadata(meta: dict[str, str], obs_dim: int, act_dim: int, actuated: set[str]) -> PolicyContract:
    """Build the contract from mjlab metadata. ``actuated`` are the configured (servo) joint names."""
    required = ("joint_names", "default_joint_pos", "action_scale", "observation_names")
    missing = [k for k in required if k not in meta]
    if missing:
        raise ContractError(f"ONNX metadata lacks {', '.join(missing)}: not an mjlab export, or one whose "
                            "metadata step failed; give the contract in the config (policy.contract)")
    joint_names = _csv(meta["joint_names"])
    default = np.array(_floats(_csv(meta["default_joint_pos"]), "default_joint_pos"))
    if len(default) != len(joint_names):
        raise ContractError(f"metadata default_joint_pos has {len(default)} values for "
                            f"{len(joint_names)} joint_names")
    action_joints = [n for n in joint_names if n in actuated]
    if len(action_joints) != act_dim:
        passive = [n for n in joint_names if n not in actuated]
        raise ContractError(f"the policy outputs {act_dim} actions but {len(action_joints)} of its joints are "
                            f"configured servos (not configured: {', '.join(passive) or 'none'})")
    scale_items = _floats(_csv(meta["action_scale"]), "action_scale")
    if len(scale_items) == 1:
        action_scale = np.full(act_dim, scale_items[0])
    elif len(scale_items) == act_dim:
        action_scale = np.array(scale_items)
    else:
        raise ContractError(f"metadata action_scale has {len(scale_items)} values for {act_dim} actions")
    command_names = _csv(meta.get("command_names", "twist")) or ["twist"]
    names = _csv(meta["observation_names"])
    n = len(names)
    scales = _per_term(meta.get("observation_terms_scale"), n, "observation_terms_scale")
    hist = _per_term(meta.get("observation_terms_history_length"), n, "observation_terms_history_length")
    clip_raw = meta.get("observation_terms_clip")
    variant = "mjlab >= 1.5.1 (observation_terms_*)" if "observation_terms_scale" in meta else "mjlab 1.0-1.5.0"
    if clip_raw is None and "observation_term_clip" in meta:
        clip_raw = meta["observation_term_clip"]
        variant = "mjlab git between PR #903 and 1.5.1 (observation_term_clip)"
    clips = _parse_clips(clip_raw, n)
    terms = []
    for i, name in enumerate(names):
        dim = _term_dims(name, len(joint_names), act_dim, command_names)
        s = scales[i] if scales else [1.0]
        if len(s) not in (1, dim):
            raise ContractError(f"observation term {name}: {len(s)} scale values for {dim} dims")
        h = int(round(hist[i][0])) if hist else 0
        terms.append(ObsTerm(name, dim, np.resize(np.array(s, dtype=np.float32), dim), clips[i], max(1, h)))
    c = PolicyContract(joint_names, default, action_joints, action_scale, terms, command_names,
                       _opt_floats(meta.get("joint_stiffness")), _opt_floats(meta.get("joint_damping")),
                       variant, meta.get("run_path", ""))
    if c.obs_dim != obs_dim:
        raise ContractError(f"observation terms add up to {c.obs_dim} floats "
                            f"({' + '.join(f'{t.name} {t.size}' for t in terms)}) but the graph input is {obs_dim}")
    return c


def _opt_floats(v: str | None):
    return np.array(_floats(_csv(v), "gains")) if v else None


def _per_term(value: str | None, n: int, key: str) -> list[list[float]] | None:
    if value is None:
        return None
    items = _csv(value)
    if len(items) != n:
        raise ContractError(f"metadata {key} has {len(items)} entries for {n} observation terms")
    return [_floats(item.split(";"), key) for item in items]


def _parse_clips(value: str | None, n: int) -> list[tuple[float, float]]:
    none = (-math.inf, math.inf)
    if value is None:
        return [none] * n
    if "[" in value:  # Python list text, one [min, max] per term
        groups = re.findall(r"\[([^\]]*)\]", value)
        pairs = [g.split(",") for g in groups]
    else:
        pairs = [item.split(";") for item in _csv(value)]
    if len(pairs) != n:
        raise ContractError(f"metadata observation clip has {len(pairs)} entries for {n} terms")
    out = []
    for p in pairs:
        if len(p) != 2:
            raise ContractError(f"observation clip entry {p!r}: expected min;max")
        lo, hi = (float(x.strip().replace("None", "inf")) for x in p)
        out.append((lo, hi))
    return out


def contract_from_config(spec: dict, obs_dim: int, act_dim: int, actuated: set[str]) -> PolicyContract:
    """An explicit contract in the config, for an ONNX file without metadata. Same keys as mjlab's,
    but as YAML lists: joint_names, default_joint_pos, action_scale, observation_names, and optional
    observation_terms_scale / _history_length / _clip (per term)."""
    def csv(v):
        if isinstance(v, (list, tuple)):
            return ",".join(";".join(str(x) for x in e) if isinstance(e, (list, tuple)) else str(e) for e in v)
        return str(v)
    meta = {k: csv(v) for k, v in spec.items()}
    c = parse_metadata(meta, obs_dim, act_dim, actuated)
    c.variant = "explicit contract from the config"
    return c


def verify_against_config(c: PolicyContract, config) -> None:
    """Refuse to start on any mismatch between policy and robot; say exactly what differs."""
    problems = []
    configured = list(config.joints)
    passive_cfg = {p.name: p for p in config.policy.passive_joints}
    for n in c.joint_names:
        if n not in config.joints and n not in passive_cfg:
            problems.append(f"policy joint {n!r} is neither a configured joint nor a declared passive joint "
                            "(policy.passive_joints)")
    for n in configured:
        if n not in c.joint_names:
            problems.append(f"configured joint {n!r} is not in the policy's joint_names")
    for n in passive_cfg:
        if n not in c.joint_names:
            problems.append(f"passive joint {n!r} is declared in the config but not in the policy")
    names = [t.name for t in c.terms]
    if "base_lin_vel" in names and config.policy.base_lin_vel_substitute != "zero":
        problems.append("the policy observes base_lin_vel, which this robot cannot measure; set "
                        "policy.base_lin_vel_substitute: zero to feed zeros explicitly")
    for n, q in zip(c.joint_names, c.default_joint_pos):
        j = config.joints.get(n)
        if j and not j.limits[0] <= q <= j.limits[1]:
            problems.append(f"default pose of {n} ({q:+.3f} rad) is outside its limits {list(j.limits)}")
    if problems:
        raise ContractError("policy does not match the robot:\n  - " + "\n  - ".join(problems))
