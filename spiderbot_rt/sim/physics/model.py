"""The Spiderbot MJCF, generated from ``robot/geometry.py`` (the one source of truth), and the binding of
any MJCF (ours or a user's) to the config's joints: joint name map, IMU site, base body.

Our model: a free base box; per leg a coxa hinge (vertical), a femur hinge (L1, with L2's mass lumped
into it: APPROX), a passive tibia hinge at the knee held at ``tibia = -femur`` by a joint equality (the
parallelogram 4-bar keeps L3 vertical; the paper uses tendons for the same coupling), the spring as a
torsional spring on the femur joint (k l_S^2, preloaded for gravity compensation at the default
stance: APPROX), a foot sphere with friction. Only feet and the belly collide. Motors are plain torque
actuators: the simulated servo firmware computes the torque (sim/servo.py).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ...errors import SpiderbotError
from ...robot import geometry as G
from ...yamlsrc import ConfigError

TIMESTEP_S = 0.005   # the paper's 200 Hz physics


class PhysicsModelError(ConfigError, SpiderbotError):
    """A physics model that cannot be loaded or does not match the config's joints (located at the
    config key that chose it)."""


def _f(*xs) -> str:
    return " ".join(f"{x:.6g}" for x in xs)


def _rod_inertia(m: float, length: float, r: float = G.LINK_RADIUS) -> tuple[float, float, float]:
    """Diagonal inertia of a rod along x about its COM."""
    return (0.5 * m * r * r, m * length ** 2 / 12, m * length ** 2 / 12)


def spiderbot_mjcf() -> str:
    """MJCF text of the Spiderbot physics model (every number from robot/geometry.py)."""
    bx, by, bz = G.BODY_SIZE
    m_base = G.M_BASE - 6 * G.COXA_MASS
    ib = (m_base / 12 * (by ** 2 + bz ** 2), m_base / 12 * (bx ** 2 + bz ** 2), m_base / 12 * (bx ** 2 + by ** 2))
    ref = G.spring_ref()
    m1 = G.M_L1 + G.M_L2
    legs, eqs, acts = [], [], []
    for leg in G.LEGS:
        mt = G.LEG_MOUNTS[leg]
        legs.append(f"""
      <body name="{leg}_coxa_link" pos="{_f(mt.x, mt.y, G.MOUNT_Z)}" euler="0 0 {mt.yaw:.6g}">
        <joint name="{leg}_coxa" axis="0 0 {-mt.side}" range="-0.9 0.9" armature="{G.COXA_ARMATURE}"
               damping="{G.JOINT_DAMPING}" frictionloss="{G.JOINT_FRICTION_NM}"/>
        <inertial pos="{_f(G.COXA_LEN / 2, 0, 0)}" mass="{G.COXA_MASS}" diaginertia="{_f(*_rod_inertia(G.COXA_MASS, G.COXA_LEN, 0.015))}"/>
        <geom type="capsule" fromto="0 0 0 {G.COXA_LEN:.6g} 0 0" size="0.012" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
        <body name="{leg}_femur_link" pos="{G.COXA_LEN:.6g} 0 0">
          <joint name="{leg}_femur" axis="0 -1 0" range="-0.9 1.2" armature="{G.FEMUR_ARMATURE}"
                 damping="{G.JOINT_DAMPING}" frictionloss="{G.JOINT_FRICTION_NM}"
                 stiffness="{G.SPRING_K_THETA:.6g}" springref="{ref:.6g}"/>
          <inertial pos="{_f(G.L_CL1, 0, G.L_V * G.M_L2 / m1)}" mass="{m1:.6g}" diaginertia="{_f(*_rod_inertia(m1, G.L1))}"/>
          <geom type="capsule" fromto="0 0 0 {G.L1:.6g} 0 0" size="{G.LINK_RADIUS}" contype="0" conaffinity="0" rgba="0.8 0.5 0.1 1"/>
          <geom type="capsule" fromto="0 0 {G.L_V:.6g} {G.L1:.6g} 0 {G.L_V:.6g}" size="{G.LINK_RADIUS / 2}" contype="0" conaffinity="0" mass="0" rgba="0.8 0.5 0.1 1"/>
          <body name="{leg}_tibia_link" pos="{G.L1:.6g} 0 0">
            <joint name="{leg}_tibia" axis="0 -1 0" range="-1.5 1.5" damping="0.002"/>
            <inertial pos="{_f(0, 0, -G.L_CL3)}" mass="{G.M_L3}" diaginertia="{_f(G.M_L3 * G.L3 ** 2 / 12, G.M_L3 * G.L3 ** 2 / 12, 0.5 * G.M_L3 * G.LINK_RADIUS ** 2)}"/>
            <geom type="capsule" fromto="0 0 0 0 0 {-(G.L3 - G.FOOT_RADIUS):.6g}" size="{G.LINK_RADIUS}" contype="0" conaffinity="0" rgba="0.2 0.2 0.8 1"/>
            <geom name="{leg}_foot" type="sphere" pos="0 0 {-(G.L3 - G.FOOT_RADIUS):.6g}" size="{G.FOOT_RADIUS}" mass="0"
                  friction="{G.FOOT_FRICTION} 0.005 0.0001" condim="3" rgba="0.1 0.1 0.1 1"/>
          </body>
        </body>
      </body>""")
        eqs.append(f'    <joint joint1="{leg}_tibia" joint2="{leg}_femur" polycoef="0 -1 0 0 0" solref="0.005 1"/>')
        for j in ("coxa", "femur"):
            acts.append(f'    <motor name="{leg}_{j}" joint="{leg}_{j}" gear="1" ctrllimited="false"/>')
    z0 = G.stance_height() + 0.01
    return f"""<mujoco model="spiderbot (approximate, from spiderbot_rt/robot/geometry.py)">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" integrator="implicitfast"/>
  <default><geom solref="0.01 1" solimp="0.9 0.95 0.001"/></default>
  <worldbody>
    <geom name="floor" type="plane" size="50 50 0.1" friction="{G.FOOT_FRICTION} 0.005 0.0001" rgba="0.6 0.6 0.6 1"/>
    <light pos="0 0 3" dir="0 0 -1"/>
    <body name="base" pos="0 0 {z0:.6g}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{m_base:.6g}" diaginertia="{_f(*ib)}"/>
      <geom name="belly" type="box" size="{_f(bx / 2, by / 2, bz / 2)}" mass="0" rgba="0.9 0.9 0.9 1"/>
      <site name="imu" pos="0 0 0"/>{''.join(legs)}
    </body>
  </worldbody>
  <equality>
{chr(10).join(eqs)}
  </equality>
  <actuator>
{chr(10).join(acts)}
  </actuator>
  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
  </sensor>
