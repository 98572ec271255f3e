"""``spiderbot-rt bench paper``: the paper's simulated tables, reproduced on the physics model (the
training model rebuilt, sim/physics/hexapod.py) with the DEMO gait, on the simulated clock, next to the
paper's numbers:

* flat terrain: speed and CoT at commanded 0.2 / 0.35 / 0.5 m/s (paper Table "flat", simulation);
* standing power sprung and unsprung at payloads 0 / 1.25 / 2.5 / 3.25 / 3.75 kg (paper Table
  "payload", hardware: the electrical model is fitted to it, so the comparison shows the fit);
* the 15 deg slope, the 2 cm step (40 % of the foot lift) and a rough heightfield of 5 cm elevation (the
  paper's rough terrain): success = upright (tilt < 30 deg, base > 5 cm above the ground under it, still
  RUNNING) and at least 1 m travelled (the paper's slope trials: 2 m); paper: all succeed.

Also the electrical model's least-squares fit to the paper's hardware table (``fit``), with its error.
"""

from __future__ import annotations

import numpy as np

from .common import machine
from .walk import PAPER_SIM, trial

PAYLOADS = (0.0, 1.25, 2.5, 3.25, 3.75)
PAPER_STANDING = {True: (1.5, 1.57, 1.65, 1.76, 4.11), False: (15.0, 21.21, 27.80, 33.92, 39.87)}  # W, hardware
PAPER_COT_02 = {True: 6.22, False: 4.97}                  # hardware CoT at 0.2 m/s commanded, 0 kg
PAPER_WALK_W = 6.22 * 3.0 * 9.81 * 0.163                  # W: CoT x m g v with the measured 0.163 m/s (29.8 W)
PAPER_SLOPE = {"success": True, "cot": 2.46, "speed": 0.12}   # 15 deg ascent, simulation
PAPER_STEP = {"success": True, "cot": 1.17}                   # 2 cm obstacle, simulation
PAPER_ROUGH = {"success": True, "cot": 2.03, "speed": 0.289}  # rough heightfield, 5 cm elevation, simulation
SUCCESS_DISTANCE_M = 1.0


def fit(stand_rows, walk_row) -> dict:
    """Least squares (relative errors) of P = board_w + hold * sum(tau^2) + mech / eta over the paper's
    ten standing powers and its walking power at 0.2 m/s; the simulated features, the paper's powers."""
    feats, target = [], []
    for r in (r for r in stand_rows if r["running"]):   # a robot that faulted (could not stand) is no point
        feats.append([1.0, r["tau2"], r["power_w"]])
        target.append(r["paper_w"])
    feats.append([1.0, walk_row["tau2"], walk_row["power_w"]])
    target.append(PAPER_WALK_W)
    a, y = np.array(feats), np.array(target)
    w = 1.0 / y
    x, *_ = np.linalg.lstsq(a * w[:, None], y * w, rcond=None)
    x = np.maximum(x, [0.0, 0.0, 1e-3])
    pred = a @ x
    return {"board_w": float(x[0]), "hold_w_per_nm2": float(x[1]),
            "mech_efficiency": float(1.0 / x[2]) if x[2] > 1e-3 else float("inf"),
            "points": [{"paper_w": float(t), "model_w": float(p), "error": float(p / t - 1)} for t, p in zip(y, pred)],
            "rms_rel_error": float(np.sqrt(np.mean((pred / y - 1) ** 2)))}


def _paper_terrain(name: str) -> dict:
    return PAPER_SLOPE if name.startswith("slope") else PAPER_ROUGH if name.startswith("rough") else PAPER_STEP


def run(config, seconds: float = 8.0, settle_s: float = 2.0) -> dict:
    from ..sim.world import check_world
    from .walk import sim_config
    check_world(sim_config(config))
    flat = [trial(config, vx, settle_s, seconds, parity=False) for vx in PAPER_SIM]
    stand = []
    for spring in (True, False):
        for k, p in enumerate(PAYLOADS):
            r = trial(config, 0.0, settle_s, seconds, parity=False, spring=spring, payload_kg=p)
            r.update(spring=spring, payload_kg=p, paper_w=PAPER_STANDING[spring][k])
            stand.append(r)
    walk_unsprung = trial(config, 0.2, settle_s, seconds, parity=False, spring=False)
    terrain = {}
    for name, spec in (("slope 15 deg", "slope:15"), ("step 2 cm", "step:0.02"), ("rough 5 cm", "rough:0.05")):
        r = trial(config, 0.35, settle_s, max(seconds, 8.0), parity=False, terrain=spec)
        r["success"] = bool(r["upright"] and r["distance_m"] >= SUCCESS_DISTANCE_M)
        r["paper"] = _paper_terrain(name)
        terrain[name] = r
    return {"flat": flat, "standing": stand, "walk_unsprung": walk_unsprung, "terrain": terrain,
            "fit": fit(stand, flat[0]), "window_s": seconds, "machine": machine(), "clock": "sim",
            "mjcf_sha256": flat[0]["mjcf_sha256"]}


