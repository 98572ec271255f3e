"""The demo gait on the physics model, on the simulated clock: the shipped ONNX is what its generator
makes from the tuned parameters, randomized bench trials run end to end, and the gait walks over rough
ground."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("onnx")

from spiderbot_rt import runtime  # noqa: E402
from spiderbot_rt.bench import walk  # noqa: E402
from spiderbot_rt.control.loop import Command, FixedCommand  # noqa: E402
from spiderbot_rt.control.safety import State  # noqa: E402
from spiderbot_rt.sim.world import create_world  # noqa: E402
from spiderbot_rt.timebase import SimClock  # noqa: E402

from conftest import REPO  # noqa: E402

SHIPPED = os.path.join(REPO, "spiderbot_rt", "data", "demo_tripod.onnx")


def quick(config, standup_s=1.0, **sim):
    """The config on the physics world with a shorter standup (the gait, not the standup, is tested)."""
    return dataclasses.replace(config, safety=dataclasses.replace(config.safety, standup_s=standup_s),
                               sim=dataclasses.replace(config.sim, world="physics", **sim))


def test_generator_reproduces_the_shipped_demo_byte_for_byte(tmp_path):
    out = tmp_path / "demo.onnx"
    r = subprocess.run([sys.executable, os.path.join(REPO, "tools", "make_demo_policy.py"), str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes() == open(SHIPPED, "rb").read(), \
        "tools/make_demo_policy.py no longer makes the shipped ONNX: regenerate it (python tools/make_demo_policy.py)"


def test_demo_keeps_the_contract_and_is_labelled_a_demo():
    import onnx
    sys.path.insert(0, os.path.join(REPO, "tools"))
    import make_demo_policy as demo
    m = onnx.load(SHIPPED)
    meta = {p.key: p.value for p in m.metadata_props}
    assert "DEMO" in m.producer_name and "not trained" in meta["run_path"]
    assert meta["observation_names"] == "base_ang_vel,projected_gravity,joint_pos,joint_vel,actions,command"
    assert "control_dt" not in meta and meta["action_scale"] == "0.5"   # main's convention: no declared rate
    dims = [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 45] and [d.dim_value for d in m.graph.output[0].type.tensor_type.shape.dim] == [1, 12]
    # every tuned parameter is documented, and the tuner searches exactly those
    assert set(demo.TUNED) == set(demo.PARAM_DOC)
    import tune_demo_gait as tune
    assert set(tune.BOUNDS) == set(demo.TUNED) == set(tune.START)
    for k, (lo, hi) in tune.BOUNDS.items():
        assert lo <= demo.TUNED[k] <= hi, k


def test_bench_walk_randomized_trials_end_to_end(config):
    """--trials 2 --randomize through the whole daemon: each trial its own seeded draw of the paper's
    table (different masses and foot friction in the physics), the row is the trials' mean, the spread
    counts falls and faults apart, and the report prints it."""
    cfg = quick(config)
    r = walk.run(cfg, seconds=0.5, settle_s=0.2, speeds=(0.2,), trials=2, randomize=True)
    runs = r["rows"][0]["runs"]
    assert [x["sim"]["seed"] for x in runs] == [cfg.sim.seed, cfg.sim.seed + 1]
    draws = [x["randomization"] for x in runs]
    assert all(0.3 <= d["foot_friction"] <= 1.2 for d in draws)
    assert draws[0]["foot_friction"] != draws[1]["foot_friction"]
    assert runs[0]["mass_kg"] != runs[1]["mass_kg"]                   # the base mass draw is in the physics
    assert all(abs(x["mass_kg"] - r["standing"]["mass_kg"]) <= 1.0 + 0.2 * 1.332 for x in runs)
    assert r["standing"]["randomization"] == {}                       # the standing row is the nominal robot
    row, s = r["rows"][0], r["spread"][0.2]
    assert row["speed"] == pytest.approx(np.mean([x["speed"] for x in runs]))
    assert row["tracking"] == pytest.approx(row["speed"] / 0.2)
    assert s["trials"] == 2 and s["falls"] + s["faults"] >= s["not_upright"] >= 0
    text = walk.report(r)
    assert "0.20 m/s over 2 trials" in text and "falls" in text and "foot friction drawn" in text
    assert r["clock"] == "sim"


def test_the_gait_walks_over_rough_ground(config):
    """3 cm rough heightfield (the paper's 'random rough' 1.5-5 cm): walking at 0.35 commanded for 7 s,
    the feet meet the ground at heights 1 cm or more apart, and the robot stays up, RUNNING, and gets
    well out onto the rough part (full roughness from 0.6 m)."""
    cfg = quick(config, terrain="rough:0.03")
    clock = SimClock()
    world = create_world(cfg, clock)
    rt = runtime.build(cfg, clock=clock, world=world,
                       commands=FixedCommand(Command(vx=0.35, source="test")))
    try:
        rt.loop.start()
        rt.loop.run_for(cfg.safety.standup_s + 0.3)
        p0, _ = world.base_pose()
        zs, tilt, last = [], [], []
        d = world.data

        def each(record):
            last[:] = [record]
            tilt.append(world.tilt_deg())
            feet = set(world.binding.foot_geoms)
            for c in range(d.ncon):
                if d.contact.geom1[c] in feet or d.contact.geom2[c] in feet:
                    zs.append(float(d.contact.pos[c][2]))

        rt.loop.run_for(7.0, each)
        p1, _ = world.base_pose()
        assert last[0].state == State.RUNNING.value, last[0].faults
        assert max(tilt) < 25.0
        assert math.hypot(*(p1 - p0)[:2]) >= 0.8 and p1[0] >= 0.9
        assert np.ptp(zs) >= 0.01, "the feet never met the rough part"
    finally:
        rt.close()
        world.close()


@pytest.mark.parametrize("vx, vy, wz", [(0.2, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, 0.0, 0.3)])
def test_the_tuned_demo_tracks_through_the_daemon(config, vx, vy, wz):
    """The shipped demo on the physics model through the whole daemon (bytes, registers, MuJoCo): vx 0.2
    within 10 % of the paper's simulated 0.192 m/s, vy 0.2 and wz 0.3 within 20 % of the command, at most
    0.5 % of physics steps at an MJCF force range (a front or rear coxa touches its 1.5 N m for a step at
    times), upright. A change to the servo or physics model that breaks this means re-running
    tools/tune_demo_gait.py --write and tools/make_demo_policy.py."""
    r = walk.trial(quick(config), vx, 1.0, 2.5, vy=vy, wz=wz, parity=False)
    got, want, band = ((r["speed"], 0.192, 0.10) if vx else (r["speed_left"], vy, 0.20) if vy
                       else (r["yaw_rate"], wz, 0.20))
    assert abs(got / want - 1) <= band, (got, want)
    assert r["saturation"] <= 0.005 and r["upright"], (r["saturation"], r["fault"])   # a step in 200 at most
