"""The recorder with its writer in a child process (``logging.writer: process``, the default) against the
in-thread writer: the same simulated run on SimClock gives logs that the ``mcap`` package's own reader
finds message for message equal (topics, counts, schemas, metadata, attachments, decoded JSON); a write
error in the child stops recording, not the robot; the child's CPU placement."""

import dataclasses
import json
import logging
import os
import resource

import pytest

from mcap.reader import make_reader

from spiderbot_rt import runtime
from spiderbot_rt.control.loop import Command
from spiderbot_rt.logs import recorder as recorder_mod
from spiderbot_rt.logs.recorder import Recorder
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import SimClock


class Scripted:
    """vx steps and a yaw command, so /markers changes; the same for both runs."""
    def __init__(self):
        self.loop = None

    def latest(self, now):
        tick = self.loop.tick if self.loop else 0
        if tick < 200:
            return Command(0.0, 0.0, 0.0, source="op", sequence=tick)
        if tick < 300:
            return Command(0.3, 0.0, 0.1, source="op", sequence=tick)
        return Command(-0.2, 0.1, -0.2, source="op", sequence=tick)


def run(config, directory, writers, seconds=8.0):
    """One simulated run observed by a recorder per writer kind: both see the very same records."""
    clock = SimClock()
    world = SimWorld(config, clock)
    recs = [Recorder(config, str(directory / w), clock_ns=clock.now_ns, writer=w) for w in writers]
    commands = Scripted()
    rt = runtime.build(config, clock=clock, world=world, commands=commands, recorder=recs[0], observers=recs[1:])
    commands.loop = rt.loop
    for r in recs:
        r.start(rt)
    try:
        rt.loop.run(duration_s=seconds)
    finally:
        for r in recs:
            r.close()
        rt.close()
        world.close()
    return recs, rt.loop


def read(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [(ch.topic, m.log_time, m.publish_time, json.loads(m.data), sc.name, sc.encoding, sc.data,
                 ch.message_encoding) for sc, ch, m in r.iter_messages(log_time_order=False)]
        f.seek(0)
        summary = make_reader(f).get_summary()
        f.seek(0)
        attachments = sorted((a.name, a.media_type, a.data) for a in make_reader(f).iter_attachments())
        f.seek(0)
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    return msgs, counts, attachments, meta


def test_process_and_thread_writers_give_the_same_log(config, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="spiderbot")  # the daemon logs at INFO: /log has lines
    (rp, rt_), loop = run(config, tmp_path, ("process", "thread"))
    assert rp.mode == "process" and rt_.mode == "thread"
    assert rp.error is None and rt_.error is None and rp.dropped == rt_.dropped == 0
    assert rp.pickled == 0  # the loop's records all took the fast packing
    assert loop.tick > 300
    assert len(rp.files) == len(rt_.files) == 1 and rp.written == rt_.written
    p_msgs, p_counts, p_att, p_meta = read(rp.files[0])
    t_msgs, t_counts, t_att, t_meta = read(rt_.files[0])
    assert p_counts == t_counts and p_counts["/joint_states"] == loop.tick
    assert len(p_msgs) == len(t_msgs) == rp.written
    assert {"/log", "/state", "/markers", "/servo_health", "/tf", "/robot_description"} <= set(p_counts)
    for a, b in zip(p_msgs, t_msgs):
        assert a == b, (a[0], a[3], b[3])
    assert {n for n, _, _ in p_att} == {"policy.onnx", "robot.urdf"} and p_att == t_att
    assert p_meta.keys() == t_meta.keys() and p_meta == t_meta
    assert rp.writer_cpu_ns > 0


def test_a_failing_write_in_the_child_stops_recording_not_the_robot(config, tmp_path):
    # the child inherits a file size limit: its writes past 50 kB fail (EFBIG), as on a full disk
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    real_open = recorder_mod.Recorder._spawn

    def spawn_limited(self, setup):
        resource.setrlimit(resource.RLIMIT_FSIZE, (50_000, hard))
        try:
            return real_open(self, setup)
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    recorder_mod.Recorder._spawn = spawn_limited
    try:
        (rec,), loop = run(config, tmp_path, ("process",), seconds=6.0)
    finally:
        recorder_mod.Recorder._spawn = real_open
    assert rec.mode == "process"
    assert loop.summary()["final_state"] == "SHUTDOWN" and not loop.faults
    assert rec.error and "File too large" in rec.error and "robot unaffected" in rec.error


def test_writer_cpus_are_those_outside_the_daemons_set():
    all_cpus = set(range(os.cpu_count()))
    mine = set(os.sched_getaffinity(0))
    assert set(recorder_mod.writer_cpus()) == all_cpus - mine
    assert recorder_mod.writer_cpus(tuple(all_cpus)) == ()


def test_thread_is_the_fallback_by_config(config, tmp_path):
    cfg = dataclasses.replace(config, logging=dataclasses.replace(config.logging, writer="thread"))
    assert Recorder(cfg, str(tmp_path)).mode == "thread"
    assert Recorder(config, str(tmp_path)).mode == "process"


def test_tickpack_round_trips_records_exactly(monkeypatch):
    import math
    import numpy as np
    from test_foxglove_log import _record
    from spiderbot_rt.control.record import TransitionRecord
    from spiderbot_rt.logs import tickpack
    from spiderbot_rt.robot import geometry as g
    names = g.JOINT_NAMES
    records = [_record(i, 10**9 + i, names, nan=bool(i % 2),
                       transitions=[TransitionRecord(i, 5, "STAND", "RUNNING", "go")] if i == 1 else ())
               for i in range(3)]
    records.append(dataclasses.replace(records[0], observation=None, action=None, command=None))
    records.append(dataclasses.replace(records[0], command_vector=np.array([0.3, 0.0, -0.1])))
    # the per-tick path must cover today's record layout (a field added without it silently costs 2x)
    assert tickpack._SPECIAL
    for special in (True, False):  # the per-tick path and the generic one give the same records
        monkeypatch.setattr(tickpack, "_SPECIAL", special)
        for r in records:
            blob, fast = tickpack.pack((7, r))
            assert fast
            t, back = tickpack.unpack(blob)
            assert t == 7 and repr(back) == repr(r)
            for f in ("observation", "targets", "sent_counts", "command_vector"):
                a, b = getattr(r, f), getattr(back, f)
                assert (a is None and b is None) or (a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True))
    # a numpy scalar where a float was expected: pickled, still exact
    odd = dataclasses.replace(records[0], battery_v=np.float64(7.5))
    blob, fast = tickpack.pack((1, odd))
    assert not fast and type(tickpack.unpack(blob)[1].battery_v) is np.float64
    line = ("log", 3, 2, "hello", "spiderbot", "x.py", 1)
    assert tickpack.unpack(tickpack.pack(line)[0]) == line
    assert math.isnan(tickpack.unpack(tickpack.pack((1, records[1]))[0])[1].battery_v)


