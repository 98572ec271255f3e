#!/usr/bin/env python3
"""Generate the DEMO policy ``spiderbot_rt/data/demo_tripod.onnx`` (reproducible, no training).

This is NOT a trained policy. It is a hand-built ONNX graph in mjlab's export format (input ``obs``
[1, 45], output ``actions`` [1, 12], mjlab 1.6 metadata) so that ``spiderbot-rt run --sim`` works out of
the box. It holds the stand pose when the command is zero and steps a tripod gait when commanded:

* phase: an oscillator whose state is the previous raw action of the FL leg (coxa ~ cos, femur ~ sin),
  read back through the ``actions`` observation term, normalised and rotated by one step per tick;
* amplitude gate g = clip(|command| / 0.1, 0, 1): zero command -> zero action -> default pose;
* coxa of leg i: -s_i * cos(phase) * (vx term + side * wz term) (FL: -g * cos(phase), it carries the
  phase); femur: s_i * g * sin(phase). A leg swings forward while lifted and back in stance.

Usage: python tools/make_demo_policy.py [OUT.onnx]   (needs the ``onnx`` package: pip install onnx)
"""

import math
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

LEGS = ["FL", "ML", "RL", "FR", "MR", "RR"]
JOINTS = [f"{leg}_{p}" for leg in LEGS for p in ("coxa", "femur")]
TRIPOD = {"FL": 1, "MR": 1, "RL": 1, "ML": -1, "FR": -1, "RR": -1}
SIDE = {leg: (1 if leg.endswith("L") else -1) for leg in LEGS}
DEFAULT = {"coxa": 0.0, "femur": 0.2}
OBS_TERMS = ["base_ang_vel", "projected_gravity", "joint_pos", "joint_vel", "actions", "command"]
N = len(JOINTS)
OBS_DIM = 3 + 3 + N + N + N + 3
ACT0 = 3 + 3 + N + N          # start of the last-action term
CMD0 = ACT0 + N
A_COXA, B_FEMUR = 0.6, 0.6    # raw-action amplitudes (x action_scale 0.5 -> 0.3 rad)
OMEGA = 2 * math.pi * 1.0 / 50.0  # 1 Hz stepping at 50 Hz
ACTION_SCALE = 0.5


def build() -> onnx.ModelProto:
    fl_c, fl_f = JOINTS.index("FL_coxa"), JOINTS.index("FL_femur")
    sel = np.zeros((OBS_DIM, 2), np.float32)      # obs -> (p, q) = last FL action / amplitude
    sel[ACT0 + fl_c, 0] = -1.0 / A_COXA  # FL coxa carries -A*g*cos(phase), like its tripod group
    sel[ACT0 + fl_f, 1] = 1.0 / B_FEMUR
    seed = np.array([[1e-3, 0.0]], np.float32)    # restarts the oscillator from rest
    rot = np.array([[math.cos(OMEGA), math.sin(OMEGA)], [-math.sin(OMEGA), math.cos(OMEGA)]], np.float32)
    cmd_sel = np.zeros((OBS_DIM, 3), np.float32)
    cmd_sel[CMD0:CMD0 + 3, :] = np.eye(3)
    w_coxa = np.zeros((3, N), np.float32)         # command -> coxa amplitude per leg
    fl_coxa_gain = np.zeros((1, N), np.float32)
    femur_gain = np.zeros((1, N), np.float32)
    for leg in LEGS:
        c, f = JOINTS.index(f"{leg}_coxa"), JOINTS.index(f"{leg}_femur")
        s = TRIPOD[leg]
        femur_gain[0, f] = s * B_FEMUR
        if leg == "FL":
            fl_coxa_gain[0, c] = -A_COXA  # the phase carrier: amplitude g only, sign of its group
        else:
            w_coxa[0, c] = -s * A_COXA / 0.5             # vx: stance legs sweep back
            w_coxa[2, c] = -s * SIDE[leg] * A_COXA / 0.5  # wz: the sides sweep opposite
    inits = [numpy_helper.from_array(a, n) for a, n in [
        (sel, "sel"), (seed, "seed"), (rot, "rot"), (cmd_sel, "cmd_sel"), (w_coxa, "w_coxa"),
        (fl_coxa_gain, "fl_coxa_gain"), (femur_gain, "femur_gain"),
        (np.array(1e-6, np.float32), "eps"), (np.array(10.0, np.float32), "gate_gain"),
        (np.array(0.0, np.float32), "zero"), (np.array(1.0, np.float32), "one"),
        (np.array([0], np.int64), "i0"), (np.array([1], np.int64), "i1"), (np.array([2], np.int64), "i2"),
        (np.array([1], np.int64), "axis1"),
    ]]
    nodes = [
        helper.make_node("MatMul", ["obs", "sel"], ["pq0"]),
        helper.make_node("Add", ["pq0", "seed"], ["pq"]),
        helper.make_node("ReduceL2", ["pq", "axis1"], ["norm"], keepdims=1),
        helper.make_node("Max", ["norm", "eps"], ["norm_safe"]),
        helper.make_node("Div", ["pq", "norm_safe"], ["unit"]),
        helper.make_node("MatMul", ["unit", "rot"], ["phase"]),
        helper.make_node("Slice", ["phase", "i0", "i1", "axis1"], ["cosp"]),
        helper.make_node("Slice", ["phase", "i1", "i2", "axis1"], ["sinp"]),
        helper.make_node("MatMul", ["obs", "cmd_sel"], ["cmd"]),
        helper.make_node("ReduceL2", ["cmd", "axis1"], ["cmd_norm"], keepdims=1),
        helper.make_node("Mul", ["cmd_norm", "gate_gain"], ["g0"]),
        helper.make_node("Clip", ["g0", "zero", "one"], ["g"]),
        helper.make_node("MatMul", ["cmd", "w_coxa"], ["coxa_amp"]),
        helper.make_node("Mul", ["g", "fl_coxa_gain"], ["fl_amp"]),
        helper.make_node("Add", ["coxa_amp", "fl_amp"], ["amp"]),
        helper.make_node("Mul", ["amp", "cosp"], ["coxa_out"]),
        helper.make_node("Mul", ["g", "sinp"], ["gs"]),
        helper.make_node("Mul", ["gs", "femur_gain"], ["femur_out"]),
        helper.make_node("Add", ["coxa_out", "femur_out"], ["actions"]),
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
        "run_path": "demo-tripod (hand-built, not trained)",
        "joint_names": ",".join(JOINTS),
        "joint_stiffness": f3([10.0] * N),
        "joint_damping": f3([0.5] * N),
        "default_joint_pos": f3([DEFAULT[j.split("_")[1]] for j in JOINTS]),
        "command_names": "twist",
        "observation_names": ",".join(OBS_TERMS),
        "observation_terms_scale": ",".join(["1.000"] * len(OBS_TERMS)),
        "observation_terms_flatten_history_dim": ",".join(["1.000"] * len(OBS_TERMS)),
        "observation_terms_history_length": ",".join(["0.000"] * len(OBS_TERMS)),
        "observation_terms_clip": ",".join(["-inf;inf"] * len(OBS_TERMS)),
        "action_scale": str(ACTION_SCALE),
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
