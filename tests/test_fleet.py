"""The fleet link in one process over loopback zenoh: config, the command gate (the same cases as the
teleop tests, through zenoh into the teleop server's own validation), status/tick/event records from
hand-built TickRecords, the fleet CLI's errors, and `fleet record`."""

import dataclasses
import json
import os
import time

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("zenoh")

from conftest import CONFIG  # noqa: E402
from spiderbot_rt.bench.fleet import free_port, write_key  # noqa: E402
from spiderbot_rt.cli import main  # noqa: E402
from spiderbot_rt.control.loop import Command, FixedCommand  # noqa: E402
from spiderbot_rt.control.record import SessionInfo, TickRecord, TransitionRecord  # noqa: E402
from spiderbot_rt.fleet.client import Commander, FleetView  # noqa: E402
from spiderbot_rt.fleet.doors import TeleopGate, validation_only_server  # noqa: E402
from spiderbot_rt.fleet.link import FleetLink, attach  # noqa: E402
from spiderbot_rt.fleet.session import open_session  # noqa: E402
from spiderbot_rt.robot.config import load_config  # noqa: E402
from spiderbot_rt.robot.hardware import RobotState  # noqa: E402
from spiderbot_rt.teleop.wire import load_key  # noqa: E402
from spiderbot_rt.yamlsrc import ConfigError  # noqa: E402


@pytest.fixture(scope="module")
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = open_session(mode="router", listen=[endpoint])
    yield endpoint
    r.close()


@pytest.fixture
def sessions(router):
    opened = []

    def make():
        s = open_session(mode="client", connect=[router])
        opened.append(s)
        return s
    yield make
    for s in opened:
        s.close()


class ManualClock:
    def __init__(self):
        self.t = 1_000_000_000

    def __call__(self):
        return self.t


def _config_text(extra: str, robot: str = "spiderbot") -> str:
    with open(CONFIG) as f:
        text = f.read()
    return text.replace("robot: spiderbot", f"robot: {robot}") + "\n" + extra


def test_fleet_config_defaults_to_off_and_to_the_robot_name():
    cfg = load_config(CONFIG, _config_text("", robot="rover_3"))
    assert cfg.fleet.enabled is False and cfg.fleet.name == "rover_3" and cfg.fleet.mode == ""  # peer
    cfg = load_config(CONFIG, _config_text("fleet: {enabled: true, name: r9, mode: client, "
                                           "connect: [tcp/10.0.0.1:7447]}"))
    assert cfg.fleet.name == "r9" and cfg.fleet.connect == ("tcp/10.0.0.1:7447",)


def test_the_teleop_target_is_fleet_name_in_a_fleet_else_the_robot():
    from spiderbot_rt.daemon import robot_name
    cfg = load_config(CONFIG, _config_text("fleet: {name: r9}", robot="rover_3"))
    assert (cfg.robot, robot_name(cfg, True), robot_name(cfg, False)) == ("rover_3", "r9", "rover_3")
    with pytest.raises(ConfigError) as e:
        load_config(CONFIG, _config_text("", robot="'rover 3'"))
    assert e.value.key == "robot" and "rover 3" in str(e.value)


@pytest.mark.parametrize("extra, key", [
    ("fleet: {name: 'a/b'}", "fleet.name"),
    ("fleet: {name: fleet}", "fleet.name"),
    ("fleet: {mode: router}", "fleet.mode"),
    ("fleet: {connect: tcp}", "fleet.connect"),
    ("fleet: {status_hz: 0}", "fleet.status_hz"),
    ("fleet: {enabeld: true}", "fleet.enabeld"),
])
def test_bad_fleet_config_is_one_located_line(extra, key):
    with pytest.raises(ConfigError) as e:
        load_config(CONFIG, _config_text(extra))
    assert e.value.key == key and e.value.line


