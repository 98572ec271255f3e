"""Replay of a known run: `replay info` figures from the tick timestamps, `replay sim` reproducing an e-stop
and its reset, unique log names, the policy embedded in the log with its hash and provenance."""

from __future__ import annotations

import hashlib
import os

import pytest
from click.testing import CliRunner

from spiderbot_rt import runtime
from spiderbot_rt.cli import main
from spiderbot_rt.control.loop import Command
from spiderbot_rt.logs import replay
from spiderbot_rt.logs.provenance import POLICY_ATTACHMENT, PROVENANCE
from spiderbot_rt.logs.recorder import Recorder

ESTOP_TICK, RESET_TICK, SECONDS = 300, 360, 10.0


@pytest.fixture(scope="module")
def known_run(tmp_path_factory):
    """10 s on the simulated clock: walk, e-stop at tick 300, reset at tick 360, walk again."""
    from conftest import CONFIG
    from spiderbot_rt.robot.config import load_config
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import SimClock
    d = tmp_path_factory.mktemp("known")
    mp = pytest.MonkeyPatch()
    mp.setenv("SPIDERBOT_STATE_DIR", str(d / "state"))  # its own latch, whatever ran before it
    config = load_config(CONFIG)
    clock = SimClock()
    world = SimWorld(config, clock)
    rec = Recorder(config, str(d / "orig"), clock_ns=clock.now_ns)

    class Operator:
        def latest(self, now):
            tick = rt.loop.tick
            return Command(0.2 if tick > 200 else 0.0, 0.0, 0.0, estop=tick == ESTOP_TICK,
                           reset=tick == RESET_TICK, source="op", sequence=tick)
    rt = runtime.build(config, clock=clock, world=world, commands=Operator(), recorder=rec)
    rec.start(rt)
    try:
        rt.loop.run(duration_s=SECONDS)
    finally:
        path = rec.close()
        rt.close()
        world.close()
        mp.undo()
    return {"config": config, "path": path, "loop": rt.loop, "dir": d, "policy": rt.policy.path}


def test_info_figures_come_from_the_tick_timestamps(known_run):
    r = replay.info(known_run["path"])
    loop = known_run["loop"]
    assert r["ticks"] == loop.tick
    # the simulated clock keeps every deadline except where a tick really took longer: the reset's
    # verified torque-on (goal, limits and torque_enable written and read back on both buses)
    over = loop.summary()["overruns"]
    assert r["overruns"] == over and over <= 2
    # and the last record, taken after the final torque off, starts as late as that took
    final_late = loop.last_record.lateness_ns / 1e9
    assert not loop.last_record.torque_on and 0 <= final_late < 0.01
    span = (loop.tick - 1 + over) / 50 + final_late
    assert r["rate_hz"] == pytest.approx((loop.tick - 1) / span, abs=0.01)
    assert abs(r["tick_span_s"] - span) < 0.0005   # info rounds to 1 ms
    assert r["topics"]["/timing"]["count"] == loop.tick and abs(r["topics"]["/timing"]["rate_hz"] - r["rate_hz"]) < 0.1
    assert all(t["schema"] for t in r["topics"].values())
    assert r["size_bytes"] == os.path.getsize(known_run["path"]) and r["start"] < r["end"]
    to = [s["to"] for s in r["states"]]
    assert "ESTOP" in to and to[-1] == "SHUTDOWN"
    estop = next(s for s in r["states"] if s["to"] == "ESTOP")
    assert estop["tick"] == ESTOP_TICK and abs(estop["t_s"] - ESTOP_TICK / 50) < 0.03
    assert r["faults"] == ["e-stop from op"]  # once, not once per state it passed through
    assert r["state_seconds"]["ESTOP"] == pytest.approx((RESET_TICK - ESTOP_TICK) / 50, abs=0.05)
    text = CliRunner().invoke(main, ["replay", "info", known_run["path"]]).output
    for needed in ("Duration:", "Size:", f"{r['rate_hz']:.2f} Hz achieved", "Topics:", "/timing", "State timeline:", "ESTOP"):
        assert needed in text


def test_replay_sim_reproduces_the_estop_and_the_reset(known_run, tmp_path):
    from spiderbot_rt.daemon import replay_sim
    out = replay_sim(known_run["config"], known_run["path"], record_dir=str(tmp_path))
    assert out["replayed_estops"] == 1 and out["replayed_resets"] == 1
    original = [(t[0], t[2]) for t in known_run["loop"].summary()["transitions"]]
    replayed = [(t[0], t[2]) for t in out["transitions"]]
    assert (ESTOP_TICK, "ESTOP") in replayed and replayed == original


