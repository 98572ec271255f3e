#!/usr/bin/env python3
"""Tune the DEMO gait (tools/make_demo_policy.py) in the physics world, on the simulated clock.

Deterministic (a fixed-seed CMA-ES, then a coordinate search, in plain numpy; MuJoCo single-threaded), a few
minutes of one CPU core.
Each candidate's ONNX graph (``make_demo_policy.build(params)``, the shipped network's exact structure)
runs through onnxruntime against the physics world (``sim.world: physics``, the training model rebuilt):
the same servo firmware model (``SimServo.motor_torque``: PD loop, torque-speed line, speed limit), the
MJCF's force ranges, the safety's ``TargetShaper`` (joint limits, max step per tick). It skips what costs
time and does not change this open-loop gait's motion: the byte-level buses, the IMU, the standup (each
run starts in the default stance). A goal lands ``WRITE_DELAY_MS`` after its tick, about where the daemon's
bus read + inference put it. The tuned result is then checked through the whole daemon by
``spiderbot-rt bench walk`` / ``bench paper``.

Objective (lower is better), per candidate, five runs of ``SETTLE_S + WARMUP_S + WINDOW_S`` simulated s:
* vx commanded 0.2 / 0.35 / 0.5 m/s: relative error of the forward speed to the paper's simulated speeds
  (0.192 / 0.373 / 0.4305 m/s), squared, with a dead band of ``BAND`` (inside it costs only a little);
  0.35 and 0.5 x ``W_FAST``;
* vy 0.2 m/s and wz 0.3 rad/s: relative error to the command, squared, dead band ``BAND``, x ``W_TURN_SIDE``;
* torque saturation: share of physics steps at a joint's MJCF force range (max over joints), x ``W_SAT``;
* a fall (tilt > 30 deg or base < 5 cm) or a tracking fault (|target - joint| > the config's
  ``max_tracking_error_rad`` for ``tracking_ticks`` ticks): + ``FAIL`` each;
* off-axis motion (sideways drift when walking forward, yaw while walking, ...): a small weight.

Usage::

    nice -n 19 python tools/tune_demo_gait.py                # search, print the best parameters
    nice -n 19 python tools/tune_demo_gait.py --write        # ... and write them into make_demo_policy.py
    python tools/tune_demo_gait.py --evaluate                # the current TUNED parameters' metrics only
    python tools/make_demo_policy.py                         # then regenerate spiderbot_rt/data/demo_tripod.onnx

Needs the test extra (mujoco, onnx). Nothing is cached: every run starts from make_demo_policy.TUNED.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

import make_demo_policy as demo  # noqa: E402
from spiderbot_rt.control.safety import TargetShaper  # noqa: E402
from spiderbot_rt.feetech.encoding import encode_register  # noqa: E402
from spiderbot_rt.robot.config import load_config  # noqa: E402
from spiderbot_rt.timebase import SimClock  # noqa: E402

PAPER_SPEED = {0.2: 0.192, 0.35: 0.373, 0.5: 0.4305}   # m/s, the paper's flat-terrain table (simulation)
# (axis, command): forward speeds, then a sideways and a turning command
COMMANDS = (("vx", 0.2), ("vx", 0.35), ("vx", 0.5), ("vy", 0.2), ("wz", 0.3))
SETTLE_S, WARMUP_S, WINDOW_S = 0.3, 1.0, 2.0   # hold the stance, let the gait start, then measure
WRITE_DELAY_MS = 4.0
BAND = 0.05          # relative errors under this cost 10x less (the targets are +-10 % / +-20 %)
W_SAT = 50.0         # per unit share of saturated physics steps
W_TURN_SIDE = 3.0    # the vy and wz runs' speed error weight (vx 0.2's: 1) ...
W_FAST = 0.5         # ... and vx 0.35 / 0.5's (out of this gait's reach on this model: as close as it gets)
FAIL = 10.0
TILT_FALL_DEG, MIN_HEIGHT_M = 30.0, 0.05

# the search box (the parameters make_demo_policy exposes); the CMA-ES works on [0, 1] per parameter
BOUNDS = {
    "f0": (0.6, 2.6), "kf": (0.0, 3.0), "turn_radius": (0.10, 0.40), "lateral_freq": (0.5, 4.0),
    "lift": (0.12, 0.45), "lift_phase": (-0.6, 1.2), "lift_delay": (0.0, 0.12), "press": (0.0, 0.12),
    "stride_gain": (0.8, 3.5), "corner_ratio": (0.0, 2.5), "lateral_gain": (0.4, 3.0), "turn_gain": (0.4, 2.5),
    "amp_max": (0.25, 0.58), "corner_amp_max": (0.25, 0.58), "corner_offset": (0.0, 0.35),
}
NAMES = list(BOUNDS)
# where the search starts, fixed (the result depends only on this, the seed and the budget): the best of an
# earlier 81-evaluation run of this tool from a hand-chosen point (f0 1.0, kf 0.5, lift_phase 0.8, corner_ratio
# 2, press 0, the rest as the untuned demo), before lateral_freq and corner_amp_max existed.
# ``--from-tuned`` starts from make_demo_policy.TUNED instead.
START = {"f0": 1.069, "kf": 0.5008, "turn_radius": 0.1866, "lateral_freq": 1.0, "lift": 0.2431,
         "lift_phase": 0.8478, "lift_delay": 0.0114, "press": 0.009, "stride_gain": 1.403, "corner_ratio": 1.9125,
         "lateral_gain": 0.8962, "turn_gain": 1.0709, "amp_max": 0.4506, "corner_amp_max": 0.4506,
         "corner_offset": 0.0595}
CONFIG = os.path.join(HERE, "..", "config", "spiderbot.yaml")


def _physics_config(config, **sim):
    return dataclasses.replace(config, sim=dataclasses.replace(config.sim, world="physics", **sim))


def _write(servo, name: str, value: int) -> None:
    """A register write as the servo's firmware applies a WRITE (``_write_memory``: side effects included)."""
    reg = servo.family.register(name)
    servo._write_memory(reg.address, encode_register(reg, servo.family.big_endian, int(value)))


