"""The MCAP log in Foxglove's schemas: read back with the ``mcap`` package's own reader (not the project's
replay code) and checked against Foxglove's published definitions (tests/foxglove_check.py); the
recorder fed hand-built tick records; the robot model's kinematics against robot/geometry.py."""

import json
import logging
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import recorded_run
from foxglove_check import check_foxglove, validate
from spiderbot_rt.control.loop import Command
from spiderbot_rt.control.record import SessionInfo, TickRecord, TransitionRecord, frozen
from spiderbot_rt.imu.mpu6050 import ImuReading
from spiderbot_rt.logs.recorder import Recorder
from spiderbot_rt.robot import geometry as g
from spiderbot_rt.robot.hardware import JointHealth, RobotState
from spiderbot_rt.robot.model import RobotModel

FOXGLOVE = {"/joint_states": "foxglove.JointStates", "/tf": "foxglove.FrameTransforms",
            "/markers": "foxglove.SceneUpdate", "/log": "foxglove.Log"}


def read_all(path):
    """{topic: [message dict]}, schemas by topic, attachments, metadata: the mcap reader only."""
    msgs, schemas = {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            text = message.data.decode()
            assert "NaN" not in text and "Infinity" not in text, (channel.topic, text[:200])
            msgs.setdefault(channel.topic, []).append(json.loads(text))
            schemas[channel.topic] = (schema.name, schema.encoding, json.loads(schema.data), channel.message_encoding)
        f.seek(0)
        summary = make_reader(f).get_summary()
        registered = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        f.seek(0)
        attachments = {a.name: a.data for a in make_reader(f).iter_attachments()}
        f.seek(0)
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return msgs, schemas, attachments, metadata, registered


def check_log(path):
    msgs, schemas, attachments, metadata, registered = read_all(path)
    for topic, (name, encoding, schema, msg_encoding) in schemas.items():
        assert encoding == "jsonschema" and msg_encoding == "json" and schema["title"] == name
        if topic in FOXGLOVE:
            assert name == FOXGLOVE[topic]
        for m in msgs[topic]:
            validate(m, schema)
            if name.startswith("foxglove."):
                check_foxglove(name, m)
    assert all(registered[t] == name for t, name in FOXGLOVE.items())
    assert metadata["format"]["version"] == "2"
    assert b"<robot" in attachments["robot.urdf"]
    assert msgs["/robot_description"][0]["data"] == attachments["robot.urdf"].decode()
    return msgs


def test_simulated_run_log_is_foxglove_readable(config, clock, world, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="spiderbot")  # the daemon logs at INFO; a test has no config
    rt, path = recorded_run(config, clock, world, tmp_path, 6.0)
    msgs = check_log(path)
    ticks = rt.loop.tick
    assert len(msgs["/joint_states"]) == ticks and len(msgs["/tf"]) == (ticks + 1) // 2
    assert 2 <= len(msgs["/markers"]) <= ticks // 50 + 4  # on change and once a second
    js = msgs["/joint_states"][-1]
    assert [j["name"] for j in js["joints"]] == list(rt.robot.names)
    assert all({"position", "velocity", "effort"} <= set(j) for j in js["joints"])
    # /tf: world -> base, then base -> coxa -> femur -> tibia -> foot for every leg
    tf = msgs["/tf"][-1]["transforms"]
    pairs = {(t["parent_frame_id"], t["child_frame_id"]) for t in tf}
    assert ("world", "base") in pairs
    for leg in g.LEGS:
        assert {("base", f"{leg}_coxa"), (f"{leg}_coxa", f"{leg}_femur"), (f"{leg}_femur", f"{leg}_tibia"),
                (f"{leg}_tibia", f"{leg}_foot")} <= pairs
    # the femur transform carries the femur angle measured in the same tick
    same = next(m for m in msgs["/joint_states"] if m["timestamp"] == msgs["/tf"][-1]["transforms"][0]["timestamp"])
    pos = {j["name"]: j["position"] for j in same["joints"]}
    femur = next(t for t in tf if t["child_frame_id"] == "FL_femur")["rotation"]
    assert abs(2 * math.atan2(-femur["y"], femur["w"]) - pos["FL_femur"]) < 1e-4
    arrow = msgs["/markers"][-1]["entities"][0]["arrows"][0]
    assert abs(arrow["shaft_length"] - 0.3) < 1e-6
    assert [m["to"] for m in msgs["/state"]] == ["IMU_CALIBRATION", "STANDUP", "STAND", "RUNNING", "SHUTDOWN"]
    assert any(m["level"] == 2 for m in msgs["/log"])


def _record(tick, t_ns, names, nan=False, transitions=()):
    n = len(names)
    bad = float("nan") if nan else 0.1
    imu = ImuReading(t_ns, frozen(np.array([0.0, bad, 0.0])), frozen(np.array([0.0, 0.0, 9.81])),
                     frozen(np.array([0.0, -math.sin(0.2), -math.cos(0.2)])), bad, 4, True, "")
    pos = np.full(n, 0.2)
    if nan:
        pos[3] = float("nan")
    health = {nm: JointHealth(load=bad, voltage=bad) for nm in names}
    js = RobotState(t_ns, frozen(pos), frozen(np.zeros(n)), frozen(np.arange(n)), frozen(np.ones(n, bool)),
                    frozen(np.zeros(n, int)), health)
    return TickRecord(tick=tick, scheduled_ns=t_ns - 1000, t_ns=t_ns, wall_ns=t_ns, state="RUNNING", torque_on=True,
                      faults=(), transitions=tuple(transitions), imu=imu, joints=js, battery_v=bad,
                      command=Command(0.1, 0.0, 0.2, source="hand"), observation=frozen(np.full(4, bad)),
                      action=frozen(np.zeros(n)), targets=frozen(np.full(n, 0.2)), sent_counts=frozen(np.arange(n)),
                      phases_ns={"imu": 100, "policy": 2000}, inference_ns=2000, overruns=0)


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_recorder_consumes_hand_built_records_and_writes_strict_json(config, tmp_path, writer):
    names = g.JOINT_NAMES
    session = SessionInfo(robot="spiderbot", joint_names=names, rate_hz=50.0, observation_terms={"x": [0, 4]},
                          policy_metadata={"k": "v"}, policy_file="p.onnx", policy_sha256="", simulated=True,
                          software_version="t")
    rec = Recorder(config, str(tmp_path), clock_ns=iter(range(10**9, 2 * 10**9, 20_000_000)).__next__,
                   writer=writer)
    rec.on_start(session)
    records = [_record(i, 10**9 + i * 20_000_000, names, nan=(i % 2 == 1),
                       transitions=[TransitionRecord(i, 0, "STAND", "RUNNING", "go")] if i == 3 else ())
               for i in range(20)]
    for r in records:
        rec.on_tick(r)
    if writer == "thread":  # handed over by reference (the arrays are not copied)
        assert rec.queue and rec.queue[-1][1].observation is records[-1].observation
    else:
        assert rec.mode == "process" and rec.pickled == 0
    rec.on_stop({})
    path = rec.close()
    msgs = check_log(path)
    assert len(msgs["/joint_states"]) == 20 and [m["to"] for m in msgs["/state"]] == ["RUNNING"]
    odd = msgs["/joint_states"][1]["joints"]
    assert "position" not in odd[3] and "effort" not in odd[0]   # unknown: left out (optional fields)
    assert msgs["/imu"][1]["temperature"] is None and msgs["/imu"][1]["gyro"][1] is None  # null in our own
    assert msgs["/timing"][1]["battery_v"] is None and msgs["/timing"][0]["lateness_ms"] == 0.001
    # world -> base from the attitude: gravity (0, -sin, -cos) in the body is 0.2 rad of roll (left side up)
    q = msgs["/tf"][0]["transforms"][0]["rotation"]
    assert abs(2 * math.atan2(q["x"], q["w"]) - 0.2) < 1e-5


def test_model_kinematics_and_urdf_come_from_geometry():
    import xml.etree.ElementTree as ET
    names = list(g.JOINT_NAMES)
    model = RobotModel(names)
    q = np.random.default_rng(1).uniform(-0.6, 0.6, len(names))
    poses = model.frame_poses(q)
    for leg in g.LEGS:
        ref = g.leg_frames(leg, q[names.index(f"{leg}_coxa")], q[names.index(f"{leg}_femur")])
        for a, b in (("coxa", "coxa"), ("femur", "femur"), ("knee", "tibia")):
            assert np.allclose(ref[a], poses[f"{leg}_{b}"], atol=1e-9)
        assert np.allclose(ref["foot"][:3, 3], poses[f"{leg}_foot"][:3, 3], atol=1e-9)
    root = ET.fromstring(model.urdf)
    joints = {j.get("name"): j for j in root.iter("joint")}
    assert {f"{leg}_{p}" for leg in g.LEGS for p in ("coxa", "femur", "tibia", "foot")} == set(joints)
    assert joints["FL_tibia"].find("mimic").get("joint") == "FL_femur"
    assert len(list(root.iter("link"))) == 1 + 4 * len(g.LEGS)


def test_shipped_layout_uses_existing_channels_and_fields():
    import os
    import re
    from spiderbot_rt.logs.schemas import SCHEMAS
    path = os.path.join(os.path.dirname(g.__file__), "..", "data", "foxglove_layout.json")
    text = open(path).read()
    layout = json.loads(text)
    assert layout["content"]["type"] == "split"
    paths = re.findall(r'"value": "(/[^"]+)"', text)
    assert len(paths) >= 12
    for p in paths:
        topic, field = re.match(r"(/\w+)\.(\w+)", p).groups()
        assert field in SCHEMAS[topic]["properties"], p
    names = set(re.findall(r'name==\\"(\w+)\\"', text))
    assert names == set(g.JOINT_NAMES)
    assert '"topic": "/robot_description"' in text and '"panelType": "ThreeDee"' in text