def report(r: dict) -> str:
    out = [f"bench paper: the paper's training model rebuilt (MJCF sha256 {r['mjcf_sha256'][:12]}), DEMO gait, "
           f"simulated clock, {r['window_s']:.0f} s windows", "",
           "flat terrain (paper: simulation)",
           f"{'cmd m/s':>8} | {'speed':>6} {'paper':>6} | {'CoT mech':>8} {'paper':>6} | {'CoT el':>6} | {'sat %':>5} | upright"]
    for row in r["flat"]:
        ps, pc = PAPER_SIM[row["command"]]
        out.append(f"{row['command']:8.2f} | {row['speed']:6.3f} {ps:6.3f} | {row['cot']:8.2f} {pc:6.2f} | "
                   f"{row['cot_electrical']:6.2f} | {100 * row['saturation']:5.1f} | {row['upright']}")
    out += ["", "standing power, electrical (paper: hardware; the model is fitted to these)",
            f"{'payload kg':>10} | {'sprung W':>8} {'paper':>6} | {'unsprung W':>10} {'paper':>6} | "
            f"{'femur N m sprung':>16} {'unsprung':>8}"]
    by = {(s["spring"], s["payload_kg"]): s for s in r["standing"]}
    for p in PAYLOADS:
        a, b = by[(True, p)], by[(False, p)]
        cell = lambda x, w: f"{x['electrical_w']:{w}.2f}" if x["running"] else f"{'FAULT':>{w}}"  # noqa: E731
        out.append(f"{p:10.2f} | {cell(a, 8)} {a['paper_w']:6.2f} | {cell(b, 10)} "
                   f"{b['paper_w']:6.2f} | {a['femur_torque_nm']:16.3f} {b['femur_torque_nm']:8.3f}")
    s0, u0 = by[(True, 0.0)], by[(False, 0.0)]
    out.append(f"sprung/unsprung standing reduction at 0 kg: {100 * (1 - s0['electrical_w'] / u0['electrical_w']):.0f} % "
               f"(paper: 90 %); extra femur torque 0 -> 3.25 kg sprung: "
               f"{by[(True, 3.25)]['femur_torque_nm'] - s0['femur_torque_nm']:+.3f} N m (paper: none)")
    wu = r["walk_unsprung"]
    out.append(f"CoT at 0.2 m/s, electrical: sprung {r['flat'][0]['cot_electrical']:.2f} (paper hw 6.22), "
               f"unsprung {wu['cot_electrical']:.2f} (paper hw 4.97)")
    out += ["", "terrain (paper: simulation; success = upright and >= 1 m travelled)"]
    for name, t in r["terrain"].items():
        ref = _paper_terrain(name)
        out.append(f"{name:>13}: {'success' if t['success'] else 'FAIL'} (paper: "
                   f"{'success' if ref['success'] else 'fail'}), {t['distance_m']:.2f} m, max tilt "
                   f"{t['max_tilt_deg']:.1f} deg, speed {t['speed']:.3f} m/s"
                   + (f" (paper {ref['speed']})" if "speed" in ref else "")
                   + f", CoT {t['cot']:.2f} (paper {ref['cot']})" + (f"; {t['fault']}" if t.get("fault") else ""))
    f = r["fit"]
    n_fit = len(f["points"])
    out += ["", f"electrical fit to the paper's hardware table ({n_fit} points that stood): board {f['board_w']:.2f} W, hold "
            f"{f['hold_w_per_nm2']:.2f} W/(N m)^2 per servo, drive efficiency {f['mech_efficiency']:.2f}; rms relative "
            f"error {100 * f['rms_rel_error']:.0f} %", "  per point (paper W -> model W): " + ", ".join(
                f"{p['paper_w']:.2f}->{p['model_w']:.2f}" for p in f["points"]),
            f"machine: {r['machine']}"]
    return "\n".join(out)