def run_gait(params: dict, axis: str, value: float, config=None, seconds: float | None = None,
             session=None, **sim) -> dict:
    """One run of the gait in the physics world: hold the default stance ``SETTLE_S``, command
    ``axis = value`` (vx, vy m/s; wz rad/s), measure over ``WINDOW_S`` after ``WARMUP_S``."""
    import onnxruntime as ort
    from spiderbot_rt.sim.world import create_world
    config = config or load_config(CONFIG)
    cfg = _physics_config(config, **sim)
    names = list(cfg.joints)
    assert names == demo.JOINTS, "config joint order must be the policy's"
    default = np.array([demo.G.DEFAULT_STANCE[n] for n in names])
    lower = np.array([cfg.joints[n].limits[0] for n in names])
    upper = np.array([cfg.joints[n].limits[1] for n in names])
    clock = SimClock()
    world = create_world(cfg, clock, register=False, servo_positions=dict(zip(names, default)))
    if session is None:
        session = ort.InferenceSession(demo.build(params).SerializeToString(), providers=["CPUExecutionProvider"])
    try:
        servos = [world.servos[n] for n in names]
        joints = [cfg.joints[n] for n in names]
        for s in servos:
            if s.family.name == "sts":
                _write(s, "torque_limit", 1000)   # what the loop sets after the standup
            _write(s, "goal_speed", 0)            # 0: the servo's own maximum
        for s, j, q in zip(servos, joints, default):
            _write(s, "goal_position", j.to_counts(float(q)))
            _write(s, "torque_enable", 1)
        shaper = TargetShaper(lower, upper, cfg.safety.max_step_rad)
        shaper.reset(default)
        period = int(round(1e9 / cfg.control.rate_hz))
        delay = int(WRITE_DELAY_MS * 1e6)
        obs = np.zeros((1, demo.OBS_DIM), np.float32)
        last = np.zeros(demo.N, np.float32)
        cmd = np.zeros(3, np.float32)
        cmd[("vx", "vy", "wz").index(axis)] = value
        window = WINDOW_S if seconds is None else seconds
        n_settle, n_warm, n_win = (int(round(x * cfg.control.rate_hz)) for x in (SETTLE_S, WARMUP_S, window))
        targets = default.copy()
        over, worst_run, worst_err = 0, 0, 0.0
        sf = cfg.safety
        hist_t, hist_q = [], []   # the loop's stuck-joint check (control/loop.py _stuck_joint), same rule
        stuck = False
        tilt, height = 0.0, math.inf
        from spiderbot_rt.sim.physics.terrain import ground_height
        p0 = q0 = None
        yaw_turned, yaw_last = 0.0, 0.0
        for k in range(n_settle + n_warm + n_win):
            t = clock.now_ns()
            world.update(t)
            q = world.joint_positions()
            err = float(np.max(np.abs(targets - q)))
            over = over + 1 if err > sf.max_tracking_error_rad else 0
            hist_t.append(targets.copy())
            hist_q.append(q.copy())
            if len(hist_t) > sf.stuck_ticks:
                del hist_t[0], hist_q[0]
            if len(hist_t) == sf.stuck_ticks and k >= n_settle:
                sweep = np.ptp(np.array(hist_t[: sf.stuck_ticks // 2]), axis=0)
                moved = np.ptp(np.array(hist_q), axis=0)
                stuck = stuck or bool(np.any((sweep >= sf.stuck_sweep_rad) & (moved < sf.stuck_fraction * sweep)))
            if k == n_settle + n_warm:
                p0, q0 = world.base_pose()
                sat0, steps0 = world.saturated_steps.copy(), world.steps
                yaw_last = _yaw(q0)
            if k >= n_settle + n_warm:
                worst_run, worst_err = max(worst_run, over), max(worst_err, err)
                pos, quat = world.base_pose()
                tilt = max(tilt, world.tilt_deg())
                height = min(height, pos[2] - ground_height(cfg.sim.terrain, pos[0]))
                y = _yaw(quat)
                yaw_turned += (y - yaw_last + math.pi) % (2 * math.pi) - math.pi
                yaw_last = y
            obs[0, demo.ACT0:demo.ACT0 + demo.N] = last
            obs[0, demo.CMD0:demo.CMD0 + 3] = cmd if k >= n_settle else 0.0
            a = session.run(None, {"obs": obs})[0][0]
            targets = shaper.shape(default + demo.ACTION_SCALE * a)
            world.update(t + delay)
            for s, j, x in zip(servos, joints, targets):
                _write(s, "goal_position", j.to_counts(float(x)))
            last = a.astype(np.float32)
            clock.advance_ns(period)
        world.update(clock.now_ns())
        p1, q1 = world.base_pose()
        dur = n_win / cfg.control.rate_hz
        h = _yaw(q0)
        d = p1 - p0
        steps = max(1, world.steps - steps0)
        fell = tilt >= TILT_FALL_DEG or height <= MIN_HEIGHT_M
        return {"axis": axis, "command": value,
                "vx": (math.cos(h) * d[0] + math.sin(h) * d[1]) / dur,
                "vy": (-math.sin(h) * d[0] + math.cos(h) * d[1]) / dur,
                "wz": yaw_turned / dur, "saturation": float(((world.saturated_steps - sat0) / steps).max()),
                "max_tilt_deg": tilt, "min_height_m": height, "fell": bool(fell),
                "tracking_fault": bool(worst_run >= sf.tracking_ticks or stuck), "max_tracking_err": worst_err}
    finally:
        world.close()


class training_actuators:
    """``with training_actuators():`` the servos act as the training setup's position actuators (mjlab:
    kp 10, kv 1 hip / 2.5 femur, clamped only at the force range; sim/physics/hexapod.py) instead of the
    servo firmware model (sim/servo.py: speed governor and a torque-speed line). A diagnostic: how much of
    the gap to the paper's simulated speeds is the actuator model (``--evaluate --training-actuators``)."""

    def __enter__(self):
        from spiderbot_rt.sim import servo as sv
        from spiderbot_rt.sim.physics import hexapod as hx
        self._sv, self._orig = sv, sv.SimServo.motor_torque

        def position_actuator(srv):
            if srv.mem[40] not in (1, 128):
                return 0.0
            cpr = srv.model.counts_per_rad
            err = srv._target_actual - srv.actual
            if srv.family is sv.STS:
                span = srv.model.position_max + 1
                err = (err + span / 2) % span - span / 2
            femur = srv.model.name == "st3215"
            kp, kv = (hx.FEMUR_KP, hx.FEMUR_KV) if femur else (hx.HIP_KP, hx.HIP_KV)
            return kp * err / cpr - kv * srv.velocity / cpr   # the world clamps at the force range

        sv.SimServo.motor_torque = position_actuator
        return self

    def __exit__(self, *exc):
        self._sv.SimServo.motor_torque = self._orig


def _yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _rel_cost(e: float) -> float:
    e = abs(e)
    return 0.1 * e * e if e <= BAND else 0.1 * BAND * BAND + (e - BAND) ** 2 * 4 + (e - BAND) * 0.5


def target_of(axis: str, value: float) -> float:
    return PAPER_SPEED[value] if axis == "vx" else value


def cost(runs: list[dict]) -> float:
    c = 0.0
    for r in runs:
        axis = r["axis"]
        # vy and wz (reachable: +-20 % asked) weigh more than the forward speeds (0.35 and 0.5 are not)
        w = W_TURN_SIDE if axis != "vx" else 1.0 if r["command"] <= 0.2 else W_FAST
        c += w * _rel_cost(r[axis] / target_of(axis, r["command"]) - 1.0)
        # off-axis motion, relative to the run's main motion scale
        scale = 0.2 if axis != "wz" else 0.3 * 0.3
        for other in ("vx", "vy", "wz"):
            if other != axis:
                c += 0.2 * (r[other] * (0.3 if other == "wz" else 1.0) / scale) ** 2
        c += W_SAT * r["saturation"]
        c += FAIL * (r["fell"] + r["tracking_fault"])
    return c


def evaluate(params: dict, config=None, commands=COMMANDS) -> tuple[float, list[dict]]:
    runs = [run_gait(params, axis, v, config) for axis, v in commands]
    return cost(runs), runs


def _to_params(x: np.ndarray) -> dict:
    x = np.clip(x, 0.0, 1.0)
    return {n: round(float(lo + xi * (hi - lo)), 4) for n, (lo, hi), xi in
            zip(NAMES, BOUNDS.values(), x)}


def _to_unit(params: dict) -> np.ndarray:
    return np.array([(params[n] - lo) / (hi - lo) for n, (lo, hi) in BOUNDS.items()])


def cmaes(f, x0: np.ndarray, sigma: float, evals: int, seed: int = 28, popsize: int = 8, log=print):
    """A small (mu/mu_w, lambda) CMA-ES (Hansen's tutorial, 2016) on the unit box, fixed seed."""
    rng = np.random.default_rng(seed)
    n = len(x0)
    lam, mu = popsize, popsize // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / np.sum(w ** 2)
    cc, cs = (4 + mueff / n) / (n + 4 + 2 * mueff / n), (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chin = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
    mean, ps, pc, c = x0.copy(), np.zeros(n), np.zeros(n), np.eye(n)
    best = (f(x0), x0.copy())
    used, gen = 1, 0
    while used + lam <= evals:
        vals, bd = np.linalg.eigh(c)
        d = np.sqrt(np.maximum(vals, 1e-20))
        z = rng.standard_normal((lam, n))
        y = z @ np.diag(d) @ bd.T
        xs = np.clip(mean + sigma * y, 0.0, 1.0)
        fs = np.array([f(x) for x in xs])
        used += lam
        order = np.argsort(fs, kind="stable")
        if fs[order[0]] < best[0]:
            best = (float(fs[order[0]]), xs[order[0]].copy())
        ysel = (xs[order[:mu]] - mean) / sigma   # the clipped steps actually taken
        old = mean
        mean = mean + sigma * (w @ ysel)
        cinv_half = bd @ np.diag(1 / d) @ bd.T
        ps = (1 - cs) * ps + math.sqrt(cs * (2 - cs) * mueff) * cinv_half @ ((mean - old) / sigma)
        hsig = np.linalg.norm(ps) / math.sqrt(1 - (1 - cs) ** (2 * (gen + 1))) / chin < 1.4 + 2 / (n + 1)
        pc = (1 - cc) * pc + hsig * math.sqrt(cc * (2 - cc) * mueff) * (mean - old) / sigma
        c = ((1 - c1 - cmu) * c + c1 * (np.outer(pc, pc) + (not hsig) * cc * (2 - cc) * c)
             + cmu * (ysel.T * w) @ ysel)
        sigma *= math.exp((cs / damps) * (np.linalg.norm(ps) / chin - 1))
        gen += 1
        log(f"gen {gen:2d}: evals {used:3d}, best {best[0]:.4f}, gen best {fs[order[0]]:.4f}, sigma {sigma:.3f}")
    return best


def polish(f, x0: np.ndarray, f0: float, evals: int, step: float = 0.06, log=print):
    """Coordinate search on the unit box from CMA-ES's best: each parameter in turn +-step, a move that
    lowers the cost is kept; a pass without one halves the step. Deterministic."""
    x, best, used = x0.copy(), f0, 0
    while used < evals and step > 0.005:
        moved = False
        for i in range(len(x)):
            for d in (step, -step):
                if used >= evals:
                    break
                y = x.copy()
                y[i] = min(1.0, max(0.0, y[i] + d))
                if y[i] == x[i]:
                    continue
                fy = f(y)
                used += 1
                if fy < best:
                    x, best, moved = y, fy, True
                    break
        log(f"polish: step {step:.3f}, evals {used:3d}, best {best:.4f}")
        if not moved:
            step /= 2
    return best, x


def table(runs: list[dict]) -> str:
    out = [f"{'command':>12} | {'target':>6} {'got':>6} {'err %':>6} | {'vx':>6} {'vy':>6} {'wz':>6} | "
           f"{'sat %':>5} {'tilt':>5} {'trk':>5} | fail"]
    for r in runs:
        tgt = target_of(r["axis"], r["command"])
        got = r[r["axis"]]
        out.append(f"{r['axis']} {r['command']:8.2f} | {tgt:6.3f} {got:6.3f} {100 * (got / tgt - 1):6.1f} | "
                   f"{r['vx']:6.3f} {r['vy']:6.3f} {r['wz']:6.3f} | {100 * r['saturation']:5.2f} "
                   f"{r['max_tilt_deg']:5.1f} {r['max_tracking_err']:5.2f} | "
                   + ("FELL " if r["fell"] else "") + ("TRACKING " if r["tracking_fault"] else ""))
    return "\n".join(out)


def write_tuned(params: dict, path: str = os.path.join(HERE, "make_demo_policy.py")) -> None:
    """Replace the TUNED block of make_demo_policy.py with ``params``."""
    src = open(path).read()
    items = [f'"{k}": {params[k]!r}' for k in demo.TUNED]
    lines, line = [], "TUNED = {"
    for i, it in enumerate(items):
        piece = it + ("}" if i == len(items) - 1 else ", ")
        if len(line) + len(piece) > 108:
            lines.append(line.rstrip())
            line = "         "
        line += piece
    lines.append(line)
    new, n = re.subn(r"(# --- TUNED \(tools/tune_demo_gait.py\) ---\n).*?(\n# --- end TUNED ---)",
                     lambda m: m.group(1) + "\n".join(lines) + m.group(2), src, flags=re.S)
    if n != 1:
        raise SystemExit(f"{path}: no TUNED block")
    open(path, "w").write(new)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--evals", type=int, default=65, help="CMA-ES evaluations (default 65: 1 + 8 x 8)")
    ap.add_argument("--sigma", type=float, default=0.12, help="initial step on the unit box")
    ap.add_argument("--polish", type=int, default=40, help="evaluations of the coordinate search after CMA-ES")
    ap.add_argument("--seed", type=int, default=28)
    ap.add_argument("--write", action="store_true", help="write the best parameters into make_demo_policy.py")
    ap.add_argument("--evaluate", action="store_true", help="only evaluate make_demo_policy.TUNED")
    ap.add_argument("--from-tuned", action="store_true", help="start from make_demo_policy.TUNED, not START")
    ap.add_argument("--training-actuators", action="store_true",
                    help="with --evaluate: the training setup's position actuators instead of the servo model")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    config = load_config(CONFIG)
    t0, c0 = time.perf_counter(), time.process_time()
    start = dict(demo.TUNED) if a.from_tuned or a.evaluate else dict(START)
    if a.training_actuators:
        if not a.evaluate:
            raise SystemExit("--training-actuators is a diagnostic: use it with --evaluate")
        with training_actuators():
            c, runs = evaluate(start, config)
        print(f"make_demo_policy.TUNED with the training setup's position actuators: cost {c:.4f}\n{table(runs)}")
        return
    c, runs = evaluate(start, config)
    print(f"start ({'make_demo_policy.TUNED' if a.from_tuned or a.evaluate else 'START'}): cost {c:.4f}\n"
          f"{table(runs)}", flush=True)
    if not a.evaluate:
        seen: dict[tuple, float] = {}

        def f(x):
            p = _to_params(x)
            key = tuple(p.values())
            if key not in seen:
                seen[key] = evaluate(p, config)[0]
            return seen[key]

        log = lambda s: print(s, flush=True)  # noqa: E731
        best_c, best_x = cmaes(f, _to_unit(start), a.sigma, a.evals, a.seed, log=log)
        best_c, best_x = polish(f, best_x, best_c, a.polish, log=log)
        best = _to_params(best_x)
        if best_c < c:
            c, runs = evaluate(best, config)
            start = best
        print(f"best: cost {c:.4f}\n{table(runs)}\nparams: {json.dumps(start)}", flush=True)
        if a.write:
            write_tuned(start)
            print("wrote TUNED into tools/make_demo_policy.py; now run: python tools/make_demo_policy.py")
    print(f"{time.perf_counter() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU", flush=True)
    if a.json:
        print(json.dumps({"params": start, "cost": c, "runs": runs}))


if __name__ == "__main__":
    main()