@pytest.fixture
def gated(tmp_path, sessions, config):
    """A robot-side link with a validation-only teleop server, and an operator."""
    key_file = write_key(str(tmp_path))
    clock = ManualClock()
    teleop = dataclasses.replace(config.teleop, key_file=key_file)
    server = validation_only_server(teleop, 0.5, fallback=FixedCommand(Command(source="cli")),
                                    clock_ns=clock, robot="a").start()
    link = FleetLink(sessions(), "a", TeleopGate(server)).start()
    op = sessions()
    view = FleetView(op)
    assert view.wait(lambda v: "a" in v.alive, 5)
    yield server, clock, Commander(op, load_key(key_file), sender="op"), op, view, link
    view.close()
    link.close()
    server.stop()


def _rejected(server, reason, n, timeout=3.0):
    """The teleop gate process counted ``n`` rejects for ``reason`` (its counters arrive periodically)."""
    import time
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        time.sleep(0.05)  # the server's pump thread takes the gate's counters in
        if server.gate_stats.get("rejects", {}).get(reason, 0) == n:
            return True
    return False


def _acked(view, n, timeout=3.0):
    """The n-th answer (an ack with accepted true/false: pending/no_reply acks skipped)."""
    def answers(v):
        return [a for _, a in list(v.acks) if a["accepted"] is not None and not a.get("taken")]
    assert view.wait(lambda v: len(answers(v)) >= n, timeout), list(view.acks)
    return answers(view)[n - 1]["accepted"]


def _answer(view, seq, robot="a", timeout=3.0):
    """The robot's answer to the command with this seq (the first ack naming it)."""
    def find(v):
        return next((a for _, a in list(v.acks) if a.get("seq") == seq and a["robot"] == robot
                     and a["accepted"] is not None), None)
    assert view.wait(lambda v: find(v) is not None, timeout), list(view.acks)
    return find(view)


def _dropped(view, reason, robot="a", timeout=3.0):
    """An ack for a datagram the link refused before the gate (no seq: it was never authentic)."""
    return view.wait(lambda v: any(a["robot"] == robot and a["reason"] == reason and a["seq"] is None
                                   for _, a in list(v.acks)), timeout)


@pytest.mark.realtime
def test_fleet_commands_get_exactly_the_teleop_checks(gated):
    server, clock, cmd, op, view, link = gated
    cmd.send(["a"], vx=0.2)
    assert _answer(view, cmd.seq)["accepted"]
    c = server.latest(clock.t)
    assert c.fresh and c.vx == pytest.approx(0.2) and c.source == "fleet:op"  # its real source

    replay = cmd.payload("a", vx=0.4)
    op.put("spiderbot/a/cmd", replay)
    assert _answer(view, cmd.seq)["accepted"]
    view.acks.clear()
    op.put("spiderbot/a/cmd", replay)                    # the same bytes again
    assert _answer(view, cmd.seq)["reason"] == "duplicate_seq" and _rejected(server, "duplicate_seq", 1)
    cmd.seq -= 5
    cmd.send(["a"], vx=0.1)                               # an older sequence number
    assert _answer(view, cmd.seq)["reason"] == "old_seq" and _rejected(server, "old_seq", 1)
    cmd.seq += 10

    # refused by the link before anything is queued (no cryptography spent), acked with the reason
    Commander(op, None, sender="op").send(["a"], vx=0.3)                 # unsigned
    assert _dropped(view, "unsigned")
    Commander(op, b"some-other-key-0123456789", sender="op").send(["a"], vx=0.3)   # wrong key
    assert _dropped(view, "bad_hmac")
    op.put("spiderbot/a/cmd", b"\xff not json")
    assert view.wait(lambda v: sum(a["reason"] == "unsigned" for _, a in list(v.acks)) == 2, 3)
    assert link.keys["own"].dropped == {"unsigned": 2, "bad_hmac": 1}
    assert server.latest(clock.t).vx == pytest.approx(0.4)  # none of those changed the command

    # the deadman: no fresh command for longer than the timeout reads as stale, zero velocity
    clock.t += 600_000_000
    c = server.latest(clock.t)
    assert not c.fresh and c.vx == 0.0 and c.mode == "stand"


