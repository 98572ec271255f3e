#!/usr/bin/env python3
"""Generate the DEMO policy ``spiderbot_rt/data/demo_tripod.onnx`` (reproducible, no training).

This is NOT a trained policy. It is a hand-built ONNX graph in mjlab's export format (input ``obs``
[1, 45], output ``actions`` [1, 12], mjlab 1.6 metadata plus ``command_ranges``): a
CPG-like tripod gait whose parameters (``TUNED``) are tuned by tools/tune_demo_gait.py in the physics
world (``sim.world: physics``, the training model rebuilt) to track vx, vy and wz. It holds the default
pose at zero command.

* phase: an oscillator (cos p, sin p) recovered from the previous raw action (the ``actions`` observation
  term): sin(p - d) from FL_femur - ML_femur (opposite tripods, rectified lifts), cos p = sin(pi/2 tri)
  from the coxas (less their walking offset) weighted by their stride amplitudes; sin p =
  (sin(p - d) + cos p sin d) / cos d; normalised, then rotated by 2 pi f / 50 per tick;
* step frequency f = f0 + kf * |command| (command speed, wz scaled by turn_radius), gate
  g = clip(|command| / 0.05, 0, 1);
* stride: each leg's coxa sweeps back in stance at a speed along its tangent chosen per tripod so that
  the body motion that best fits the three stance feet is (vx, vy, wz) (``stance_speed_map``), scaled by
  stride_gain (and corner_ratio for the front/rear legs' share of vx, lateral_gain for vy, turn_gain for
  wz), over stance half a period at radius R_i; coxa_i = g o_i - s_i amp_i tri(p), tri(p) = (2/pi)
  asin(cos p) a triangle wave (constant sweep speed), amp_i capped at amp_max (corner_amp_max for the
  front and rear legs), o_i = +-corner_offset turns the front and rear legs towards the side while walking
  (their sweep is mostly sideways on the hexagon) (s_i: its tripod);
* lift: femur_i = g (lift relu(s_i sin q) - press relu(-s_i sin q)) with q = p - d, d = lift_phase +
  2 pi f lift_delay: swing legs lift, stance legs press, the lift lagging the coxa's target as the coxa
  servo lags it (so a foot lands where the coxa really turns round).

Geometry (foot positions, coxa tangents, default pose) comes from spiderbot_rt/robot/geometry.py.

Usage: python tools/make_demo_policy.py [OUT.onnx]   (needs the ``onnx`` package: pip install onnx)
"""

import math
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from spiderbot_rt.robot import geometry as G  # noqa: E402

LEGS = list(G.LEGS)
JOINTS = list(G.JOINT_NAMES)
TRIPOD = {"FL": 1, "MR": 1, "RL": 1, "ML": -1, "FR": -1, "RR": -1}
OBS_TERMS = ["base_ang_vel", "projected_gravity", "joint_pos", "joint_vel", "actions", "command"]
N = len(JOINTS)
OBS_DIM = 3 + 3 + N + N + N + 3
ACT0 = 3 + 3 + N + N          # start of the last-action term
CMD0 = ACT0 + N
ACTION_SCALE = 0.5
DT = 1.0 / 50.0
# The gait's parameters. TUNED is written by tools/tune_demo_gait.py (its optimizer in the physics world,
# simulated clock); edit it only by re-running that tool, so this file keeps reproducing the shipped ONNX.
PARAM_DOC = {
    "f0": "step frequency (Hz) at zero speed",
    "kf": "step frequency added per m/s of command speed (Hz s/m)",
    "turn_radius": "m, scales wz into the command speed for the frequency and the gate",
    "lateral_freq": "x vy in the command speed for the frequency (the side step's amplitude caps first)",
    "lift": "rad, femur lift in swing",
    "lift_phase": "rad, the lift's phase lag behind the coxa sweep (the coxa servos lag their targets) ...",
    "lift_delay": "s, ... plus 2 pi f times this (a lag in time is a phase lag that grows with f)",
    "press": "rad, extra femur press in stance",
    "stride_gain": "> 1: makes up for the servos' lag and the feet's slip",
    "corner_ratio": "x the front and rear legs' share of vx (their coxa sweep is mostly sideways on the hexagon)",
    "lateral_gain": "x stride_gain for vy",
    "turn_gain": "x stride_gain for wz",
    "amp_max": "rad, the middle legs' coxa amplitude cap (the config's limits are +-0.6)",
    "corner_amp_max": "rad, the front and rear legs' coxa amplitude cap",
    "corner_offset": "rad, the front and rear coxas turned towards the side while walking",
}
# --- TUNED (tools/tune_demo_gait.py) ---
TUNED = {"f0": 1.3506, "kf": 0.3287, "turn_radius": 0.1886, "lateral_freq": 1.3226, "lift": 0.3256,
         "lift_phase": 0.6041, "lift_delay": 0.0325, "press": 0.0128, "stride_gain": 1.3156,
         "corner_ratio": 1.288, "lateral_gain": 1.2982, "turn_gain": 1.0155, "amp_max": 0.4188,
         "corner_amp_max": 0.4444, "corner_offset": 0.0321}
