"""Spiderbot's geometry and masses: the one source of truth for the physics model (sim/physics), the
URDF for the live view and anything else that needs to know where a foot is.

What it offers (a small, stable API; later changes are additive only):

* constants from the paper's table of known physical quantities (``M_BASE``, ``M_L1``, ``M_L2``,
  ``M_L3``, ``L1``, ``L3``, ``L_CL1``, ``L_CL2``, ``L_CL3``, ``L_V``, ``L_S``, ``SPRING_K``, ``ROBOT_MASS``,
  servo stall torques ``SC15_STALL_NM``/``ST3215_STALL_NM``) and the dimensions the paper does not give,
  each marked ``# APPROX`` with the choice it makes (``COXA_LEN``, ``FOOT_RADIUS``, body box, mounts, ...);
* ``LEGS`` (FL, ML, RL, FR, MR, RR), ``LEG_MOUNTS[leg]`` -> ``LegMount(x, y, yaw, side)`` in the base frame;
* ``DEFAULT_STANCE`` (joint name -> rad, the policy's default pose) and ``JOINT_NAMES`` (policy order);
* joint conventions: ``coxa`` > 0 swings the foot forward on both sides, ``femur`` > 0 lifts the knee
  (the end of L1) and so the foot; the tibia (L3) is kept vertical by the 4-bar, its passive joint
  angle is ``tibia = -femur``;
* forward kinematics of one leg, plain functions of (leg, coxa, femur):
  ``leg_frames(leg, coxa, femur)`` -> dict of 4x4 homogeneous poses in the base frame for
  ``coxa`` (the coxa joint), ``femur`` (the femur pivot, L1's frame), ``knee`` (the L1/L3 pivot, L3's
  frame, vertical) and ``foot`` (the foot sphere's centre); ``foot_position(leg, coxa, femur)`` -> (3,)
  the foot's contact point (bottom of the sphere) in the base frame; ``stance_height(femur)`` -> the
  base origin's height above flat ground with every foot down at that femur angle.

Frames: base frame x forward, y left, z up, origin at the centre of the body box. Link frames: x along
the link (outward for the coxa and L1, down for L3), z = the joint axis of the coxa (vertical).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --- from the paper: "Known physical quantities of the robot" ------------------------------------------
M_BASE = 2.59        # kg, base body (B), servos and electronics included
M_L1 = 0.0608        # kg, link 1 (femur, upper bar of the 4-bar)
M_L2 = 0.0125        # kg, link 2 (lower bar of the 4-bar, parallel to L1)
M_L3 = 0.0124        # kg, link 3 (tibia, kept vertical)
L1 = 0.1463          # m, length of L1 (and of L2: a parallelogram)
L3 = 0.1583          # m, length of L3
L_CL1 = 0.0732       # m, COM of L1 from its pivot
L_CL2 = 0.0732       # m, COM of L2 from its pivot
L_CL3 = 0.0732       # m, COM of L3 from its top pivot
L_V = 0.05           # m, vertical separation between L1 and L2 pivots
L_S = 0.05           # m, top-link pivot to spring pivot
SPRING_K = 900.0     # N/m per leg (two 450 N/m springs)
ROBOT_MASS_PAPER = 3.0   # kg, the paper's rounded robot mass
SC15_STALL_NM = 15 * 0.0980665    # coxa servo, 15 kg-cm at 7.4 V
ST3215_STALL_NM = 20 * 0.0980665  # femur servo, 20 kg-cm at 7.4 V
NOMINAL_V = 7.4
NEUTRAL_FEMUR_DEG = 10.0  # neutral stance: L1 at (at most) 10 degrees to the horizontal

# --- not in the paper: chosen here, APPROX --------------------------------------------------------------
BODY_SIZE = (0.30, 0.18, 0.06)   # APPROX m, body box (length, width, height)
COXA_LEN = 0.04                  # APPROX m, coxa axis to femur pivot, horizontal
COXA_MASS = 0.02                 # APPROX kg, coxa bracket (taken out of M_BASE, so the total is unchanged)
FOOT_RADIUS = 0.012              # APPROX m, rubber foot sphere at the bottom of L3
FOOT_FRICTION = 0.8              # APPROX, middle of the paper's randomisation range [0.3, 1.2]
LINK_RADIUS = 0.008              # APPROX m, capsule radius of the link geoms (collision is feet only)
COXA_ARMATURE = 0.004            # APPROX kg m^2, reflected rotor inertia of the SC15 gearbox
FEMUR_ARMATURE = 0.005           # APPROX kg m^2, reflected rotor inertia of the ST3215 gearbox
JOINT_FRICTION_NM = 0.03         # APPROX Nm, gearbox friction (back-drive) when unpowered
JOINT_DAMPING = 0.02             # APPROX Nm s/rad, gearbox viscous damping
SC15_NO_LOAD_RAD_S = 1400 * 2 * math.pi / (1024 * 360 / 215)  # from the simulator's SC15 speed (~5.3 rad/s)
ST3215_NO_LOAD_RAD_S = 3000 * 2 * math.pi / 4096               # ~4.6 rad/s (0.222 s/60 deg at 7.4 V)

LEGS = ("FL", "ML", "RL", "FR", "MR", "RR")
JOINT_NAMES = tuple(f"{leg}_{j}" for leg in LEGS for j in ("coxa", "femur"))


@dataclass(frozen=True)
class LegMount:
    x: float      # m, coxa axis in the base frame
    y: float
    yaw: float    # rad, the leg's outward direction at coxa = 0
    side: int     # +1 left, -1 right


# APPROX: a hexagonal body; front/rear legs at 45 degrees, middle legs straight out.
_MX, _MY, _MY_MID = 0.12, 0.07, 0.09
LEG_MOUNTS: dict[str, LegMount] = {
    "FL": LegMount(+_MX, +_MY, math.radians(45), +1),
    "ML": LegMount(0.0, +_MY_MID, math.radians(90), +1),
    "RL": LegMount(-_MX, +_MY, math.radians(135), +1),
    "FR": LegMount(+_MX, -_MY, math.radians(-45), -1),
    "MR": LegMount(0.0, -_MY_MID, math.radians(-90), -1),
    "RR": LegMount(-_MX, -_MY, math.radians(-135), -1),
}
MOUNT_Z = 0.0   # APPROX m, coxa/femur pivots at the body's mid-height

DEFAULT_FEMUR = 0.2   # rad (11.5 deg: the paper's ~10 deg neutral stance, on a whole-mrad default)
DEFAULT_STANCE: dict[str, float] = {n: (DEFAULT_FEMUR if n.endswith("femur") else 0.0) for n in JOINT_NAMES}

# The spring (APPROX as a torsional spring at the femur joint): k_theta = k * l_S^2, preloaded so that at
# the default stance it carries the robot's weight (passive gravity compensation, as the paper designs).
SPRING_K_THETA = SPRING_K * L_S ** 2   # 2.25 Nm/rad


def robot_mass() -> float:
    """Total modelled mass (2.59 + 6 x 0.0857 = 3.104 kg; the paper rounds it to 3.0 kg)."""
    return M_BASE + 6 * (M_L1 + M_L2 + M_L3)


def femur_gravity_torque(femur: float = DEFAULT_FEMUR, mass: float | None = None) -> float:
    """Torque (Nm) each femur joint needs, standing on six feet, to carry the body: weight/6 x L1 cos."""
    m = robot_mass() if mass is None else mass
    return m * 9.81 / 6.0 * L1 * math.cos(femur)


def spring_ref(femur: float = DEFAULT_FEMUR) -> float:
    """Spring rest angle (rad) so the spring alone holds the stance at ``femur``. The ground pushes the
    knee up (femur > 0); the spring pushes it down and so holds the body up: torque = -k_theta (femur -
    ref), with ref below the stance angle."""
    return femur - femur_gravity_torque(femur) / SPRING_K_THETA


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(r: np.ndarray, p) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, p
    return t


def coxa_yaw(leg: str, coxa: float) -> float:
    """The leg's outward direction in the base frame: coxa > 0 swings it forward on either side."""
    m = LEG_MOUNTS[leg]
    return m.yaw - m.side * coxa