@pytest.mark.realtime
def test_fleet_estop_latches_until_a_reset_on_either_key(gated):
    server, clock, cmd, op, view, _ = gated
    cmd.send(None, estop=True)                            # spiderbot/fleet/cmd
    assert _answer(view, cmd.seq)["accepted"] and server.latest(clock.t).estop
    # the loop took it (latest() above): a second ack says so
    assert view.wait(lambda v: any(a.get("taken") and a["seq"] == cmd.seq for _, a in v.acks), 3)
    cmd.send(["a"], vx=0.2)
    assert _answer(view, cmd.seq)["accepted"] and server.latest(clock.t).estop  # walking does not release it
    cmd.send(["a"], reset=True, mode="stand")
    assert _answer(view, cmd.seq)["accepted"] and not server.latest(clock.t).estop


@pytest.fixture
def pair(tmp_path, sessions, config):
    """Two robot-side links, r1 and r2, sharing one key, and an operator."""
    key_file = write_key(str(tmp_path))
    clock = ManualClock()
    robots = {}
    for name in ("r1", "r2"):
        teleop = dataclasses.replace(config.teleop, key_file=key_file, state_dir=str(tmp_path / name))
        server = validation_only_server(teleop, 0.5, fallback=FixedCommand(Command(source="cli")),
                                        clock_ns=clock, robot=name).start()
        robots[name] = (server, FleetLink(sessions(), name, TeleopGate(server)).start())
    op = sessions()
    view = FleetView(op)
    assert view.wait(lambda v: {"r1", "r2"} <= set(v.alive), 5)
    yield robots, clock, Commander(op, load_key(key_file), sender="op"), op, view
    view.close()
    for server, link in robots.values():
        link.close()
        server.stop()


def _acks(view, robot, n, timeout=3.0):
    """That robot's answers (pending acks and the loop's "taken" acks skipped)."""
    def mine(v):
        return [a for _, a in list(v.acks) if a["robot"] == robot and a["accepted"] is not None
                and not a.get("taken")]
    assert view.wait(lambda v: len(mine(v)) >= n, timeout), list(view.acks)
    return mine(view)


@pytest.mark.realtime
def test_a_fleet_command_for_r1_replayed_to_r2_is_refused_with_the_reason(pair):
    robots, clock, cmd, op, view = pair
    (s1, _), (s2, _) = robots["r1"], robots["r2"]
    for_r1 = cmd.payload("r1", vx=0.3)
    op.put("spiderbot/r1/cmd", for_r1)
    assert _acks(view, "r1", 1)[0]["accepted"] and s1.latest(clock.t).vx == pytest.approx(0.3)
    op.put("spiderbot/r2/cmd", for_r1)       # r2 has not seen this sender's sequence yet
    ack = _acks(view, "r2", 1)[0]
    assert (ack["accepted"], ack["reason"]) == (False, "wrong_robot")
    assert _rejected(s2, "wrong_robot", 1) and s2.latest(clock.t).source == "cli"  # still the fallback
    op.put("spiderbot/fleet/cmd", for_r1)    # nor on the fleet key: "to" is inside the signature
    assert _acks(view, "r2", 2)[1]["reason"] == "wrong_robot"
    assert _acks(view, "r1", 2)[1]["reason"] == "duplicate_seq"

    # `fleet send --robots r1,r2` signs one datagram per robot; `--all` one for "*"
    cmd.send(["r1", "r2"], vx=0.2)
    assert _acks(view, "r1", 3)[2]["accepted"] and _acks(view, "r2", 3)[2]["accepted"]
    assert s2.latest(clock.t).vx == pytest.approx(0.2) and s2.latest(clock.t).source == "fleet:op"
    cmd.send(None, estop=True)
    assert _acks(view, "r1", 4)[3]["accepted"] and _acks(view, "r2", 4)[3]["accepted"]
    assert s1.latest(clock.t).estop and s2.latest(clock.t).estop


