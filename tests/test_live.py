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
                             "--duration", "14", "--vx", "0.2", "--no-teleop", "--log-dir", str(tmp_path / "logs"), "--quiet"],
                            cwd=str(tmp_path), env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"live view: ws://127\.0\.0\.1:(\d+).*process (\d+)", line)
        if m:
            return proc, int(m.group(1)), int(m.group(2)), lines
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


@pytest.mark.realtime   # run --sim --live: the daemon and its live process in real time
def test_run_sim_live_serves_every_channel_at_its_rate_with_valid_schemas_and_outlives_its_live_process(tmp_path):
    """The daemon as a user runs it (with its MCAP recorder: the two share each tick's packed blob). After
    the client's session the live process is SIGKILLed: the robot walks on to the end of the run, and
    the daemon says so in one line."""
    import signal
    proc, port, child, lines = _start(tmp_path)
    try:
        client, warm, got = asyncio.run(_session(port))
        os.kill(child, signal.SIGKILL)
        killed_at = time.monotonic()
    finally:
        out, err = proc.communicate(timeout=60)
    err = "".join(lines) + err
    assert proc.returncode == 0, err[-2000:]
    assert time.monotonic() - killed_at > 1.0  # the run went on after the kill (14 s in all)
    assert "RUNNING -> SHUTDOWN: stop requested" in err and "final state SHUTDOWN after" in out, err[-2000:]
    assert not re.search(r"RUNNING -> (FAULT|ESTOP)", err)
    died = [ln for ln in err.splitlines() if "live view process" in ln]
    assert len(died) == 1 and died[0].startswith("ERROR") and f"process {child} failed" in died[0], err[-2000:]
    assert os.listdir(tmp_path / "logs")  # the recorder wrote its log beside it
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


def _session_info():
    from spiderbot_rt.control.record import SessionInfo
    from spiderbot_rt.robot import geometry as g
    return SessionInfo(robot="spiderbot", joint_names=g.JOINT_NAMES, rate_hz=50.0, observation_terms={},
                       policy_metadata={}, policy_file="", policy_sha256="", simulated=True, software_version="")


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")  # a zombie has exited
    except OSError:
        return True


@pytest.mark.realtime   # the live child process and a WebSocket client, on the wall clock
def test_live_process_gets_only_what_it_can_use_serves_extras_and_its_death_never_reaches_the_loop(caplog):
    """In process: real records into a real LiveServer, its real child, a real client. Without a
    subscriber only transitions cross the pipe; with one, every due tick does (with an extra source's
    value, encoded in the child); a SIGKILLed child is one error line, later records are dropped and
    counted, and on_tick never raises."""
    import functools
    import signal
    import threading
    import types
    from spiderbot_rt.control.record import TransitionRecord
    from spiderbot_rt.live.server import LiveServer
    from spiderbot_rt.logs import encoding, schemas
    from spiderbot_rt.robot import geometry as g
    from test_foxglove_log import _record
    live = LiveServer("127.0.0.1", 0)
    contacts = functools.partial(encoding.contact_markers, foot_names=("FL", "FR"))
    live.extra_source(schemas.CONTACTS_TOPIC, schemas.SCENE_UPDATE, lambda r: types.SimpleNamespace(
        foot_contact=(r.tick % 2 == 0, True)), contacts)
    live.listen()
    ticks = iter(range(10**6))

    def feed(n, transitions=()):
        for _ in range(n):
            live.on_tick(_record(next(ticks), time.time_ns(), g.JOINT_NAMES, transitions=transitions))
            time.sleep(0.02)

    try:
        live.on_start(_session_info())
        feed(30)
        assert live.sent == 0 and not live.subscribed  # nobody watches: nothing but transitions is sent
        feed(1, transitions=[TransitionRecord(30, 0, "STANDUP", "RUNNING", "stood up")])
        assert live.sent == 1

        async def watch():
            async with WsClient(f"ws://127.0.0.1:{live.port}") as c:
                await c.wait_for_channels(["/joint_states", "/sim/contacts"])
                await c.subscribe(["/joint_states", "/sim/contacts"])
                feeder = threading.Thread(target=feed, args=(100,))
                feeder.start()
                got = await c.messages(2.5)
                feeder.join()
                return got
        got = asyncio.run(watch())
        assert live.subscribed and live.dropped == 0 and live.sent > 25
        topics = [ch["topic"] for ch, _, _ in got]
        assert topics.count("/joint_states") >= 20 and topics.count("/sim/contacts") >= 10, topics
        for ch, _, payload in got:
            validate(json.loads(payload), json.loads(ch["schema"]))
        spheres = [json.loads(p) for ch, _, p in got if ch["topic"] == "/sim/contacts"][-1]["entities"]
        assert [e["id"] for e in spheres] == ["contact/FL", "contact/FR"]

        caplog.clear()
        os.kill(live.pid, signal.SIGKILL)
        deadline = time.monotonic() + 5
        while not _gone(live.pid) and time.monotonic() < deadline:
            time.sleep(0.02)
        sent = live.sent
        feed(40)  # the loop goes on: no exception, nothing more sent, the due ticks counted as dropped
        assert live.sent == sent and live.dropped >= 10
        errors = [r for r in caplog.records if r.levelname == "ERROR" and r.name == "spiderbot.live"]
        assert len(errors) == 1 and "live view process" in errors[0].getMessage(), caplog.text
    finally:
        live.close()


