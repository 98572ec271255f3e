"""MCAP session logs: per-tick channels, crash recovery, replay of the policy."""

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import recorded_run
from spiderbot_rt import runtime
from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.logs import replay
from spiderbot_rt.logs.recorder import Recorder
from spiderbot_rt.logs.schemas import PER_TICK


def record_run(config, clock, world, tmp_path, seconds):
    rt, path = recorded_run(config, clock, world, tmp_path, seconds)
    return rt.loop, path


def test_message_counts_match_tick_count(config, clock, world, tmp_path):
    loop, path = record_run(config, clock, world, tmp_path, 6.0)
    assert path and os.path.exists(path)
    info = replay.info(path)
    for topic in PER_TICK:
        assert info["messages"][topic] == loop.tick, topic
    assert info["messages"]["/state"] == len(loop.transitions)
    assert [s["to"] for s in info["states"]] == ["IMU_CALIBRATION", "STANDUP", "STAND", "RUNNING", "SHUTDOWN"]
    assert info["messages"]["/servo_health"] >= loop.tick // 10 - 1
    meta = replay.metadata(path)
    assert "joint_names" in meta["policy"] and "yaml" in meta["config"]
    js = next(m for _, _, m in replay.iter_json(path, ["/joint_states"]))
    assert set(js) == {"timestamp", "joints"} and len(js["joints"]) == 12
    assert set(js["joints"][0]) == {"name", "position", "velocity", "effort"}
    raw = next(m for _, _, m in replay.iter_json(path, ["/joint_raw"]))
    assert len(raw["name"]) == len(raw["counts"]) == len(raw["responded"]) == 12


def test_replay_policy_zero_divergence_and_perturbed_nonzero(config, clock, world, tmp_path):
    loop, path = record_run(config, clock, world, tmp_path, 5.0)
    same = replay.policy_divergence(path, runtime.load_policy(config))
    assert same["steps"] > 50 and same["overall_max"] < 1e-5

    import onnx
    from onnx import numpy_helper
    model = onnx.load(runtime.resolve_policy_path(config))
    for init in model.graph.initializer:
        if init.name == "femur_gain":
            arr = numpy_helper.to_array(init).copy() * 1.1
            init.CopyFrom(numpy_helper.from_array(arr, init.name))
    perturbed = tmp_path / "perturbed.onnx"
    onnx.save(model, str(perturbed))
    diff = replay.policy_divergence(path, runtime.load_policy(config, str(perturbed)))
    assert diff["overall_max"] > 0.01
    assert diff["max_abs"]["FL_femur"] > 0.01 and diff["max_abs"]["FL_coxa"] < 1e-5


def test_export_csv(config, clock, world, tmp_path):
    _, path = record_run(config, clock, world, tmp_path, 4.0)
    files = replay.export_csv(path, str(tmp_path / "csv"), ["/command", "/timing"])
    assert len(files) == 2 and all(os.path.getsize(f) > 100 for f in files)


WRITER = r"""
import sys, time
from spiderbot_rt.robot.config import load_config
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt import runtime
from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.logs.recorder import Recorder
from spiderbot_rt.timebase import SimClock
cfg = load_config(sys.argv[1])
clock = SimClock()
world = SimWorld(cfg, clock)
rec = Recorder(cfg, sys.argv[2], clock_ns=clock.now_ns, writer=sys.argv[3])
rt = runtime.build(cfg, clock=clock, world=world, commands=FixedCommand(Command(source="t")), recorder=rec)
rec.start(rt)
loop = rt.loop
loop.start()
while True:
    loop.next_tick()
    if loop.tick % 50 == 0:
        while rec.pending():
            time.sleep(0.001)   # let the writer catch up, so the file reflects the simulated time
        print(loop.tick, flush=True)
"""