def _record(tick, state="RUNNING", transitions=(), faults=()):
    z = np.zeros(12)
    return TickRecord(tick, tick * 20_000_000, tick * 20_000_000, time.time_ns(), state, True, faults,
                      transitions, None, RobotState(0, z + 0.1, z, z, z.astype(bool), z.astype(int)), 7.9,
                      Command(0.1, 0, 0, source="udp:op", sequence=3), None, None, None, None, {}, 0, 0)


@pytest.mark.realtime
def test_status_ticks_and_events_come_from_the_records(sessions):
    clock = ManualClock()
    link = FleetLink(sessions(), "b", status_hz=20, tick_hz=20, clock_ns=clock).start()
    view = FleetView(sessions())
    ticks = []
    # keep the subscriber: a zenoh subscriber is undeclared when it is garbage-collected
    sub = view.session.declare_subscriber("spiderbot/b/tick", lambda s: ticks.append(json.loads(s.payload.to_bytes())))
    try:
        link.on_start(SessionInfo("b", (), 50.0, {}, {}, "p.onnx", "abc", True, "9.9"))
        link.on_tick(_record(0))
        # the view's subscriptions reach the link's session asynchronously (a loaded machine: hundreds
        # of ms): publish status until one arrives, so the event below is not sent into the void
        for k in range(1, 49):
            if view.wait(lambda v: "b" in v.status, 0.1):
                break
            clock.t += 10**8
            link.on_tick(_record(k))
        assert "b" in view.status
        time.sleep(0.2)  # the event subscription is declared right after the status one
        clock.t += 10**9
        link.on_tick(_record(50, "ESTOP", (TransitionRecord(50, 0, "RUNNING", "ESTOP", "e-stop from udp:op"),),
                             ("e-stop from udp:op",)))
        assert view.wait(lambda v: any(e["new"] == "ESTOP" for _, e in v.events), 3)
        assert view.wait(lambda v: v.status.get("b", ({},))[0].get("state") == "ESTOP", 3)
        st = view.status["b"][0]
        assert st["faults"] == ["e-stop from udp:op"] and st["battery_v"] == 7.9
        assert st["software_version"] == "9.9" and st["policy_sha256"] == "abc"
        assert st["command"]["source"] == "udp:op" and st["position"] == [0.1] * 12
        clock.t += 10**9
        link.on_tick(_record(100, "ESTOP", (), ("e-stop from udp:op",)))  # published after the subscriber is up
        assert view.wait(lambda v: ticks, 3) and ticks[-1]["position"] == [0.1] * 12
        row = view.rows()[0]
        assert row["robot"] == "b" and row["alive"] and row["state"] == "ESTOP"
    finally:
        sub.undeclare()
        link.close()
    assert view.wait(lambda v: "b" not in v.alive, 3)  # the token goes with the link
    assert view.rows()[0]["alive"] is False
    view.close()


@pytest.mark.realtime
def test_on_tick_only_stores_a_reference(sessions):
    link = FleetLink(sessions(), "c")  # not started: nothing publishes
    rec = _record(1)
    t0 = time.perf_counter()
    for _ in range(1000):
        link.on_tick(rec)
    assert link._latest is rec and not link.published
    assert time.perf_counter() - t0 < 0.5  # no I/O on the loop's thread (generous for a loaded machine)
    link.close()


@pytest.mark.realtime
def test_without_a_teleop_key_the_link_accepts_no_commands(router, sessions, config, caplog):
    cfg = dataclasses.replace(config, fleet=dataclasses.replace(config.fleet, enabled=True, name="d",
                                                                mode="client", connect=(router,)))
    link, commands = attach(cfg, None, FixedCommand(), time.monotonic_ns)
    try:
        assert link.gate is None and isinstance(commands, FixedCommand)
        assert "NOT accepted" in caplog.text
        view = FleetView(sessions())
        assert view.wait(lambda v: "d" in v.alive, 5)  # the link opened in its own thread
        Commander(view.session, None).send(["d"], vx=0.3)
        time.sleep(0.3)
        assert not view.acks
        view.close()
    finally:
        link.close()


