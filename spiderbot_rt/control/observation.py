"""Builds the policy's observation vector exactly as mjlab's ObservationManager did in training:
per term compute -> clip -> scale -> history (term-major, oldest first, backfilled at reset), and turns its
raw action into joint targets: raw clip, target = default + scale * raw, per-joint target clip.

Joint terms are in the policy's joint order, relative to its default pose. Passive joints (the 4-bar
tibia) are filled in from the actuated joints through the linear couplings the config declares.
"""

from __future__ import annotations

import numpy as np

from .contract import PolicyContract


class ObservationBuilder:
    def __init__(self, contract: PolicyContract, config):
        self.c = contract
        cfg_names = list(config.joints)
        cfg_index = {n: i for i, n in enumerate(cfg_names)}
        passive = {p.name: p for p in config.policy.passive_joints}
        n_pol = len(contract.joint_names)
        # policy joint values = P @ config joint values + offset (identity rows for actuated joints)
        self.P = np.zeros((n_pol, len(cfg_names)))
        self.offset = np.zeros(n_pol)
        for r, name in enumerate(contract.joint_names):
            if name in cfg_index:
                self.P[r, cfg_index[name]] = 1.0
            else:
                p = passive[name]
                for jn, k in p.coupling.items():
                    self.P[r, cfg_index[jn]] = k
                self.offset[r] = p.offset
        self.default = contract.default_joint_pos.astype(float)
        self.action_to_config = np.array([cfg_index[n] for n in contract.action_joint_names])
        self.action_default = contract.default_for(contract.action_joint_names)
        self.raw_clip = contract.raw_clip
        tc = contract.target_clip
        self.target_lo = None if tc is None else tc[:, 0].astype(float)
        self.target_hi = None if tc is None else tc[:, 1].astype(float)
        self.observe_processed = contract.actions_observed == "processed"
        self.out = np.zeros(contract.obs_dim, dtype=np.float32)
        self._hist = {t.name: np.zeros((t.history, t.dim), dtype=np.float32) for t in contract.terms}
        self._slices = contract.offsets()
        self._fresh = True
        self.lin_vel_substitute = np.zeros(3)

    def reset(self) -> None:
        """Next build backfills every history with its first frame (mjlab's circular buffer)."""
        self._fresh = True

    def raw_terms(self, ang_vel, gravity, q_cfg, qd_cfg, last_action, command) -> dict[str, np.ndarray]:
        return {
            "base_lin_vel": self.lin_vel_substitute,
            "base_ang_vel": ang_vel,
            "projected_gravity": gravity,
            "joint_pos": self.P @ q_cfg + self.offset - self.default,
            "joint_vel": self.P @ qd_cfg,
            "actions": last_action,
            "command": command,
        }

    def build(self, ang_vel, gravity, q_cfg, qd_cfg, last_action, command) -> np.ndarray:
        raw = self.raw_terms(ang_vel, gravity, q_cfg, qd_cfg, last_action, command)
        for t in self.c.terms:
            v = np.asarray(raw[t.name], dtype=np.float32)
            lo, hi = t.clip[0], t.clip[1]
            if lo != -np.inf or hi != np.inf:   # an infinite clip is the identity (NaN stays NaN either way)
                v = np.minimum(np.maximum(v, lo), hi)   # np.clip's definition, without its Python frames
            v = v * t.scale
            h = self._hist[t.name]
            if self._fresh:
                h[:] = v
            else:
                h[:-1] = h[1:]
                h[-1] = v
            a, b = self._slices[t.name]
            self.out[a:b] = h.reshape(-1)
        self._fresh = False
        return self.out

    def clipped(self, action: np.ndarray) -> np.ndarray:
        """The raw action after the contract's raw clip (sim2sim: +-3; none when not declared)."""
        a = np.asarray(action, dtype=np.float32)
        return np.clip(a, -self.raw_clip, self.raw_clip) if self.raw_clip else a

    def processed(self, action: np.ndarray) -> np.ndarray:
        """Joint targets of the action joints (action order): default + scale * clipped raw, then the
        per-joint target clip (mjlab's JointPositionActionCfg.clip applies to this processed target)."""
        t = self.action_default + self.c.action_scale * self.clipped(action).astype(float)
        if self.target_lo is not None:
            t = np.clip(t, self.target_lo, self.target_hi)
        return t

    def action_observation(self, action: np.ndarray) -> np.ndarray:
        """What the next tick's ``actions`` term sees: the clipped raw action (mjlab, sim2sim), or the
        processed offset from the default pose (the authors' hardware deploy script feeds that back)."""
        if self.observe_processed:
            return (self.processed(action) - self.action_default).astype(np.float32)
        return self.clipped(action)

    def targets(self, action: np.ndarray, base: np.ndarray) -> np.ndarray:
        """Joint targets in config order: the processed action for the actuated joints, ``base`` elsewhere."""
        out = base.copy()
        out[self.action_to_config] = self.processed(action)
        return out
