"""``run --sim --live``: an independent Foxglove WebSocket client (tests/foxglove_check.py, written from the
ws-protocol spec, no project code) subscribes to every channel of a running daemon and checks rates and
schemas."""

import asyncio
import json
import os
import re
import subprocess
import sys
import time

import pytest

from foxglove_check import WsClient, check_foxglove, validate

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the configured rates (spiderbot_rt.live.server.DEFAULT_RATES), restated: the test checks the server
RATES = {"/joint_states": 50 / 3, "/tf": 50 / 3, "/imu": 10.0, "/markers": 10.0, "/command": 10.0, "/timing": 10.0,
         "/servo_health": 2.0}
FOXGLOVE = {"/joint_states": "foxglove.JointStates", "/tf": "foxglove.FrameTransforms",
            "/markers": "foxglove.SceneUpdate", "/log": "foxglove.Log"}
LISTEN_S = 4.0


def _start(tmp_path):
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--live", "--live-port", "0",
                             "--duration", "14", "--vx", "0.2", "--no-teleop", "--no-log", "--quiet"],
                            cwd=str(tmp_path), env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"live view: ws://127\.0\.0\.1:(\d+)", line)
        if m:
            return proc, int(m.group(1)), lines
    proc.kill()
    pytest.fail("no live view line:\n" + "".join(lines))


async def _session(port):
    async with WsClient(f"ws://127.0.0.1:{port}") as c:
        topics = list(RATES) + ["/state", "/log", "/robot_description"]
        await c.wait_for_channels(topics)
        assert c.server_info and c.server_info["name"] == "spiderbot"
        await c.subscribe(topics)
        # wait for RUNNING (the stand-up takes ~3 s), then count
        warm = await c.messages(4.5)
        got = await c.messages(LISTEN_S)
        return c, warm, got


def test_run_sim_live_serves_every_channel_at_its_rate_with_valid_schemas(tmp_path):
    proc, port, lines = _start(tmp_path)
    try:
        client, warm, got = asyncio.run(_session(port))
    finally:
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]
    counts = {}
    for ch, log_time, payload in warm + got:
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        schema = json.loads(ch["schema"])
        assert schema["title"] == ch["schemaName"]
        msg = json.loads(payload)  # strict JSON: Python's parser accepts NaN, so look for it
        assert "NaN" not in payload.decode() and "Infinity" not in payload.decode()
        validate(msg, schema)
        if ch["topic"] in FOXGLOVE:
            assert ch["schemaName"] == FOXGLOVE[ch["topic"]]
            check_foxglove(ch["schemaName"], msg)
    for ch, _, _ in got:
        counts[ch["topic"]] = counts.get(ch["topic"], 0) + 1
    for topic, hz in RATES.items():
        rate = counts.get(topic, 0) / LISTEN_S
        assert 0.6 * hz <= rate <= 1.3 * hz, f"{topic}: {rate:.1f} Hz, configured {hz} Hz ({counts})"
    all_msgs = {ch["topic"]: json.loads(p) for ch, _, p in warm + got}
    js = all_msgs["/joint_states"]
    assert [j["name"] for j in js["joints"]][:2] == ["FL_coxa", "FL_femur"] and len(js["joints"]) == 12
    frames = {t["child_frame_id"] for t in all_msgs["/tf"]["transforms"]}
    assert {"base", "FL_coxa", "FL_femur", "FL_tibia", "FL_foot", "RR_foot"} <= frames
    assert "<robot" in all_msgs["/robot_description"]["data"]
    states = [json.loads(p)["to"] for ch, _, p in warm + got if ch["topic"] == "/state"]
    assert "RUNNING" in states
    assert any(ch["topic"] == "/log" for ch, _, _ in warm + got)


def test_on_tick_only_queues_and_nothing_is_encoded_without_a_subscriber():
    from spiderbot_rt.control.record import SessionInfo
    from spiderbot_rt.live.server import LiveServer
    from spiderbot_rt.robot import geometry as g
    from test_foxglove_log import _record
    session = SessionInfo(robot="spiderbot", joint_names=g.JOINT_NAMES, rate_hz=50.0, observation_terms={},
                          policy_metadata={}, policy_file="", policy_sha256="", simulated=True, software_version="")
    live = LiveServer("127.0.0.1", 0, queue_size=8)
    live.listen()
    try:
        live.on_start(session)
        live._stop.set()
        live._thread.join()  # publish by hand below
        records = [_record(i, 10**9 + i, g.JOINT_NAMES) for i in range(20)]
        for r in records:
            live.on_tick(r)
        assert len(live.queue) == 8 and live.queue[-1] is records[-1]  # bounded, newest kept, by reference
        live._publish_pending()
        assert live.received == 8 and set(live.published) <= {"/robot_description"}
    finally:
        live.close()