# --- end TUNED ---


# the front and rear legs' coxa offset while walking, towards the side (their tangents turn towards x)
CORNER_SIGN = {"FL": -1.0, "RL": 1.0, "FR": -1.0, "RR": 1.0, "ML": 0.0, "MR": 0.0}


def leg_geometry(leg, coxa: float = 0.0):
    """Foot position r (base frame), coxa tangent t (foot motion per + coxa) and radius R at the default
    femur and this coxa angle."""
    f = G.DEFAULT_FEMUR
    r = G.foot_position(leg, coxa, f)
    d = (G.foot_position(leg, coxa + 1e-4, f) - r) / 1e-4
    radius = float(np.linalg.norm(d[:2]))
    return r, d / radius, radius


def stance_speed_map(offset: dict | None = None) -> np.ndarray:
    """(3, 6): command (vx, vy, wz) -> each foot's stance speed along its coxa tangent. A foot can only
    move along its tangent, so per tripod the speeds are chosen such that the body motion that best
    fits the three feet (least squares over V, wz with feet fixed on the ground) is the command."""
    w = np.zeros((3, 6))
    for group in (1, -1):
        legs = [leg for leg in LEGS if TRIPOD[leg] == group]
        rows, tangents = [], np.zeros((2 * len(legs), len(legs)))
        for k, leg in enumerate(legs):
            r, t, _ = leg_geometry(leg, (offset or {}).get(leg, 0.0))
            rows += [[1.0, 0.0, -r[1]], [0.0, 1.0, r[0]]]
            tangents[2 * k:2 * k + 2, k] = t[:2]
        b = np.array(rows)
        m = np.linalg.solve(b.T @ b, b.T @ tangents)     # foot speeds -> fitted body motion
        inv = np.linalg.inv(m)
        for k, leg in enumerate(legs):
            w[:, LEGS.index(leg)] = inv[k]
    return w