def leg_frames(leg: str, coxa: float, femur: float) -> dict[str, np.ndarray]:
    """4x4 poses in the base frame: coxa joint, femur pivot (L1 frame: x along L1), knee (L3 frame:
    x down along L3), foot (sphere centre, base-aligned)."""
    m = LEG_MOUNTS[leg]
    rz = _rot_z(coxa_yaw(leg, coxa))
    u = rz[:, 0]
    p_coxa = np.array([m.x, m.y, MOUNT_Z])
    p_femur = p_coxa + COXA_LEN * u
    c, s = math.cos(femur), math.sin(femur)
    r_l1 = rz @ np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # pitch: x tilts up for femur > 0
    p_knee = p_femur + L1 * (c * u + s * np.array([0.0, 0.0, 1.0]))
    r_l3 = rz @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # x straight down
    p_foot = p_knee - np.array([0.0, 0.0, L3 - FOOT_RADIUS])
    return {"coxa": _pose(rz, p_coxa), "femur": _pose(r_l1, p_femur), "knee": _pose(r_l3, p_knee),
            "foot": _pose(np.eye(3), p_foot)}


def foot_position(leg: str, coxa: float, femur: float) -> np.ndarray:
    """The foot's lowest point (its ground contact) in the base frame."""
    return leg_frames(leg, coxa, femur)["knee"][:3, 3] - np.array([0.0, 0.0, L3])


def stance_height(femur: float = DEFAULT_FEMUR) -> float:
    """Height of the base origin above flat ground with all feet down at this femur angle."""
    return L3 - L1 * math.sin(femur) - MOUNT_Z