@pytest.mark.realtime
@pytest.mark.parametrize("writer, kill", [("thread", "daemon"), ("process", "all"), ("process", "daemon")])
def test_sigkilled_run_is_recovered_losing_at_most_a_second(tmp_path, writer, kill):
    """SIGKILL of everything (the thread writer's process; the daemon and its writer process together, as
    a power cut): the unfinished file is recovered, at most flush_s lost. SIGKILL of the daemon alone:
    its writer process sees the pipe end and finishes the file."""
    from conftest import CONFIG
    proc = subprocess.Popen([sys.executable, "-c", WRITER, CONFIG, str(tmp_path), writer], stdout=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        last = 0
        while last < 400:  # 8 s of simulated running
            last = int(proc.stdout.readline())
        time.sleep(0.2)
        if kill == "all":
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    files = [f for f in os.listdir(tmp_path) if f.endswith(".mcap")]
    src = os.path.join(tmp_path, files[0])
    if writer == "process" and kill == "daemon":
        deadline = time.monotonic() + 20
        while True:  # the orphaned writer finishes the file on its own
            try:
                info = replay.info(src)
                break
            except Exception:
                assert time.monotonic() < deadline
                time.sleep(0.2)
        assert info["messages"]["/timing"] >= last - 1
        return
    with pytest.raises(Exception):
        replay.info(src)  # unfinished: the indexed reader cannot open it
    out = replay.recover(src, str(tmp_path / "recovered.mcap"))
    info = replay.info(out["output"])
    kept = info["messages"]["/timing"]
    assert kept >= last - 50 - 1  # at most one second (50 ticks) lost


def test_replay_sim_reproduces_the_logged_commands(config, clock, world, tmp_path):
    from spiderbot_rt.control.loop import Command
    from spiderbot_rt.daemon import replay_sim
    rec = Recorder(config, str(tmp_path / "orig"), clock_ns=clock.now_ns)

    class Scripted:
        """vx steps 0 -> 0.3 -> -0.2 and a yaw command: a log worth replaying"""
        def latest(self, now):
            tick = rt.loop.tick
            if tick < 250:
                return Command(0.0, 0.0, 0.0, source="op", sequence=tick)
            if tick < 400:
                return Command(0.3, 0.0, 0.1, source="op", sequence=tick)
            return Command(-0.2, 0.1, -0.2, source="op", sequence=tick)
    rt = runtime.build(config, clock=clock, world=world, commands=Scripted(), recorder=rec)
    rec.start(rt)
    try:
        rt.loop.run(duration_s=9.0)
    finally:
        original = rec.close()
        rt.close()
    world.close()
    out = replay_sim(config, original, record_dir=str(tmp_path / "replayed"))
    assert out["final_state"] == "SHUTDOWN" and not out["faults"]

    def commands(path):
        return [(m["vx"], m["vy"], m["wz"], m["mode"]) for _, _, m in replay.iter_json(path, ["/command"])]
    a, b = commands(original), commands(out["log"])
    n = min(len(a), len(b))
    assert n > 400 and a[:n] == b[:n]


def test_rotation_by_duration(config, clock, world, tmp_path):
    import dataclasses
    cfg = dataclasses.replace(config, logging=dataclasses.replace(config.logging, rotate_s=2.0))
    loop, paths = record_run(cfg, clock, world, tmp_path, 5.0)
    files = paths.split(", ")
    assert len(files) >= 3
    total = sum(replay.info(f)["messages"].get("/timing", 0) for f in files)
    assert total == loop.tick  # nothing lost across the rotations


def test_full_disk_stops_recording_but_not_the_robot(config, clock, world, tmp_path, monkeypatch):
    """The in-thread writer (tests/test_writer_process_recorder.py fails real writes in the process one)."""
    import errno
    from spiderbot_rt.logs.recorder import McapSink
    rec = Recorder(config, str(tmp_path), clock_ns=clock.now_ns, writer="thread")
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3, source="t")),
                       recorder=rec)
    rec.start(rt)
    real_encode = McapSink._encode
    calls = {"n": 0}

    def disk_full(self, item):
        calls["n"] += 1
        if calls["n"] > 200:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_encode(self, item)
    monkeypatch.setattr(McapSink, "_encode", disk_full)
    try:
        rt.loop.run(duration_s=4.0)
    finally:
        rec.close()
        rt.close()
    assert rt.loop.summary()["final_state"] == "SHUTDOWN" and not rt.loop.faults
    assert rec.error and "No space left on device" in rec.error


