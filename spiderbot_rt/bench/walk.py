"""``spiderbot-rt bench walk``: the paper's flat-terrain protocol on the physics model.

For commanded vx = 0.2, 0.35 and 0.5 m/s (and 0 for standing power) the daemon's whole stack runs on the
simulated clock (``SimClock`` in-process: every tick, servo exchange and physics step on simulated time)
against the physics world: policy, observation, safety, byte-level servo firmware on both buses, the
register-level IMU, MuJoCo. After the standup and a settling time, over a measurement window:
mean forward speed (displacement along the starting heading / time), tracking ratio (speed / command),
mean mechanical power P = (1/T) sum_t sum_i |tau_i qdot_i| dt (every physics step, the paper's simulation
definition), CoT = P / (m g v); the electrical power of the fitted model (sim/physics/electrical.py) and
its CoT (the paper's hardware definition); torque saturation (physics steps at a joint's MJCF force
range); "upright": the body's tilt stayed under 30 deg and the base over 0.05 m above the ground all
window long (the physics' own state), and the loop still RUNNING. ``--trials N --randomize``: N seeded
draws of the paper's domain randomization per speed, with the spread of speed, CoT and falls.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from .. import runtime
from ..control.loop import Command, FixedCommand
from ..control.safety import State
from ..timebase import SimClock
from .common import machine

PAPER_SIM = {0.2: (0.192, 1.936), 0.35: (0.373, 1.003), 0.5: (0.4305, 0.960)}  # speed m/s, CoT (Table flat)
PAPER_STANDING_W = 1.5   # hardware (the paper gives no simulated standing power)
G = 9.81
UPRIGHT_TILT_DEG = 30.0
UPRIGHT_MIN_HEIGHT_M = 0.05


def _yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def sim_config(config, **sim):
    return dataclasses.replace(config, sim=dataclasses.replace(config.sim, world="physics", **sim))


def trial(config, vx: float, settle_s: float, seconds: float, vy: float = 0.0, wz: float = 0.0,
          parity: bool = True, **sim) -> dict:
    """One run: standup, settle, a measuring window; ``sim`` overrides config.sim fields (spring,
    payload_kg, terrain, randomize, seed)."""
    from ..sim.physics.terrain import ground_height
    from ..sim.world import create_world
    import tempfile
    cfg = sim_config(config, **sim)
    # each trial its own safety state: a fall latched in one trial must not fault the next (a bench is
    # a set of independent experiments, not one robot's life)
    state = tempfile.mkdtemp(prefix="spiderbot-bench-")
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, state_dir=state))
    clock = SimClock()
    world = create_world(cfg, clock)
    physics_ns = [0]

    def count(ns: int) -> None:
        physics_ns[0] += ns

    world.step_meter = count   # the physics world's hook: wall ns of each physics step
    rt = runtime.build(cfg, clock=clock, world=world,
                       commands=FixedCommand(Command(vx=vx, vy=vy, wz=wz, source="bench")))
    try:
        loop = rt.loop
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        loop.start()
        last = []
        worst = {"tilt": 0.0, "height": math.inf}

        def keep(record):
            last[:] = [record]

        # the loop's public API only: ticks on the simulated clock, each tick's record
        loop.run_for(cfg.safety.standup_s + settle_s, keep)
        from ..sim.physics.parity import ParityCheck
        check = ParityCheck(world, rt.policy.contract, cfg) if parity else None
        g0 = world.ground_truth()
        sat0 = world.saturated_steps.copy()
        tau2_0 = world.tau2_int
        steps0 = world.steps
        yaw_turned = [0.0, _yaw(g0.base_quat)]

        def each(record):
            last[:] = [record]
            if check:
                check.feed(record)
            pos, q = world.base_pose()
            worst["tilt"] = max(worst["tilt"], world.tilt_deg())
            worst["height"] = min(worst["height"], pos[2] - ground_height(cfg.sim.terrain, pos[0]))
            y = _yaw(q)
            yaw_turned[0] += (y - yaw_turned[1] + math.pi) % (2 * math.pi) - math.pi
            yaw_turned[1] = y

        loop.run_for(seconds, each)
        g1 = world.ground_truth()
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        sim_s = clock.now_ns() / 1e9
        t = (g1.t_ns - g0.t_ns) / 1e9
        h = _yaw(g0.base_quat)
        d = g1.base_pos - g0.base_pos
        v = (math.cos(h) * d[0] + math.sin(h) * d[1]) / t
        v_left = (-math.sin(h) * d[0] + math.cos(h) * d[1]) / t
        p = (g1.energy_j - g0.energy_j) / t
        p_el = (g1.electrical_j - g0.electrical_j) / t
        p_servo = (g1.servo_electrical_j - g0.servo_electrical_j) / t
        tau2 = (world.tau2_int - tau2_0) / t
        mass = float(sum(world.model.body_mass))
        running = bool(last) and last[0].state == State.RUNNING.value
        fell = not (worst["tilt"] < UPRIGHT_TILT_DEG and worst["height"] > UPRIGHT_MIN_HEIGHT_M)
        upright = bool(running and not fell)
        steps = max(1, world.steps - steps0)
        sat = (world.saturated_steps - sat0) / steps
        return {"command": vx, "command_vy": vy, "command_wz": wz, "speed": v, "speed_left": v_left,
                "yaw_rate": yaw_turned[0] / t, "tracking": v / vx if vx else float("nan"),
                "power_w": p, "servo_electrical_w": p_servo, "electrical_w": p_el,
                "cot": p / (mass * G * v) if vx and v > 0 else float("nan"),
                "cot_electrical": p_el / (mass * G * v) if vx and v > 0 else float("nan"),
                "mass_kg": mass, "upright": upright, "fell": fell,
                "fault": "" if running else ("; ".join(last[0].faults) or last[0].state) if last else "no tick",
                "randomization": _draw_summary(world), "tau2": tau2, "femur_torque_nm": float(np.mean(
                    [abs(x) for n, x in zip(cfg.joints, g1.joint_torque) if n.endswith("femur")])), "running": running, "max_tilt_deg": worst["tilt"],
                "min_height_m": float(worst["height"]), "distance_m": float(d[0]), "saturation": float(sat.max()),
                "sim_s": sim_s, "wall_s": wall, "cpu_s": cpu,
                "physics_wall_s": physics_ns[0] / 1e9, "battery_a": g1.battery_current_a,
                "parity": check.report() if check else {}, "parity_ticks": check.count if check else 0,
                "mjcf_sha256": world.mjcf_sha256, "sim": {k: v for k, v in sim.items()}}
    finally:
        rt.close()
        world.close()
        import shutil
        shutil.rmtree(state, ignore_errors=True)


def _draw_summary(world) -> dict:
    """The scalar parts of a world's domain-randomization draw ({} when not randomized)."""
    d = getattr(world, "randomization", None)
    if d is None:
        return {}
    return {"foot_friction": d.foot_friction, "base_mass_add_kg": d.base_mass_add,
            "limb_mass_scale": d.limb_mass_scale, "armature_scale": d.armature_scale,
            "base_com_m": list(d.base_com)}