def build(params: dict | None = None) -> onnx.ModelProto:
    """The demo network for ``params`` (default: TUNED; missing keys from TUNED)."""
    p = dict(TUNED, **(params or {}))
    F0, KF, TURN_RADIUS = p["f0"], p["kf"], p["turn_radius"]
    LIFT, PRESS, STRIDE_GAIN, AMP_MAX = p["lift"], p["press"], p["stride_gain"], p["amp_max"]
    LIFT_PHASE, LIFT_DELAY = p["lift_phase"], p["lift_delay"]
    offset = {leg: p["corner_offset"] * CORNER_SIGN[leg] for leg in LEGS}
    bias = np.array([[offset[leg] / ACTION_SCALE for leg in LEGS]], np.float32)   # raw coxa offsets
    bias_put = np.zeros((6, N), np.float32)
    amp_cap = np.array([[(AMP_MAX if leg.startswith("M") else p["corner_amp_max"]) / ACTION_SCALE
                         for leg in LEGS]], np.float32)
    cmd_sel = np.zeros((OBS_DIM, 3), np.float32)
    cmd_sel[CMD0:CMD0 + 3, :] = np.eye(3)
    w_t = np.zeros((3, 6), np.float32)     # command -> tangential foot speed per leg (m/s)
    inv_r = np.zeros((1, 6), np.float32)   # stride -> raw coxa amplitude: 1 / (4 R scale)
    sgn = np.zeros((1, 6), np.float32)
    coxa_sel = np.zeros((OBS_DIM, 6), np.float32)   # last raw coxa action per leg
    coxa_put = np.zeros((6, N), np.float32)         # -s_i amp_i cos p -> coxa column
    w_up = np.zeros((1, N), np.float32)
    w_dn = np.zeros((1, N), np.float32)
    for i, leg in enumerate(LEGS):
        r, t, radius = leg_geometry(leg, offset[leg])
        s = TRIPOD[leg]
        c, fe = JOINTS.index(f"{leg}_coxa"), JOINTS.index(f"{leg}_femur")
        inv_r[0, i] = STRIDE_GAIN / (4 * radius * ACTION_SCALE)
        sgn[0, i] = s
        coxa_sel[ACT0 + c, i] = 1.0
        coxa_put[i, c] = -s
        bias_put[i, c] = 1.0
        w_up[0, fe] = (LIFT if s > 0 else -PRESS) / ACTION_SCALE
        w_dn[0, fe] = (-PRESS if s > 0 else LIFT) / ACTION_SCALE
    w_t[:] = stance_speed_map(offset)
    for i, leg in enumerate(LEGS):
        if not leg.startswith("M"):
            w_t[0, i] *= p["corner_ratio"]
    w_t[1] *= p["lateral_gain"]
    w_t[2] *= p["turn_gain"]
    femur_gain = np.array([[1.0 if j.endswith("femur") else 0.0 for j in JOINTS]], np.float32)  # lift scale
    sin_sel = np.zeros((OBS_DIM, 1), np.float32)
    sin_sel[ACT0 + JOINTS.index("FL_femur"), 0] = 1.0
    sin_sel[ACT0 + JOINTS.index("ML_femur"), 0] = -1.0
    lift_press = (LIFT + PRESS) / ACTION_SCALE
    speed_w = np.array([[1.0, p["lateral_freq"], TURN_RADIUS]], np.float32)
    c = lambda v: np.array(v, np.float32)  # noqa: E731
    inits = [numpy_helper.from_array(a, n) for a, n in [
        (cmd_sel, "cmd_sel"), (w_t, "w_t"), (inv_r, "inv_r"), (sgn, "sgn"), (coxa_sel, "coxa_sel"),
        (coxa_put, "coxa_put"), (femur_gain, "femur_gain"), (w_up, "w_up"), (w_dn, "w_dn"), (sin_sel, "sin_sel"), (speed_w, "speed_w"),
        (bias, "bias"), (bias_put, "bias_put"),
        (c(lift_press), "lift_press"), (c(1e-6), "eps"), (c(1e-4), "eps_den"), (c(20.0), "gate_gain"),
        (c(0.0), "zero"), (c(1.0), "one"), (c(-1.0), "minus_one"), (c(0.6), "speed_cap"), (c(math.pi / 2), "half_pi"), (c(2 / math.pi), "two_over_pi"), (c(F0), "f0"),
        (c(KF), "kf"), (c(2 * math.pi * DT), "two_pi_dt"), (-amp_cap, "amp_lo"),
        (amp_cap, "amp_hi"), (np.array([[0.0, -1e-3]], np.float32), "seed"),
        (np.array([1], np.int64), "axis1"), (c(LIFT_PHASE), "lift_phase"),
        (c(2 * math.pi * LIFT_DELAY), "two_pi_delay"),
    ]]
    mk = helper.make_node
    nodes = [
        # command, speed, gate, frequency
        mk("MatMul", ["obs", "cmd_sel"], ["cmd"]),
        mk("Mul", ["cmd", "speed_w"], ["cmd_w"]),
        mk("ReduceL2", ["cmd_w", "axis1"], ["speed"], keepdims=1),
        mk("Mul", ["speed", "gate_gain"], ["g0"]),
        mk("Clip", ["g0", "zero", "one"], ["g"]),
        mk("Clip", ["speed", "zero", "speed_cap"], ["speed_c"]),
        mk("Mul", ["speed_c", "kf"], ["f1"]),
        mk("Add", ["f1", "f0"], ["freq"]),
        # stride amplitude per leg (raw action units)
        mk("MatMul", ["cmd", "w_t"], ["vt"]),
        mk("Mul", ["vt", "inv_r"], ["amp0"]),
        mk("Div", ["amp0", "freq"], ["amp1"]),
        mk("Min", ["amp1", "amp_hi"], ["amp2c"]),
        mk("Max", ["amp2c", "amp_lo"], ["amp"]),       # per leg: the middle legs' cap and the corners'
        # phase from the last action
        mk("MatMul", ["obs", "coxa_sel"], ["coxa_last0"]),
        mk("Mul", ["bias", "g"], ["bias_g"]),          # the corner legs' offset while walking
        mk("Sub", ["coxa_last0", "bias_g"], ["coxa_last"]),
        mk("Mul", ["coxa_last", "amp"], ["ca"]),
        mk("Mul", ["ca", "sgn"], ["cas"]),
        mk("ReduceSum", ["cas", "axis1"], ["num"], keepdims=1),
        mk("Mul", ["amp", "amp"], ["amp2"]),
        mk("ReduceSum", ["amp2", "axis1"], ["den0"], keepdims=1),
        mk("Add", ["den0", "eps_den"], ["den"]),
        mk("Div", ["num", "den"], ["c_neg"]),
        mk("Mul", ["c_neg", "minus_one"], ["tri_last"]),
        mk("Clip", ["tri_last", "minus_one", "one"], ["tri_c"]),
        mk("Mul", ["tri_c", "half_pi"], ["tri_a"]),
        mk("Sin", ["tri_a"], ["c_est"]),           # the coxas carry tri(p) = (2/pi) asin(cos p)
        mk("MatMul", ["obs", "sin_sel"], ["s_raw"]),
        mk("Mul", ["g", "lift_press"], ["s_den0"]),
        mk("Add", ["s_den0", "eps"], ["s_den"]),
        mk("Div", ["s_raw", "s_den"], ["s_est"]),     # the femurs carry sin(p - d)
        # d = lift_phase + 2 pi f lift_delay: the lift lags the coxa's target as the coxa servo lags it
        mk("Mul", ["freq", "two_pi_delay"], ["lp0"]),
        mk("Add", ["lp0", "lift_phase"], ["lp"]),
        mk("Sin", ["lp"], ["sin_lp"]), mk("Cos", ["lp"], ["cos_lp"]),
        mk("Div", ["one", "cos_lp"], ["inv_cos_lp"]),
        mk("Mul", ["c_est", "sin_lp"], ["s_fix0"]),
        mk("Add", ["s_est", "s_fix0"], ["s_fix1"]),
        mk("Mul", ["s_fix1", "inv_cos_lp"], ["s_fix"]),  # sin p = (sin(p - d) + cos p sin d) / cos d
        mk("Concat", ["c_est", "s_fix"], ["pq0"], axis=1),
        mk("Add", ["pq0", "seed"], ["pq"]),
        mk("ReduceL2", ["pq", "axis1"], ["norm"], keepdims=1),
        mk("Max", ["norm", "eps"], ["norm_safe"]),
        mk("Div", ["pq", "norm_safe"], ["unit"]),
        mk("Split", ["unit"], ["cu", "su"], axis=1, num_outputs=2),
        mk("Mul", ["freq", "two_pi_dt"], ["dphi"]),
        mk("Cos", ["dphi"], ["cd"]),
        mk("Sin", ["dphi"], ["sd"]),
        mk("Mul", ["cu", "cd"], ["t1"]), mk("Mul", ["su", "sd"], ["t2"]), mk("Sub", ["t1", "t2"], ["cosp"]),
        mk("Mul", ["su", "cd"], ["t3"]), mk("Mul", ["cu", "sd"], ["t4"]), mk("Add", ["t3", "t4"], ["sinp"]),
        # outputs
        mk("Clip", ["cosp", "minus_one", "one"], ["cosp_c"]),
        mk("Asin", ["cosp_c"], ["asin_c"]),
        mk("Mul", ["asin_c", "two_over_pi"], ["tri"]),   # a triangle wave: constant sweep speed in stance
        mk("Mul", ["amp", "tri"], ["amp_cos"]),
        mk("MatMul", ["amp_cos", "coxa_put"], ["coxa_sweep"]),
        mk("MatMul", ["bias_g", "bias_put"], ["coxa_bias"]),
        mk("Add", ["coxa_sweep", "coxa_bias"], ["coxa_out"]),
        mk("Mul", ["sinp", "cos_lp"], ["l1"]), mk("Mul", ["cosp", "sin_lp"], ["l2"]),
        mk("Sub", ["l1", "l2"], ["sinq"]),             # the lift's phase q = p - lift_phase
        mk("Relu", ["sinq"], ["up"]),
        mk("Neg", ["sinq"], ["nsinp"]),
        mk("Relu", ["nsinp"], ["dn"]),
        mk("Mul", ["up", "w_up"], ["fu"]),
        mk("Mul", ["dn", "w_dn"], ["fd"]),
        mk("Add", ["fu", "fd"], ["fud"]),
        mk("Mul", ["fud", "g"], ["femur_g"]),
        mk("Mul", ["femur_g", "femur_gain"], ["femur_out"]),
        mk("Add", ["coxa_out", "femur_out"], ["actions"]),
    ]
    graph = helper.make_graph(
        nodes, "spiderbot_demo_tripod",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, OBS_DIM])],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, [1, N])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)],
                              producer_name="spiderbot_rt tools/make_demo_policy.py (DEMO, not trained)")
    model.ir_version = 9
    f3 = lambda xs: ",".join(f"{x:.3f}" for x in xs)  # noqa: E731  mjlab's list_to_csv_str
    meta = {
        "run_path": "demo-tripod-cpg (hand-built, not trained)",
        "joint_names": ",".join(JOINTS),
        "joint_stiffness": f3([10.0] * N),
        "joint_damping": f3([0.5] * N),
        "default_joint_pos": f3([G.DEFAULT_STANCE[j] for j in JOINTS]),
        "command_names": "twist",
        "observation_names": ",".join(OBS_TERMS),
        "observation_terms_scale": ",".join(["1.000"] * len(OBS_TERMS)),
        "observation_terms_flatten_history_dim": ",".join(["1.000"] * len(OBS_TERMS)),
        "observation_terms_history_length": ",".join(["0.000"] * len(OBS_TERMS)),
        "observation_terms_clip": ",".join(["-inf;inf"] * len(OBS_TERMS)),
        "action_scale": str(ACTION_SCALE),
        # not an mjlab 1.6 key: the command ranges it tracks (control/contract.py). It declares no control_dt:
        # the benches and the fleet tests run it at 25 to 100 Hz (its phase step assumes 50 Hz, DT)
        "command_ranges": "-0.500;0.500,-0.500;0.500,-0.500;0.500",
    }
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(model)
    return model


def main() -> None:
    here = os.path.dirname(os.path.abspath(__file__))
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(here, "..", "spiderbot_rt", "data", "demo_tripod.onnx")
    onnx.save(build(), out)
    print(f"wrote {os.path.normpath(out)} (DEMO policy, {OBS_DIM} -> {N})")


if __name__ == "__main__":
    main()