def test_logs_get_unique_names_even_on_a_simulated_clock(known_run, tmp_path):
    from spiderbot_rt.logs.provenance import open_unique
    names = set()
    for _ in range(3):  # the same second, the same index: three files, none overwritten
        path, f = open_unique(str(tmp_path), 0)
        f.close()
        names.add(path)
    assert len(names) == 3
    assert "19700101" not in os.path.basename(known_run["path"])  # named by the wall clock, not the sim clock


def test_policy_is_embedded_with_its_hash_and_provenance(known_run):
    data = replay.attachment(known_run["path"], POLICY_ATTACHMENT)
    assert data == open(known_run["policy"], "rb").read()
    prov = replay.metadata(known_run["path"])[PROVENANCE]
    assert prov["policy_sha256"] == hashlib.sha256(data).hexdigest()
    assert prov["simulated"] == "true" and prov["software_version"]
    # the embedded policy replays the log to the bit: a verdict against the threshold
    r = CliRunner().invoke(main, ["replay", "policy", known_run["path"], "--json"])
    assert r.exit_code == 0, r.output
    import json
    v = json.loads(r.stdout)
    assert v["verdict"] == "same" and v["steps"] > 100


def test_readers_accept_foxglove_joint_states():
    names, pos, vel, eff = replay.joint_states({"joints": [{"name": "FL_coxa", "position": 0.1, "velocity": 0.2,
                                                            "effort": 0.3}]})
    assert (names, pos, vel, eff) == (["FL_coxa"], [0.1], [0.2], [0.3])
    names, pos, vel, eff = replay.joint_states({"name": ["FL_coxa"], "position": [0.1], "velocity": [0.2],
                                                "load": [0.3]})
    assert (names, pos, vel, eff) == (["FL_coxa"], [0.1], [0.2], [0.3])


def test_recover_keeps_the_embedded_policy(known_run, tmp_path):
    data = open(known_run["path"], "rb").read()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: int(len(data) * 0.8)])
    out = replay.recover(str(torn), str(tmp_path / "torn.recovered.mcap"))
    assert out["messages"] > 0 and out["truncated"]
    assert replay.attachment(out["output"]) == open(known_run["policy"], "rb").read()


def test_plots_have_units_states_limits_budget_and_cutoff(known_run, tmp_path):
    from spiderbot_rt.logs.plots import figures, plot
    figs = figures(known_run["path"])
    assert set(figs) == {"command.png", "joints.png", "lateness.png", "battery.png"}
    cmd = figs["command.png"].axes
    assert [a.get_ylabel() for a in cmd[:3]] == ["vx (m/s)", "vy (m/s)", "wz, yaw rate (rad/s)"]
    assert any("coxa" in a.get_ylabel() for a in cmd)  # the stepping proxy on its own axis, not on vx's
    assert cmd[2].get_xlabel().startswith("time")
    legend = [t.get_text() for t in figs["command.png"].legends[0].get_texts()]
    assert "RUNNING" in legend and "ESTOP" in legend  # the state bands, named
    joints = figs["joints.png"].axes
    fl = next(a for a in joints if a.get_title() == "FL_coxa")
    assert {round(line.get_ydata()[0], 2) for line in fl.get_lines() if line.get_linestyle() == "--"} == {-0.6, 0.6}
    assert any(a.get_ylabel() == "|error| (rad)" for a in joints)
    timing = figs["lateness.png"].axes[0]
    assert timing.get_xlabel().startswith("time") and any("budget 20 ms" in t.get_text()
                                                          for t in timing.get_legend().get_texts())
    bat = figs["battery.png"].axes[0]
    assert bat.get_ylabel() == "voltage (V)" and any("cutoff 6.6 V" in t.get_text() for t in bat.get_legend().get_texts())
    import matplotlib.pyplot as plt
    for f in figs.values():
        plt.close(f)
    files = plot(known_run["path"], str(tmp_path))
    assert len(files) == 4 and all(os.path.getsize(f) > 10_000 for f in files)


@pytest.mark.realtime   # ScaledClock sleeps on the wall clock: the bound is wall time
def test_replay_rate_is_playback_speed():
    import time
    from spiderbot_rt.logs.replay_sim import ScaledClock
    clock = ScaledClock(4.0)
    t0, w0 = clock.now_ns(), time.monotonic()
    clock.sleep_ns(400_000_000)  # 0.4 s of robot time at 4x
    wall = time.monotonic() - w0
    assert clock.now_ns() - t0 >= 400_000_000 and 0.09 < wall < 0.3