def _num(x: float) -> str:
    return f"{x:.2f}" if x == x else "n/a"


def _stats(xs) -> dict:
    a = np.array([x for x in xs if x == x], float)
    if not len(a):
        return {"mean": float("nan"), "sd": float("nan"), "min": float("nan"), "max": float("nan")}
    return {"mean": float(a.mean()), "sd": float(a.std()), "min": float(a.min()), "max": float(a.max())}


def run(config, seconds: float = 10.0, settle_s: float = 2.0, speeds=(0.2, 0.35, 0.5), trials: int = 1,
        randomize: bool = False) -> dict:
    from ..sim.world import check_world
    check_world(sim_config(config))
    rows = []
    spread = {}
    for vx in speeds:
        runs = [trial(config, vx, settle_s, seconds, parity=not randomize, randomize=randomize,
                      seed=config.sim.seed + k) for k in range(trials)]
        if trials == 1:
            rows.append(runs[0])
        else:   # the row: means over the trials (saturation: the worst trial)
            mean = {k: _stats(r[k] for r in runs)["mean"] for k in
                    ("speed", "cot", "cot_electrical", "power_w", "electrical_w", "servo_electrical_w")}
            rows.append(dict(runs[0], **mean, tracking=mean["speed"] / vx,
                             saturation=max(r["saturation"] for r in runs)))
        spread[vx] = {"speed": _stats(r["speed"] for r in runs), "cot": _stats(r["cot"] for r in runs),
                      "falls": sum(r["fell"] for r in runs), "faults": sum(not r["running"] for r in runs),
                      "not_upright": sum(not r["upright"] for r in runs), "trials": trials,
                      "saturation_max": max(r["saturation"] for r in runs),
                      "friction": _stats(r["randomization"].get("foot_friction", float("nan")) for r in runs),
                      "fault_reasons": sorted({r["fault"] for r in runs if r["fault"]})}
        if trials > 1:
            rows[-1]["upright"] = spread[vx]["not_upright"] == 0
        rows[-1]["runs"] = runs if trials > 1 else []
    stand = trial(config, 0.0, settle_s, seconds, parity=not randomize)
    allruns = [r for row in rows for r in (row["runs"] or [row])] + [stand]
    sim_s = sum(r["sim_s"] for r in allruns)
    wall = sum(r["wall_s"] for r in allruns)
    phys = sum(r["physics_wall_s"] for r in allruns)
    cpu = sum(r["cpu_s"] for r in allruns)
    parity = {}
    for r in allruns:
        for term, v in r["parity"].items():
            p = parity.setdefault(term, {"max": 0.0, "bound": v["bound"], "ticks": 0})
            p["max"] = max(p["max"], v["max"])
        for p in parity.values():
            p["ticks"] += r["parity_ticks"]
    return {"rows": rows, "standing": stand, "parity": parity, "sim_s": sim_s, "wall_s": wall,
            "realtime_factor": sim_s / wall, "cpu_s": cpu, "realtime_factor_cpu": sim_s / cpu,
            "physics_share": phys / wall, "window_s": seconds, "machine": machine(), "spread": spread,
            "trials": trials, "randomize": randomize, "mjcf_sha256": stand["mjcf_sha256"], "clock": "sim"}