</mujoco>
"""


@dataclass
class Binding:
    """How the config's joints, the IMU and the base map onto a loaded MjModel."""

    model: object                 # mujoco.MjModel
    joint_names: list[str]        # config joint names, config order
    mj_joints: list[str]          # the MJCF joint each one drives
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    imu_site: int
    base_body: int
    foot_geoms: list[int]         # one per leg in geometry.LEGS order where found (ours), else []
    builtin: bool


def load(config) -> Binding:
    """The model the config asks for: ours (``sim.physics_model`` empty) or a user MJCF through the
    joint map (``sim.physics_joint_map``: config joint -> MJCF joint) and ``sim.physics_imu_site``."""
    import mujoco
    sim = config.sim
    path = getattr(sim, "physics_model", "") or ""
    full = config.resolve(path) if path else ""
    if path and not os.path.exists(full):
        raise PhysicsModelError(config.path, None, "sim.physics_model", f"{full}: no such file")
    try:
        if path:
            model = mujoco.MjModel.from_xml_path(full)
        else:
            model = mujoco.MjModel.from_xml_string(spiderbot_mjcf())
    except ValueError as e:
        raise PhysicsModelError(config.path, None, "sim.physics_model",
                                f"{path or '(builtin)'}: {str(e).splitlines()[0]}") from None
    jmap = dict(getattr(sim, "physics_joint_map", {}) or {})
    names = list(config.joints)
    unknown = sorted(set(jmap) - set(names))
    if unknown:
        raise PhysicsModelError(config.path, None, "sim.physics_joint_map",
                                f"{', '.join(unknown)} not a config joint (joints: {', '.join(names)})")
    mj_names = [jmap.get(n, n) for n in names]
    qadr, dadr = [], []
    for n, mn in zip(names, mj_names):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, mn)
        if jid < 0:
            raise PhysicsModelError(config.path, None, "sim.physics_joint_map",
                                    f"the physics model has no joint {mn!r} for config joint {n!r}")
        if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
            raise PhysicsModelError(config.path, None, "sim.physics_joint_map", f"joint {mn!r} is not a hinge")
        qadr.append(model.jnt_qposadr[jid])
        dadr.append(model.jnt_dofadr[jid])
    site_name = getattr(sim, "physics_imu_site", "") or "imu"
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site_name)
    if site < 0:
        raise PhysicsModelError(config.path, None, "sim.physics_imu_site",
                                f"the physics model has no site {site_name!r}")
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if not free:
        raise PhysicsModelError(config.path, None, "sim.physics_model",
                                "the model has no free joint: the base must be a floating body")
    base = int(model.jnt_bodyid[free[0]])
    feet = []
    for leg in G.LEGS:
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot")
        if g >= 0:
            feet.append(g)
    if path:
        # a user's actuators (position servos from mjlab, say) would fight ours: silence them; our
        # servo torques go in through qfrc_applied
        model.actuator_gainprm[:] = 0.0
        model.actuator_biasprm[:] = 0.0
    return Binding(model, names, mj_names, np.array(qadr), np.array(dadr), site, base,
                   feet if len(feet) == 6 else [], builtin=not path)