def test_plots_written(config, clock, world, tmp_path):
    pytest.importorskip("matplotlib")
    from spiderbot_rt.logs.plots import plot
    _, path = record_run(config, clock, world, tmp_path, 5.0)
    files = plot(path, str(tmp_path / "png"))
    assert {os.path.basename(f) for f in files} == {"command.png", "joints.png", "lateness.png", "battery.png"}
    assert all(os.path.getsize(f) > 5000 for f in files)


def test_log_cli_recover_and_info(config, clock, world, tmp_path):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    _, path = record_run(config, clock, world, tmp_path, 4.0)
    r = CliRunner().invoke(main, ["replay", "info", path])
    assert r.exit_code == 0 and "IMU_CALIBRATION -> STANDUP" in r.output
    r = CliRunner().invoke(main, ["log", "recover", path, "-o", str(tmp_path / "copy.mcap")])
    assert r.exit_code == 0 and "messages" in r.output


def test_servo_health_log_carries_every_servo_femurs_included(config, clock, world, tmp_path):
    """Issue 14 item 5: the ST3215 femurs (on buses shared with SC15s) report voltage and current."""
    loop, path = record_run(config, clock, world, tmp_path, 5.0)
    msgs = [m for _, _, m in replay.iter_json(path, ["/servo_health"])]
    last = msgs[-1]["joints"]
    for name, h in last.items():
        assert h["voltage"] is not None and h["read_tick"] > 0, name
        assert h["torque_enable"] in (0, 1), name
        if name.endswith("femur"):
            assert h["current_a"] is not None, name
        else:
            assert h["current_a"] is None, name  # the SC15 has no current register
    femur_voltages = sum(1 for m in msgs for n, h in m["joints"].items() if n.endswith("femur") and h["voltage"])
    assert femur_voltages >= len(msgs) * 6 // 2


def _tick_snapshot(record):
    return {"tick": record.tick, "targets": None if record.targets is None else record.targets.copy()}


def _tick_message(value, t_ns):
    if value["targets"] is None:
        return None   # encode may skip a tick
    return {"tick": value["tick"], "first_target": float(value["targets"][0])}


def test_extra_source_logs_a_value_taken_in_on_tick(config, clock, world, tmp_path):
    """Recorder.extra_source (what a physics run's ground truth uses): fn runs on the loop's thread with
    the record, its value is encoded in the writer thread on its own channel, every N ticks; a channel
    of the recorder's own may only be reused with its own schema."""
    rec = Recorder(config, str(tmp_path), clock_ns=clock.now_ns)
    seen = []

    def fn(record):
        seen.append(record.tick)
        return _tick_snapshot(record)

    schema = {"title": "test.Extra", "type": "object", "properties": {"tick": {"type": "integer"}}}
    rec.extra_source("/test/extra", schema, fn, _tick_message, every_ticks=3)
    with pytest.raises(ValueError, match="another schema"):
        rec.extra_source("/tf", schema, fn, _tick_message)
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3, source="t")),
                       recorder=rec)
    assert rt.ground_truth is None   # a kinematic world has no ground truth
    rec.start(rt)
    try:
        rt.loop.run(duration_s=4.0)
    finally:
        path = rec.close()
        rt.close()
    assert seen and all(t % 3 == 0 for t in seen) and len(seen) == (rt.loop.tick + 2) // 3
    got = [m for _, _, m in replay.iter_json(path, ["/test/extra"])]
    timing = [m for _, _, m in replay.iter_json(path, ["/timing"])]
    targets = [m for _, _, m in replay.iter_json(path, ["/targets"])]
    written = {tm["tick"] for tm, tg in zip(timing, targets) if tg["position"] is not None}
    assert got and [m["tick"] for m in got] == sorted(t for t in seen if t in written)
    assert replay.info(path)["messages"]["/test/extra"] == len(got)