def report(r: dict) -> str:
    out = [f"bench walk: flat ground, the paper's training model rebuilt (MJCF sha256 {r['mjcf_sha256'][:12]}), "
           f"DEMO policy; {r['window_s']:.0f} s windows after standup + settling, simulated clock"
           + (f"; {r['trials']} randomized trials per speed (the paper's DR table)" if r["randomize"] else ""),
           "", f"{'cmd m/s':>8} | {'speed m/s':>9} {'paper sim':>9} | {'tracking':>8} {'paper':>6} | "
           f"{'CoT':>6} {'paper sim':>9} | {'P mech W':>8} {'P el W':>7} | {'sat %':>5}"]
    for row in r["rows"]:
        ps, pc = PAPER_SIM.get(row["command"], (float("nan"), float("nan")))
        out.append(f"{row['command']:8.2f} | {row['speed']:9.3f} {ps:9.3f} | {row['tracking']:8.2f} "
                   f"{ps / row['command']:6.2f} | {row['cot']:6.2f} {pc:9.3f} | {row['power_w']:8.2f} "
                   f"{row['electrical_w']:7.2f} | {100 * row['saturation']:5.1f}"
                   + ("" if row["upright"] else "  (FELL / faulted)"))
    if r["trials"] > 1:
        out.append("")
        for vx, s in r["spread"].items():
            out.append(f"  {vx:.2f} m/s over {s['trials']} trials: speed {s['speed']['mean']:.3f} +- {s['speed']['sd']:.3f} "
                       f"({s['speed']['min']:.3f}..{s['speed']['max']:.3f}), CoT {_num(s['cot']['mean'])} +- "
                       f"{_num(s['cot']['sd'])}, falls {s['falls']}/{s['trials']}, faults {s['faults']}/{s['trials']}, "
                       f"max saturation {100 * s['saturation_max']:.1f} %")
            if s["fault_reasons"]:
                out.append("    faults: " + " | ".join(s["fault_reasons"]))
        if r["randomize"]:
            fr = [x for row in r["spread"].values() for x in (row["friction"]["min"], row["friction"]["max"])]
            out.append(f"  (foot friction drawn {min(fr):.2f}..{max(fr):.2f}; the standing row is not randomized)")
    s = r["standing"]
    out += ["", f"standing power: mechanical {s['power_w']:.2f} W (nothing moves), electrical {s['electrical_w']:.2f} W "
            f"(fitted model, servos {s['servo_electrical_w']:.2f} W); paper (hardware, electrical): "
            f"{PAPER_STANDING_W} W", "",
            f"real-time factor: {r['realtime_factor']:.1f}x wall ({r['sim_s']:.0f} simulated s in {r['wall_s']:.1f} s), "
            f"{r['realtime_factor_cpu']:.1f}x CPU ({r['cpu_s']:.1f} s of process CPU); one thread, byte-level "
            f"servos + IMU + policy included; physics steps {100 * r['physics_share']:.0f} % of the wall time; "
            f"a wall figure below the CPU one means the machine is shared"]
    if r["parity"]:
        out.append("sim2sim parity (runtime observation vs mjlab terms from the physics state, every tick of the "
                   "windows): " + ", ".join(f"{t} {p['max']:.4f}/{p['bound']:g}" for t, p in r["parity"].items()
                                            if t != "base_lin_vel") + " (max |diff| / bound)")
    out += [f"machine: {r['machine']}",
            "note: ours is a hand-built CPG demo (tools/make_demo_policy.py, its parameters tuned on this model by "
            "tools/tune_demo_gait.py) driving servo models with a torque-speed line; the paper's is a trained policy "
            "on ideal position actuators."]
    return "\n".join(out)