def test_busy_port_is_one_clear_error_before_the_robot_starts(tmp_path):
    import socket
    from spiderbot_rt.live.server import LiveError, LiveServer
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(LiveError, match=f"127.0.0.1:{port}.*in use") as e:
            LiveServer("127.0.0.1", port).listen()
        assert "\n" not in str(e.value)
        env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
        r = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--live", "--live-port",
                            str(port), "--no-teleop", "--no-log", "--duration", "5"], cwd=str(tmp_path), env=env,
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"live server on 127.0.0.1:{port}" in lines[0], r.stderr


@pytest.mark.realtime   # a child process's exit, waited for on the wall clock
def test_live_process_exits_when_the_daemon_dies():
    script = ("import sys, time\nfrom spiderbot_rt.live.server import LiveServer\n"
              "live = LiveServer('127.0.0.1', 0)\nlive.listen()\nprint(live.pid, flush=True)\ntime.sleep(60)\n")
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    daemon = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, text=True)
    try:
        pid = int(daemon.stdout.readline())
        assert not _gone(pid)
        daemon.kill()  # SIGKILL: no close(), no atexit; only the pipe's end tells the child
        daemon.wait()
        deadline = time.monotonic() + 5
        while not _gone(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(pid), "the live process outlived the daemon"
    finally:
        daemon.kill()


def test_a_tick_is_packed_once_for_the_recorder_and_the_live_view():
    from spiderbot_rt.logs import tickpack
    from spiderbot_rt.robot import geometry as g
    from test_foxglove_log import _record
    r = _record(7, 10**9, g.JOINT_NAMES)
    first = tickpack.packed((5, r))           # the recorder (first among the observers)
    assert first == tickpack.pack((5, r))     # exactly its blob as before
    assert tickpack.packed((0, r), any_time=True) is first   # the live view: the same bytes, not packed again
    again = tickpack.packed((6, r))           # another time stamp: packed anew, never a stale stamp
    assert again is not first and tickpack.unpack(again[0])[0] == 6
    other = _record(8, 10**9, g.JOINT_NAMES)
    assert tickpack.unpack(tickpack.packed((0, other), any_time=True)[0])[1].tick == 8


@pytest.mark.realtime   # a live child stopped (SIGSTOP) for wall-clock time
def test_a_stalled_live_process_costs_the_loop_drops_never_a_wait():
    """SIGSTOP the live process (as a starved or hung one): the pipe and the pending buffer fill, later
    records are dropped and counted, on_tick stays fast; after SIGCONT it is served again and closes."""
    import signal
    from spiderbot_rt.live.server import LiveServer
    from spiderbot_rt.robot import geometry as g
    from test_foxglove_log import _record
    live = LiveServer("127.0.0.1", 0, max_pending_bytes=16 * 1024)
    live.listen()
    try:
        live.on_start(_session_info())
        time.sleep(0.3)
        live._poll()  # its first status lines (nobody subscribed) are read now, before it stops
        os.kill(live.pid, signal.SIGSTOP)
        live.subscribed = True  # as if a viewer had subscribed just before the stall
        records = [_record(i * 3, time.time_ns(), g.JOINT_NAMES) for i in range(1500)]  # each one due
        slowest = 0.0
        for r in records:
            t = time.perf_counter()
            live.on_tick(r)
            slowest = max(slowest, time.perf_counter() - t)
        assert live.dropped > 0 and live.sent + live.dropped == len(records), (live.sent, live.dropped)
        assert slowest < 0.05, f"on_tick took {slowest * 1e3:.1f} ms"  # never waits on the pipe
        assert live.error is None  # stalled is not dead
        os.kill(live.pid, signal.SIGCONT)
    finally:
        os.kill(live.pid, signal.SIGCONT)
        live.close()
    assert live.child_status.get("final") and live.child_status["received"] == live.sent


# -- from the start: a viewer who connects while the robot calibrates its IMU, or waits latched ----------------

EARLY = ["/robot_description", "/state", "/log", "/imu", "/tf", "/joint_states"]


def _start_with(tmp_path, config_text: str, state_dir, duration: str):
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(config_text)
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "SPIDERBOT_STATE_DIR": str(state_dir)}
    proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--live", "--live-port", "0",
                             "--duration", duration, "--no-teleop", "--no-log", "--quiet", "--config", str(cfg)],
                            cwd=str(tmp_path), env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 60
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