@pytest.mark.realtime
def test_cli_errors_are_one_line(router):
    r = CliRunner().invoke(main, ["fleet", "send", "--robots", "a", "--all"])
    assert r.exit_code == 2 and "--robots a,b or --all" in r.output
    r = CliRunner().invoke(main, ["fleet", "--connect", f"tcp/127.0.0.1:{free_port()}", "status"])
    assert r.exit_code == 2 and r.output.startswith("error: zenoh") and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["fleet", "--connect", "nonsense", "status"])
    assert r.exit_code == 2 and r.output.startswith("error: zenoh")


@pytest.mark.realtime
def test_fleet_record_writes_every_robot_into_one_mcap(router, sessions, tmp_path):
    from mcap.reader import make_reader
    links = [FleetLink(sessions(), n, status_hz=20).start() for n in ("e", "f")]
    for ln in links:
        ln.on_tick(_record(1))
    r = CliRunner().invoke(main, ["fleet", "--connect", router, "record", str(tmp_path), "--duration", "1.0"])
    for ln in links:
        ln.close()
    assert r.exit_code == 0, r.output
    path = r.output.split(":")[0]
    with open(path, "rb") as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert {"/e/status", "/f/status", "/e/alive", "/f/alive"} <= topics
    assert os.path.dirname(path) == str(tmp_path)


@pytest.mark.realtime
def test_fleet_estop_cli_reports_each_robot_confirmation(gated, router, tmp_path):
    """`fleet estop` with a stand-in for the loop: when the validated command latches, the next record
    carries the ESTOP transition (the 8-robot test does this with real daemons)."""
    import threading
    server, clock, cmd, op, view, link = gated
    stop = threading.Event()

    def loop_stand_in():
        tick = 0
        while not stop.is_set():
            tick += 1
            if server.latest(clock.t).estop:
                link.on_tick(_record(tick, "ESTOP", (TransitionRecord(tick, 0, "STAND", "ESTOP", "e-stop"),)))
                return
            time.sleep(0.02)
    t = threading.Thread(target=loop_stand_in, daemon=True)
    t.start()
    key_file = str(tmp_path / "teleop.key")
    r = CliRunner().invoke(main, ["fleet", "--connect", router, "--key", key_file, "estop", "--robots", "a"])
    stop.set()
    assert r.exit_code == 0, r.output
    assert r.output.startswith("a ") and "ESTOP confirmed after" in r.output
    r = CliRunner().invoke(main, ["fleet", "--connect", router, "--key", key_file, "estop", "--robots", "nobody",
                                  "--wait", "0.3"])
    assert r.exit_code == 1 and "NOT CONFIRMED" in r.output



@pytest.mark.realtime
def test_fleet_estop_without_a_key_says_why_it_is_not_confirmed(gated, router):
    server, clock, cmd, op, view, link = gated
    r = CliRunner().invoke(main, ["fleet", "--connect", router, "estop", "--robots", "a", "--wait", "0.5"])
    assert r.exit_code == 1
    line = [ln for ln in r.output.splitlines() if ln.startswith("a ")][0]
    assert "NOT CONFIRMED:" in line and "unsigned" in line and "--key" in line, r.output
    assert not server._latched


