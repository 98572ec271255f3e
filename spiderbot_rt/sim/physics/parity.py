"""Sim2sim parity: the observation the runtime built through bytes and registers, compared with the one
computed directly from the physics state the way mjlab computes it.

Reference terms (mjlab velocity task): ``base_ang_vel`` = the IMU site's angular velocity (site frame)
at the simulated MPU-6050's sampling, the one of its last few (within ~one tick) closest to what the
runtime reports (the runtime does not know which FIFO frame is whose time; a wrong sign or axis stays
far from all of them); ``projected_gravity`` = R_base^T (0, 0, -1) from the base
body's orientation; ``joint_pos`` = q - default_joint_pos and ``joint_vel`` = qdot, with q/qdot the joint
state each servo's firmware saw when it answered (so bus timing skew is not counted as error; a passive
joint of the contract is read from the model by name); ``actions`` = the previous raw action;
``command`` = the command used. Differences per term are what quantisation (encoder counts, 1 count/s
speed, gyro LSB), the IMU's noise and residual bias, and the attitude filter explain; ``BOUNDS`` states
them. A sign, zero, order or scale error shows as a difference of the size of the signal itself.
"""

from __future__ import annotations

import math

import numpy as np

# per-term bound on |runtime - reference| per element (see the module docstring for what each covers)
BOUNDS = {
    "base_ang_vel": 0.01,        # rad/s: noise 0.05 dps (4 sigma 0.0035 rad/s), LSB 1/65.5 dps, bias residual
    "projected_gravity": 0.08,   # ~4.5 deg: the complementary filter's lag and accelerometer disturbance in a gait
    "joint_pos": 0.0025,         # rad: half an SC15 count is 0.0018 rad (ST3215: 0.0008)
    "joint_vel": 0.0025,         # rad/s: the speed register is whole counts/s; half a count/s on the SC15 is 0.0018
    "actions": 1e-6,
    "command": 1e-6,
    "base_lin_vel": math.inf,    # not observable on the robot (the runtime substitutes); not compared
}


class ParityCheck:
    def __init__(self, world, contract, config):
        import mujoco
        self.world = world
        self.contract = contract
        self.slices = contract.offsets()
        names = list(config.joints)
        self._cfg_index = {n: i for i, n in enumerate(names)}
        self._extra_qadr = {}
        m = world.model
        for n in contract.joint_names:
            if n not in self._cfg_index:
                mj_name = dict(config.sim.physics_joint_map).get(n, n)
                jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, mj_name)
                if jid >= 0:
                    self._extra_qadr[n] = (int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid]))
        self.default = contract.default_joint_pos.astype(float)
        self.max_diff: dict[str, float] = {t.name: 0.0 for t in contract.terms}
        self.sum_sq: dict[str, float] = {t.name: 0.0 for t in contract.terms}
        self.count = 0
        self._prev_action = None
        self._fed = False

    def feed(self, record) -> dict[str, float] | None:
        """Compare one ``TickRecord`` (an ``on_tick`` for ``loop.run_for``): its observation with the
        reference, the previous action being the previous record's (zeros after a tick the policy did
        not run: the loop resets it). Ticks without an observation, and the first one fed (whose
        previous action is unknown), are not compared."""
        prev, fed = self._prev_action, self._fed
        self._prev_action, self._fed = record.action, True
        if record.observation is None or not fed:
            return None
        last = prev if prev is not None else np.zeros(self.contract.act_dim)
        return self.compare(record.observation, last, record.command_vector)

    def reference(self, last_action, command) -> dict[str, np.ndarray]:
        w = self.world
        d = w.data
        q = np.zeros(len(self.contract.joint_names))
        qd = np.zeros_like(q)
        drives = [dr for _, dr in w._drives]
        for k, n in enumerate(self.contract.joint_names):
            if n in self._cfg_index:
                q[k], qd[k] = drives[self._cfg_index[n]].sampled
            elif n in self._extra_qadr:
                qa, da = self._extra_qadr[n]
                q[k], qd[k] = d.qpos[qa], d.qvel[da]
        _, quat = w.base_pose()
        r = np.zeros(9)
        import mujoco
        mujoco.mju_quat2Mat(r, quat)
        gravity = r.reshape(3, 3).T @ np.array([0.0, 0.0, -1.0])
        return {"base_lin_vel": np.zeros(3), "base_ang_vel": w.imu_sampled[-1][1], "projected_gravity": gravity,
                "joint_pos": q - self.default, "joint_vel": qd,
                "actions": np.asarray(last_action, float), "command": np.asarray(command, float)}

    def compare(self, observation, last_action, command) -> dict[str, float]:
        """Per term: the largest |runtime - reference| element of this tick (the latest history frame)."""
        ref = self.reference(last_action, command)
        out = {}
        for t in self.contract.terms:
            a, b = self.slices[t.name]
            got = np.asarray(observation[a:b], float).reshape(t.history, t.dim)[-1]
            want = np.clip(ref[t.name], t.clip[0], t.clip[1]) * t.scale
            if t.name == "base_ang_vel":
                tick_ns = 1e9 / 50 + 1
                cands = [np.clip(v, t.clip[0], t.clip[1]) * t.scale for ts, v in self.world.imu_sampled
                         if self.world.imu_sampled[-1][0] - ts <= tick_ns]
                want = min(cands, key=lambda v: float(np.max(np.abs(got - v))))
            diff = float(np.max(np.abs(got - want))) if t.dim else 0.0
            out[t.name] = diff
            self.max_diff[t.name] = max(self.max_diff[t.name], diff)
            self.sum_sq[t.name] += diff * diff
        self.count += 1
        return out

    def report(self) -> dict[str, dict]:
        return {n: {"max": self.max_diff[n], "rms": math.sqrt(self.sum_sq[n] / max(1, self.count)),
                    "bound": BOUNDS.get(n, math.inf)} for n in self.max_diff}

    def violations(self) -> list[str]:
        return [f"{n}: {v['max']:.4g} > {v['bound']:.4g}" for n, v in self.report().items()
                if n != "base_lin_vel" and v["max"] > v["bound"]]