async def _early_session(port, seconds):
    async with WsClient(f"ws://127.0.0.1:{port}") as c:
        await c.wait_for_channels(EARLY, timeout=10)
        await c.subscribe(set(EARLY))
        return c, await c.messages(seconds)


@pytest.mark.realtime   # run --sim --live in real time, a client during its calibration
def test_a_viewer_connecting_during_the_imu_calibration_sees_the_robot_and_why_it_waits(tmp_path):
    """The IMU calibration made long (imu.bias_seconds 8): the client connects during it. Every channel is
    advertised already (IMU included), the robot model is served, and the log lines say what the daemon
    is doing, before the first tick record (no /tf, /joint_states or /imu yet: nothing is measured)."""
    from conftest import CONFIG
    text = open(CONFIG).read().replace("bias_seconds: 1.0", "bias_seconds: 8.0")
    proc, port, lines = _start_with(tmp_path, text, tmp_path / "state", "3")
    try:
        client, got = asyncio.run(_early_session(port, 2.0))
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=60)
    topics = {ch["topic"] for ch in client.channels.values()}
    assert set(EARLY) | {"/timing", "/command", "/servo_health", "/markers"} <= topics
    seen = {ch["topic"] for ch, _, _ in got}
    assert "/robot_description" in seen, seen
    assert "<robot" in next(json.loads(p)["data"] for ch, _, p in got if ch["topic"] == "/robot_description")
    logs = [json.loads(p)["message"] for ch, _, p in got if ch["topic"] == "/log"]
    assert any("INIT -> IMU_CALIBRATION" in m for m in logs), logs
    assert not seen & {"/tf", "/joint_states", "/imu"}, "a tick record before the calibration ended?"
    assert "IMU_CALIBRATION -> STANDUP" not in "".join(lines) + err  # it was still calibrating
    assert "stop requested during IMU calibration" in err, err[-1500:]


@pytest.mark.realtime   # run --sim --live in real time, a client while latched
def test_a_viewer_connecting_while_latched_gets_the_state_its_cause_and_the_robot(tmp_path):
    """A latch left by an earlier run: the daemon starts latched. The client connects well after the
    transition was published (to nobody): it still gets the current /state (FAULT, the reason and the latched
    faults), and the robot's measured pose (/tf, /joint_states) and the IMU as the ticks go on."""
    from conftest import CONFIG
    from spiderbot_rt.control.persist import open_store
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.robot.config import load_config
    state = tmp_path / "state"
    state.mkdir(exist_ok=True)
    cause = "servo FL_coxa unresponsive for 5 ticks"
    (tmp_path / "robot.yaml").write_text(open(CONFIG).read())
    # the store the daemon of this config will open (its path follows the config's; conftest's state_dir
    # fixture points SPIDERBOT_STATE_DIR at tmp_path/state for this process, _start_with for the daemon)
    open_store(load_config(str(tmp_path / "robot.yaml")), simulated=True).save(State.FAULT, [cause])
    proc, port, lines = _start_with(tmp_path, open(CONFIG).read(), state, "30")
    try:
        seen = wait_for_stderr_lines(proc, "-> FAULT: latched by an earlier run", lines)
        assert "-> FAULT: latched by an earlier run" in seen, seen
        time.sleep(1.5)   # the transition went out to no one
        client, got = asyncio.run(_early_session(port, 2.5))
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=60)
    states = [json.loads(p) for ch, _, p in got if ch["topic"] == "/state"]
    assert states, "no /state for a viewer who connected while latched"
    last = states[-1]
    assert last["to"] == "FAULT" and cause in last["reason"] and any(cause in f for f in last["faults"]), last
    seen = {ch["topic"] for ch, _, _ in got}
    assert {"/tf", "/joint_states", "/imu", "/robot_description"} <= seen, seen


def wait_for_stderr_lines(proc, text, lines, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while not any(text in ln for ln in lines) and time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
    return "".join(lines)