@pytest.mark.realtime
def test_fleet_estop_confirmation_is_the_key_s_robot_never_the_payload_s(router, sessions):
    """An ESTOP event counts for the robot whose key it came on: a payload naming robot a on another
    robot's key (any robot certificate may publish spiderbot/*/event) is dropped, so is one on a
    wildcard key, and an event without "robot" does not abort the confirmation (review2 finding 6)."""
    import threading
    forger = sessions()
    stop = threading.Event()

    def publish(puts):
        def run():
            while not stop.is_set():
                for k, payload in puts:
                    forger.put(k, json.dumps(payload))
                time.sleep(0.02)
        stop.clear()
        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t

    t = publish([("spiderbot/x/event", {"robot": "a", "new": "ESTOP"}),
                 ("spiderbot/*/event", {"new": "ESTOP"}),
                 ("spiderbot/x/ack", {"robot": "a", "accepted": False, "reason": "bad_sig", "seq": None})])
    r = CliRunner().invoke(main, ["fleet", "--connect", router, "estop", "--robots", "a", "--wait", "0.5"])
    stop.set()
    t.join(2)
    assert r.exit_code == 1, r.output
    assert "a " in r.output and "NOT CONFIRMED" in r.output and "bad signature" not in r.output, r.output
    # the robot's own key, a payload without "robot": confirmed, no KeyError
    t = publish([("spiderbot/z/event", {"new": "STAND"}), ("spiderbot/a/event", {"new": "ESTOP"})])
    r = CliRunner().invoke(main, ["fleet", "--connect", router, "estop", "--robots", "a", "--wait", "2"])
    stop.set()
    t.join(2)
    assert r.exit_code == 0 and "ESTOP confirmed" in r.output, (r.output, r.exception)
    view = FleetView(sessions())
    t = publish([("spiderbot/x/event", {"robot": "a", "new": "ESTOP"}), ("spiderbot/a/event", {"new": "SIT"})])
    assert view.wait(lambda v: v.forged > 0 and any(e.get("new") == "SIT" for _, e in v.events), 5)
    stop.set()
    t.join(2)
    assert {e["robot"] for _, e in list(view.events)} == {"a"}
    view.close()


def test_the_zenoh_config_file_s_mode_is_kept_and_a_conflicting_one_refused(tmp_path):
    """robot.json5 says client: a robot configured with only zenoh_config runs as a client of the router
    (before, fleet.mode's default peer was written over it: a peer outside the router's access control);
    a fleet.mode that differs from the file's is refused; without a file the default is peer (review2
    finding 7)."""
    from spiderbot_rt.fleet import FleetError
    from spiderbot_rt.fleet.session import from_config
    import spiderbot_rt
    shipped = os.path.join(os.path.dirname(spiderbot_rt.__file__), "data", "zenoh", "robot.json5")
    cfg = load_config(CONFIG, _config_text(f"fleet: {{zenoh_config: {shipped}}}"))
    assert json.loads(from_config(cfg.fleet, check_only=True).get_json("mode")) == "client"
    cfg = load_config(CONFIG, _config_text(f"fleet: {{mode: client, zenoh_config: {shipped}}}"))
    assert json.loads(from_config(cfg.fleet, check_only=True).get_json("mode")) == "client"
    cfg = load_config(CONFIG, _config_text(f"fleet: {{mode: peer, zenoh_config: {shipped}}}"))
    with pytest.raises(FleetError, match="conflicts with mode client"):
        from_config(cfg.fleet, check_only=True)
    bare = tmp_path / "bare.json5"
    bare.write_text("{ scouting: { multicast: { enabled: false } } }")
    cfg = load_config(CONFIG, _config_text(f"fleet: {{zenoh_config: {bare}}}"))
    assert json.loads(from_config(cfg.fleet, check_only=True).get_json("mode")) == "peer"
    cfg = load_config(CONFIG, _config_text(""))
    assert json.loads(from_config(cfg.fleet, check_only=True).get_json("mode")) == "peer"
    # the CLI's --mode is refused the same way
    r = CliRunner().invoke(main, ["fleet", "--zenoh-config", shipped, "--mode", "peer", "status"])
    assert r.exit_code == 2 and r.output.startswith("error: fleet mode peer conflicts"), r.output