@pytest.mark.realtime
def test_the_child_places_itself_on_the_cpus_it_is_given(tmp_path):
    from spiderbot_rt.logs.writer_process import WriterProcess
    cpu = max(os.sched_getaffinity(0))
    w = WriterProcess.open(str(tmp_path / "x.mcap"), [], cpus=(cpu,), nice=7)
    import time
    want_nice = min(19, os.getpriority(os.PRIO_PROCESS, 0) + 7)

    def placed():
        return (set(os.sched_getaffinity(w._proc.pid)) == {cpu} and
                os.getpriority(os.PRIO_PROCESS, w._proc.pid) == want_nice)
    try:
        deadline = time.monotonic() + 10
        while not placed() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert placed()
    finally:
        w.close()


def test_a_writer_process_that_dies_stops_recording_not_the_robot(config, tmp_path):
    import signal
    clock = SimClock()
    world = SimWorld(config, clock)
    rec = Recorder(config, str(tmp_path), clock_ns=clock.now_ns, writer="process")

    class Killer:
        def on_start(self, session):
            pass

        def on_tick(self, record):
            if record.tick == 100:
                os.kill(rec._proc._proc.pid, signal.SIGKILL)

        def on_stop(self, summary):
            pass
    rt = runtime.build(config, clock=clock, world=world, commands=Scripted(), recorder=rec, observers=[Killer()])
    rec.start(rt)
    try:
        rt.loop.run(duration_s=8.0)
    finally:
        rec.close()
        rt.close()
        world.close()
    assert rt.loop.summary()["final_state"] == "SHUTDOWN" and not rt.loop.faults
    assert rec.error and "writer process" in rec.error and rec.dropped > 0


def test_a_writer_process_that_cannot_start_falls_back_to_the_thread(config, tmp_path, monkeypatch):
    from spiderbot_rt.logs import writer_process

    def refuse(*a, **k):
        raise writer_process.WriterError("cannot start the MCAP writer process: test")
    monkeypatch.setattr(writer_process.WriterProcess, "open", refuse)
    (rec,), loop = run(config, tmp_path, ("process",), seconds=4.0)
    assert rec.mode == "thread" and rec.error is None and len(rec.files) == 1
    assert read(rec.files[0])[1]["/timing"] == loop.tick
