"""Teleop over real UDP sockets on loopback, through the real gate process. The command timeout and the
loop are judged on a simulated clock; the gate's pipe is pumped by the test (no server thread)."""

import collections
import json
import logging
import os
import socket
import time

import pytest

from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.control.record import SessionInfo, TickRecord
from spiderbot_rt.robot.config import TeleopConfig
from spiderbot_rt.teleop.gate import Gate
from spiderbot_rt.teleop.server import TeleopServer
from spiderbot_rt.teleop.wire import (REASONS, Reject, TeleopCommand, TeleopError, decode_reply, encode,
                                      load_key, parse, seal)

KEY = b"0123456789abcdef0123456789abcdef"
STATUS_FIELDS = {"v", "type", "ack", "id", "robot", "session", "state", "torque_on", "battery_v", "rate_hz",
                 "tick", "faults", "estop_latched", "last_estop", "last_reset", "estop_by", "accepted", "rejects",
                 "lanes"}


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "teleop.key"
    p.write_bytes(KEY)
    os.chmod(p, 0o600)
    return str(p)


def now_us() -> int:
    return time.time_ns() // 1000


def signed(seq, sender="op", key=KEY, to="spiderbot", **fields) -> bytes:
    return encode(TeleopCommand(seq, sender=sender, to=to, **fields), key)


@pytest.fixture
def link(clock, tmp_path):
    """``link(key_file="", **cfg)`` -> a started server (gate process, no pump thread) on loopback."""
    opened = []

    def make(key_file="", state_dir=None, robot="spiderbot", fleet=False, **cfg):
        srv = TeleopServer(TeleopConfig(port=0, key_file=key_file, **cfg), 0.5, clock_ns=clock.now_ns,
                           state_dir=state_dir or str(tmp_path / "state"), robot=robot, fleet=fleet)
        opened.append(srv)
        return srv.start(pump_thread=False)
    yield make
    for srv in opened:
        if srv._pipe is not None:
            srv.stop()


class _Console:
    """A client of an unkeyed robot's console socket (unkeyed UDP takes only e-stops): ``sendto`` goes
    to the console whatever address it is given."""

    def __init__(self, srv):
        assert srv.console_path, "no console"
        self.path = srv.console_path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("")
        self.sock.settimeout(3.0)

        self.held = collections.deque()

    def _drain(self):  # an AF_UNIX datagram queue holds 10 (net.unix.max_dgram_qlen): keep the replies here
        import select
        while select.select([self.sock], [], [], 0)[0]:
            self.held.append(self.sock.recv(4096))

    def sendto(self, data, _addr):
        self._drain()
        return self.sock.sendto(data, self.path)

    def recv(self, n):
        self._drain()
        return self.held.popleft() if self.held else self.sock.recv(n)

    def __getattr__(self, name):
        return getattr(self.sock, name)


def console(srv):
    return _Console(srv)


def client(host="127.0.0.1"):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    s.settimeout(3.0)
    return s


def send(srv, sock, data, expect=True):
    """Send one datagram and pump until the gate has accepted it (``expect``) or reported it."""
    before, seen = srv.accepted, sum(srv.gate_stats.get("rejects", {}).values())
    sock.sendto(data, srv.address)
    if expect:
        assert srv.pump_until(before + 1), "not accepted"
        return True
    end = time.monotonic() + 5
    while sum(srv.gate_stats.get("rejects", {}).values()) == seen and time.monotonic() < end:
        srv.pump(0.05)
    assert srv.accepted == before
    return False


def reply_to(sock, ack, key=None):
    """The reply to datagram ``ack`` (earlier replies skipped)."""
    while True:
        r = reply(sock, key)
        if r.get("ack") == ack:
            return r


def nack_of(sock, key=None):
    """The next NACK (statuses before it skipped: e.g. the one for an e-stop the loop has taken)."""
    while True:
        r = reply(sock, key)
        if r.get("type") == "nack":
            return r


def reply(sock, key=None):
    data = sock.recv(4096)
    r = decode_reply(data, key)
    assert r is not None, data
    return r


def record(tick=7, state="RUNNING", battery=7.9, faults=()):
    return TickRecord(tick=tick, scheduled_ns=0, t_ns=0, wall_ns=0, state=state, torque_on=True,
                      faults=tuple(faults), transitions=(), imu=None, joints=None, battery_v=battery,
                      command=Command(), observation=None, action=None, targets=None, sent_counts=None,
                      phases_ns={}, inference_ns=0, overruns=0)


def session(robot="spiderbot"):
    return SessionInfo(robot=robot, joint_names=(), rate_hz=50.0, observation_terms={}, policy_metadata={},
                       policy_file="", policy_sha256="", simulated=True, software_version="0")


# -- accepting, answering ----------------------------------------------------------------------------
@pytest.mark.realtime
def test_first_reply_carries_every_field_then_the_records_values(clock, link):
    srv = link()
    c = console(srv)
    send(srv, c, b'{"v": 2, "seq": 1, "vx": 1.9, "wz": -0.2}')
    first = reply(c)
    assert set(first) == STATUS_FIELDS and first["state"] == "INIT" and first["tick"] is None
    assert first["ack"] == 1 and first["estop_latched"] is False
    cmd = srv.latest(clock.now_ns())
    assert cmd.fresh and cmd.vx == 1.0 and cmd.wz == pytest.approx(-0.2)   # the wire's bound
    srv.on_start(session())
    srv.on_tick(record(tick=42, battery=7.86, faults=("x",)))
    send(srv, c, b'{"v": 2, "seq": 2}')
    st = reply(c)
    assert set(st) == STATUS_FIELDS
    assert (st["robot"], st["state"], st["tick"], st["battery_v"], st["rate_hz"], st["faults"]) == \
        ("spiderbot", "RUNNING", 42, 7.86, 50.0, ["x"])


@pytest.mark.realtime
def test_timeout_zeroes_the_command(clock, link):
    srv = link()
    c = console(srv)
    send(srv, c, b'{"v": 2, "seq": 1, "vx": 0.3}')
    clock.advance_ns(400_000_000)
    assert srv.latest(clock.now_ns()).vx == 0.3
    clock.advance_ns(200_000_000)
    cmd = srv.latest(clock.now_ns())
    assert not cmd.fresh and cmd.vx == 0 and cmd.mode == "stand"


@pytest.mark.realtime
def test_old_and_duplicate_sequence_rejected_per_sender(clock, link):
    srv = link()
    c = console(srv)
    send(srv, c, b'{"v": 2, "seq": 5, "vx": 0.1}')
    send(srv, c, b'{"v": 2, "seq": 5, "vx": 0.4}', expect=False)
    send(srv, c, b'{"v": 2, "seq": 3, "vx": 0.4}', expect=False)
    send(srv, c, b'{"v": 2, "seq": 6, "vx": 0.2}')
    r = srv.gate_stats["rejects"]
    assert r["duplicate_seq"] == 1 and r["old_seq"] == 1
    assert srv.latest(clock.now_ns()).vx == 0.2


@pytest.mark.realtime
def test_version_is_required(link):
    srv, c = link(), client()
    send(srv, c, b'{"seq": 1, "vx": 0.1}', expect=False)
    assert srv.gate_stats["rejects"] == {"bad_version": 1}


@pytest.mark.realtime
def test_hmac_required_when_key_set(clock, key_file, link):
    srv, c = link(key_file), client()
    send(srv, c, b'{"v": 2, "id": "op", "seq": %d, "vx": 0.3}' % now_us(), expect=False)
    send(srv, c, signed(now_us(), key=b"wrong key wrong key wrong key!!!", vx=0.3), expect=False)
    send(srv, c, signed(now_us(), vx=0.3))
    assert srv.gate_stats["rejects"] == {"unsigned": 1, "bad_hmac": 1}
    assert srv.latest(clock.now_ns()).vx == 0.3
    assert reply(c, KEY)["ack"] > 0
    assert decode_reply(seal(b'{"v": 2, "type": "status"}', b"another key another key!"), KEY) is None


# -- replay -----------------------------------------------------------------------------------------
@pytest.mark.realtime
def test_a_signed_datagram_replayed_from_another_port_is_refused(clock, key_file, link):
    srv, operator, attacker = link(key_file), client(), client()
    walk = signed(now_us(), vx=0.3)
    send(srv, operator, walk)
    send(srv, attacker, walk, expect=False)
    assert srv.gate_stats["rejects"] == {"duplicate_seq": 1}
    nack = reply(attacker, KEY)  # an authenticated sender's reject is answered, with the reason
    assert nack["type"] == "nack" and nack["reason"] == "duplicate_seq" and nack["id"] == "op"


@pytest.mark.realtime
def test_a_captured_reset_replayed_from_another_port_cannot_clear_an_estop(clock, key_file, link):
    srv, operator, attacker = link(key_file), client(), client()
    reset = signed(now_us(), reset=True)
    send(srv, operator, reset)
    assert srv.latest(clock.now_ns()).reset
    send(srv, operator, signed(now_us(), estop=True))
    assert srv.latest(clock.now_ns()).estop
    send(srv, attacker, reset, expect=False)
    assert srv.gate_stats["rejects"] == {"old_seq": 1}
    for _ in range(3):
        assert srv.latest(clock.now_ns()).estop


@pytest.mark.realtime
def test_old_datagrams_are_refused_after_a_restart(clock, key_file, link, tmp_path):
    state = str(tmp_path / "restart-state")
    srv, c = link(key_file, state_dir=state), client()
    captured = [signed(now_us() + i, vx=0.1 * i) for i in range(3)]
    for d in captured:
        send(srv, c, d)
    srv.stop()
    assert os.path.exists(os.path.join(state, "teleop_seq.json"))
    again = link(key_file, state_dir=state)
    for d in captured:
        send(again, c, d, expect=False)
    assert again.gate_stats["rejects"] == {"old_seq": 3}
    send(again, c, signed(now_us() + 2_000_000, vx=0.2))  # the operator's live clock goes on
    # with the state lost, the robot's clock window still refuses anything older than it
    lost = link(key_file, state_dir=str(tmp_path / "empty"), clock_window_s=1.0)
    send(lost, c, signed(now_us() - 5_000_000), expect=False)
    assert lost.gate_stats["rejects"] == {"clock_window": 1}


# -- rate limits after authentication -------------------------------------------------------------------
@pytest.mark.realtime
def test_a_datagram_signed_for_r1_replayed_to_r2_is_refused_and_nacked(clock, key_file, link, tmp_path):
    r1 = link(key_file, state_dir=str(tmp_path / "r1"), robot="r1")
    r2 = link(key_file, state_dir=str(tmp_path / "r2"), robot="r2")  # same key, has never seen "op"
    c = client()
    d = signed(now_us(), to="r1", vx=0.3)
    send(r1, c, d)
    assert reply(c, KEY)["robot"] == "r1" and r1.latest(clock.now_ns()).vx == pytest.approx(0.3)
    send(r2, c, d, expect=False)
    nack = reply(c, KEY)
    assert (nack["type"], nack["reason"], nack["robot"], nack["id"]) == ("nack", "wrong_robot", "r2", "op")
    assert r2.gate_stats["rejects"] == {"wrong_robot": 1}
    assert not r2.latest(clock.now_ns()).fresh
    # the refused datagram used up nothing: r2 takes the operator's own next command for it
    send(r2, c, signed(now_us(), to="r2", vx=0.1))
    assert r2.latest(clock.now_ns()).vx == pytest.approx(0.1)


@pytest.mark.realtime
def test_a_keyed_robot_needs_a_target_and_takes_the_fleet_one_only_in_a_fleet(clock, key_file, link, tmp_path):
    lone = link(key_file, state_dir=str(tmp_path / "lone"), robot="r1")
    member = link(key_file, state_dir=str(tmp_path / "member"), robot="r1", fleet=True)
    c = client()
    cases = [(signed(now_us(), to="", vx=0.3), "no_to"),          # no "to" at all
             (signed(now_us(), to="*", vx=0.3), "not_in_fleet"),
             (seal(b'{"v":2,"id":"op","to":"a/b","seq":%d}' % now_us(), KEY), "bad_to"),
             (seal(b'{"v":2,"id":"op","to":7,"seq":%d}' % now_us(), KEY), "bad_to")]
    for data, reason in cases:
        send(lone, c, data, expect=False)
        assert reply(c, KEY)["reason"] == reason
    assert lone.gate_stats["rejects"] == {"no_to": 1, "not_in_fleet": 1, "bad_to": 2}
    send(member, c, signed(now_us(), to="*", estop=True))  # the fleet-wide e-stop
    assert reply(c, KEY)["type"] == "status" and member.latest(clock.now_ns()).estop
    send(member, c, signed(now_us(), to="", vx=0.3), expect=False)  # required in a fleet too
    assert nack_of(c, KEY)["reason"] == "no_to"


@pytest.mark.realtime
def test_without_a_key_the_target_is_optional_but_still_checked(clock, link):
    srv = link(robot="r1")
    c = console(srv)
    send(srv, c, b'{"v": 2, "seq": 1, "vx": 0.2}')
    send(srv, c, b'{"v": 2, "seq": 2, "to": "r1", "vx": 0.2}')
    send(srv, c, b'{"v": 2, "seq": 3, "to": "r2", "vx": 0.2}', expect=False)
    send(srv, c, b'{"v": 2, "seq": 4, "to": "*", "vx": 0.2}', expect=False)
    assert srv.gate_stats["rejects"] == {"wrong_robot": 1, "not_in_fleet": 1}


@pytest.mark.realtime
def test_junk_from_the_operators_host_cannot_starve_the_operator(clock, key_file, link):
    srv, operator = link(key_file, max_rate_hz=50.0), client()
    junk = [client() for _ in range(4)]  # same host, other ports; one of them could be the operator's
    ok = 0
    for i in range(40):
        for j in junk:
            for _ in range(25):
                j.sendto(b'{"v": 2, "id": "op", "seq": 1, "vx": 0.5}', srv.address)
        operator.sendto(signed(now_us(), vx=0.2), srv.address)
        ok += srv.pump_until(ok + 1, 2.0)
        time.sleep(0.02)  # the operator's 50 Hz
    assert ok == 40 and srv.accepted == 40
    for s in junk:
        s.close()


def test_sender_table_is_bounded_without_forgetting_the_active_operator():
    t = [0]
    g = Gate(KEY, max_senders=8, max_rate_hz=1e6, clock_ns=lambda: t[0])
    base = now_us()
    assert g.handle(signed(base, "op"), ("127.0.0.1", 1))
    for i in range(100):
        t[0] += 1_000_000
        assert g.handle(signed(base + 10 + i, f"s{i}"), ("127.0.0.2", 1))
        assert g.handle(signed(base + 200 + i, "op"), ("127.0.0.1", 1))  # the operator stays known
        assert len(g.senders) <= 8
    assert g.handle(signed(base + 5, "op"), ("127.0.0.1", 1)) is None  # its seq was never forgotten
    # an evicted identity cannot come back with an old sequence number: it is retired with its seq
    assert g.handle(signed(base + 10, "s1"), ("127.0.0.3", 1)) is None
    assert g.rejects["old_seq"] == 2


def test_the_eviction_floor_survives_a_restart(tmp_path):
    state = str(tmp_path / "seq.json")
    g = Gate(KEY, max_senders=2, max_rate_hz=1e6, state_path=state)
    base = now_us()
    old = [signed(base + i, f"s{i}") for i in range(5)]
    for d in old:
        assert g.handle(d, ("127.0.0.2", 1))
    g.save()
    again = Gate(KEY, max_senders=2, max_rate_hz=1e6, state_path=state)
    assert all(again.handle(d, ("127.0.0.3", 1)) is None for d in old)
    assert again.rejects["old_seq"] == 5
    assert again.handle(signed(now_us() + 2_000_000, "s0"), ("127.0.0.3", 1))


# -- nothing before authentication raises --------------------------------------------------------------
HOSTILE = [b"", b"{", b"[]", b"null", b'{"v": 2, "seq": -1}', b'{"v": 2, "seq": 1e400}',
           b'{"v": 2, "seq": 1, "vx": "x"}', b'{"v": 2, "seq": 2, "vx": NaN}', b'{"v": 2, "seq": true}',
           b'{"v": 2, "seq": 3, "mode": "fly"}', b"\xff\xfe", b"[" * 5000,
           b'{"v": 2, "seq": 4, "id": "\\ud800"}',                     # a lone surrogate in the id
           b'{"v": 2, "seq": 5, "mode": "\\udfff"}',                   # ... and in a value
           b'{"v": 2, "seq": 6, "id": "a\\nERROR forged\\u001b[2J"}',  # log / terminal injection
           b'{"v": 2, "seq": 7, "vx": 1' + b"0" * 400 + b'}',          # float() overflows
           b'{"v": 2, "seq": 1' + b"0" * 5000 + b'}',                  # int parsing limit
           b'{"v": 2, "seq": 8, "extra": 1}', b'{"v": true, "seq": 9}', b'{"v": 2, "seq": 2e3}',
           "{\"v\": 2, \"seq\": 10, \"id\": \"caf\u00e9\"}".encode()]


@pytest.mark.realtime
def test_hostile_datagrams_are_counted_rejects_never_exceptions(link, key_file, caplog):
    for p in HOSTILE:
        with pytest.raises(Reject):
            parse(p, None, 1 << 20, "127.0.0.1:1")
        with pytest.raises(Reject):
            parse(p + b"\n" + b"\xe9" * 64, KEY, 1 << 20, "127.0.0.1:1")  # a non-ASCII mac
        with pytest.raises(Reject):
            parse(seal(p, KEY), KEY, 1 << 20, "127.0.0.1:1")  # signed garbage: after authentication
    caplog.set_level(logging.INFO, "spiderbot.teleop")
    srv = link(max_packet_bytes=8192)
    c = console(srv)
    for p in HOSTILE:
        c.sendto(p, srv.address)
    send(srv, c, b'{"v": 2, "seq": 99}')  # still alive and in order
    end = time.monotonic() + 5
    while sum(srv.gate_stats.get("rejects", {}).values()) < len(HOSTILE) and time.monotonic() < end:
        srv.pump(0.05)
    r = srv.gate_stats["rejects"]
    assert sum(r.values()) == len(HOSTILE) and "internal" not in r and set(r) <= set(REASONS)
    assert srv._proc.poll() is None
    assert not [rec for rec in caplog.records if rec.levelno >= logging.ERROR]


# -- edge events -------------------------------------------------------------------------------------
@pytest.mark.realtime
def test_reset_then_a_command_in_one_tick_still_resets_the_loop(config, clock, world, link):
    from spiderbot_rt import runtime
    from spiderbot_rt.control.safety import State
    srv = link(max_rate_hz=1e5)  # the test sends faster than an operator
    c = console(srv)
    rt = runtime.build(config, clock=clock, world=world, commands=srv)
    loop = rt.loop
    try:
        loop.start()
        seq = 0
        for i in range(200):
            if i % 10 == 0:  # fresh well within the 0.5 s timeout
                seq += 1
                send(srv, c, json.dumps({"v": 2, "seq": seq, "vx": 0.2}).encode())
            loop.next_tick()
        assert loop.state == State.RUNNING
        send(srv, c, json.dumps({"v": 2, "seq": seq + 1, "estop": True}).encode())
        loop.next_tick()
        assert loop.state == State.ESTOP
        assert all(s.get("torque_enable") == 0 for s in world.servos.values())
        # reset and, before the next tick, an ordinary command: the reset must not be lost
        send(srv, c, json.dumps({"v": 2, "seq": seq + 2, "reset": True}).encode())
        send(srv, c, json.dumps({"v": 2, "seq": seq + 3, "vx": 0.1}).encode())
        loop.next_tick()
        assert loop.state == State.STANDUP
        assert any(s.get("torque_enable") == 1 for s in world.servos.values())
        send(srv, c, json.dumps({"v": 2, "seq": seq + 4}).encode())
        st = reply_to(c, seq + 4)
        assert st["last_reset"] == seq + 2 and st["last_estop"] == seq + 1  # acknowledged
    finally:
        rt.close()


@pytest.mark.realtime
def test_estop_wins_over_a_reset_queued_before_it_and_a_later_reset_comes_after_it(clock, link):
    srv = link()
    c = console(srv)
    send(srv, c, b'{"v": 2, "seq": 1, "reset": true}')
    send(srv, c, b'{"v": 2, "seq": 2, "estop": true}')
    send(srv, c, b'{"v": 2, "seq": 3, "vx": 0.3}')
    first = srv.latest(clock.now_ns())
    assert first.estop and not first.reset and first.sequence == 2
    assert srv.latest(clock.now_ns()).estop  # latched: no reset is left to deliver
    send(srv, c, b'{"v": 2, "seq": 4, "estop": true}')  # repeated while latched: no second edge
    send(srv, c, b'{"v": 2, "seq": 5, "reset": true}')
    r = srv.latest(clock.now_ns())
    assert r.reset and not r.estop and r.sequence == 5
    send(srv, c, b'{"v": 2, "seq": 6, "estop": true}')
    send(srv, c, b'{"v": 2, "seq": 7, "reset": true}')
    a, b = srv.latest(clock.now_ns()), srv.latest(clock.now_ns())
    assert a.estop and not a.reset and a.sequence == 6
    assert b.reset and not b.estop and b.sequence == 7
    after = srv.latest(clock.now_ns())
    assert not after.estop and not after.reset


@pytest.mark.realtime
def test_estop_and_reset_are_logged_with_a_sanitised_identity(clock, link, caplog):
    caplog.set_level(logging.INFO, "spiderbot.teleop")
    srv = link()
    c = console(srv)
    send(srv, c, b'{"v": 2, "seq": 1, "id": "laptop-1", "estop": true}')
    send(srv, c, b'{"v": 2, "seq": 1, "id": "bad\\nid", "reset": true}', expect=False)
    msgs = [r.getMessage() for r in caplog.records]
    assert any("e-stop from laptop-1" in m for m in msgs)
    assert not any("\n" in m for m in msgs)


# -- keys, binds ---------------------------------------------------------------------------------------
def test_short_key_is_one_clear_error(tmp_path):
    p = tmp_path / "k"
    p.write_bytes(b"short")
    os.chmod(p, 0o600)
    with pytest.raises(TeleopError, match="5 bytes, at least 16.*/dev/urandom"):
        load_key(str(p))


@pytest.mark.realtime
def test_key_is_the_files_raw_bytes_whitespace_included(clock, tmp_path, link):
    p = tmp_path / "k"
    p.write_bytes(KEY + b"\n")
    os.chmod(p, 0o600)
    assert load_key(str(p)) == KEY + b"\n"
    srv, c = link(str(p)), client()
    send(srv, c, signed(now_us(), key=KEY), expect=False)  # a stripped key does not match
    send(srv, c, signed(now_us(), key=KEY + b"\n"))


def test_world_readable_key_refused(tmp_path):
    p = tmp_path / "k"
    p.write_bytes(KEY)
    os.chmod(p, 0o644)
    with pytest.raises(TeleopError, match="chmod 600"):
        load_key(str(p))


def test_short_key_in_the_daemon_config_exits_2_with_one_line(tmp_path):
    import subprocess
    import sys
    from conftest import CONFIG
    k = tmp_path / "k"
    k.write_bytes(b"0123456789")
    os.chmod(k, 0o600)
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(open(CONFIG).read().replace('key_file: ""', f'key_file: {k}'))
    r = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--config", str(cfg),
                        "--duration", "1", "--no-log"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "at least 16" in r.stderr and "Traceback" not in r.stderr


def test_non_loopback_bind_needs_key_or_explicit_opt_in():
    with pytest.raises(TeleopError, match="allow_unauthenticated"):
        TeleopServer(TeleopConfig(bind="0.0.0.0", port=0))
    srv = TeleopServer(TeleopConfig(bind="0.0.0.0", port=0, allow_unauthenticated=True))
    srv.sock.close()


def test_default_bind_is_loopback_without_key_and_all_interfaces_with_one(key_file, tmp_path):
    srv = TeleopServer(TeleopConfig(port=0))
    assert srv.address[0] == "127.0.0.1"
    srv.sock.close()
    srv = TeleopServer(TeleopConfig(port=0, key_file=key_file), state_dir=str(tmp_path))
    assert srv.address[0] == "0.0.0.0"
    srv.sock.close()


# -- the loop ---------------------------------------------------------------------------------------
@pytest.mark.realtime
def test_command_reaches_the_observation(config, clock, world, link):
    from spiderbot_rt import runtime
    from spiderbot_rt.control.safety import State
    srv = link(max_rate_hz=1e5)  # the test sends faster than an operator
    c = console(srv)
    rt = runtime.build(config, clock=clock, world=world, commands=srv)
    try:
        loop = rt.loop
        loop.start()
        seq = 0
        while loop.state != State.RUNNING or seq < 20:
            if loop.tick % 10 == 0:
                seq += 1
                send(srv, c, json.dumps({"v": 2, "seq": seq, "vx": 0.25, "wz": -0.1}).encode())
            loop.next_tick()
        a, b = loop.builder.c.offsets()["command"]
        rec = getattr(loop, "last_record", None)  # the loop's record where it emits one
        obs = rec.observation if rec is not None else loop.last_obs
        assert obs[a:b] == pytest.approx([0.25, 0.0, -0.1])
        loop.run_for(0.6)  # operator gone: nothing sent for longer than the 0.5 s timeout
        for _ in range(30):  # the stale command ramps to zero over 0.5 s, then the robot stands
            loop.next_tick()
        assert loop.state == State.STAND
    finally:
        rt.close()


@pytest.mark.realtime
def test_rejects_reach_the_status_the_summary_and_the_log(clock, link, caplog):
    from spiderbot_rt.daemon import format_summary
    caplog.set_level(logging.INFO, "spiderbot.teleop")
    srv = link()
    c = console(srv)
    send(srv, c, b"junk", expect=False)
    send(srv, c, b'{"v": 2, "seq": 1}')
    assert reply(c)["rejects"] == {"malformed": 1}
    summary = srv.stop()
    assert summary == {"accepted": 1, "received": 2, "rejects": {"malformed": 1}}
    assert "rejected: malformed 1" in format_summary({"final_state": "SHUTDOWN", "teleop": summary})
    assert any("malformed 1" in r.getMessage() for r in caplog.records)


@pytest.mark.realtime
def test_fallback_until_the_first_teleop_command(clock, link):
    srv = TeleopServer(TeleopConfig(port=0), 0.5, fallback=FixedCommand(Command(vx=0.1, source="cli")),
                       clock_ns=clock.now_ns)
    try:
        assert srv.latest(clock.now_ns()).vx == 0.1
    finally:
        srv.sock.close()


def test_gamepad_mapping_deadzone_and_deadman():
    from spiderbot_rt.teleop.gamepad import command_from_axes, normalise
    assert normalise(128, 0, 255) == 0.0            # centre, inside the deadzone
    assert normalise(255, 0, 255) == pytest.approx(1.0)
    assert normalise(0, 0, 255) == pytest.approx(-1.0, abs=0.01)
    assert command_from_axes(0.0, -1.0, 0.5, deadman=True) == (0.5, -0.0, -0.25)
    assert command_from_axes(0.0, -1.0, 0.5, deadman=False) == (0.0, 0.0, 0.0)


@pytest.mark.realtime
def test_a_storm_that_overflows_the_shared_queue_leaves_the_operators_lane(clock, key_file, link):
    """The gate is paused (SIGSTOP) while 2,048 loopback addresses fill the shared socket's queue far
    beyond its size; the operator's commands, sent into the same storm, all arrive once it resumes."""
    import signal
    srv, operator = link(key_file, max_rate_hz=1e4), client()
    send(srv, operator, signed(now_us(), vx=0.1))  # accepted once: the gate opens the operator's lane
    time.sleep(0.2)
    storm = []
    for i in range(2048):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((f"127.1.{i // 250}.{i % 250 + 1}", 0))
        storm.append(s)
    os.kill(srv._proc.pid, signal.SIGSTOP)
    try:
        junk = b'{"v":2,"id":"op","seq":1}\n' + b"0" * 64 + b"x" * 300
        for rnd in range(12):  # ~9 MB of junk against a 1 MB (kernel-capped) receive buffer
            for s in storm:
                try:
                    s.sendto(junk, srv.address)
                except OSError:
                    pass
            operator.sendto(signed(now_us(), vx=0.2), srv.address)
    finally:
        os.kill(srv._proc.pid, signal.SIGCONT)
    assert srv.pump_until(1 + 12, 20.0), srv.accepted
    assert srv.latest(clock.now_ns()).vx == 0.2
    for s in storm:
        s.close()


def test_teleop_config_keys_are_validated():
    from conftest import CONFIG
    from spiderbot_rt.robot.config import load_config
    from spiderbot_rt.yamlsrc import ConfigError
    text = open(CONFIG).read()
    cfg = load_config(CONFIG, text.replace('key_file: ""', 'key_file: ""\n  state_dir: st\n  clock_window_s: 5\n'
                                                           '  max_senders: 3'))
    assert (cfg.teleop.state_dir, cfg.teleop.clock_window_s, cfg.teleop.max_senders) == ("st", 5.0, 3)
    with pytest.raises(ConfigError, match="clock_window_s"):
        load_config(CONFIG, text.replace('key_file: ""', 'key_file: ""\n  clock_window_s: -1'))


@pytest.mark.realtime
def test_a_dead_gate_is_logged_and_the_command_goes_stale(clock, caplog):
    import signal
    caplog.set_level(logging.INFO, "spiderbot.teleop")
    srv = TeleopServer(TeleopConfig(port=0), 0.5, clock_ns=clock.now_ns).start()
    try:
        c = console(srv)
        c.sendto(b'{"v": 2, "seq": 1, "vx": 0.3}', srv.address)
        end = time.monotonic() + 5
        while srv.accepted < 1 and time.monotonic() < end:
            time.sleep(0.01)
        assert srv.latest(clock.now_ns()).vx == 0.3
        os.kill(srv._proc.pid, signal.SIGKILL)
        end = time.monotonic() + 5
        while not srv._gate_lost and time.monotonic() < end:
            time.sleep(0.01)
        assert any("gate process ended" in r.getMessage() for r in caplog.records)
        clock.advance_ns(600_000_000)
        cmd = srv.latest(clock.now_ns())
        assert not cmd.fresh and cmd.vx == 0.0
    finally:
        srv.stop()


def test_teleop_cli_with_a_short_key_is_one_line_exit_2(tmp_path):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    k = tmp_path / "k"
    k.write_bytes(b"tiny")
    os.chmod(k, 0o600)
    r = CliRunner().invoke(main, ["teleop", "--key", str(k), "send"])
    assert r.exit_code == 2 and "4 bytes, at least 16" in r.output and "Traceback" not in r.output


@pytest.mark.realtime
def test_an_unkeyed_udp_estop_cannot_poison_the_consoles_sequence(config, clock, world, link):
    """Unkeyed, any local user may e-stop over UDP, naming any id. One with the console operator's id
    (the host name, the same for every local user) and a huge seq stops the robot, as it should; it must
    not move that operator's sequence floor: the console's reset and drive with ordinary seqs are still
    taken. Judged from the simulated servos' torque registers."""
    from spiderbot_rt import runtime
    from spiderbot_rt.control.safety import State
    srv = link(max_rate_hz=1e5)
    c, evil = console(srv), client()
    rt = runtime.build(config, clock=clock, world=world, commands=srv, observers=[srv])
    loop = rt.loop
    host = "robot-pi"
    try:
        loop.start()
        for _ in range(100):
            loop.next_tick()
        send(srv, evil, json.dumps({"v": 2, "id": host, "seq": 2 ** 52, "estop": True}).encode())
        loop.next_tick()
        assert loop.state == State.ESTOP
        assert all(s.get("torque_enable") == 0 for s in world.servos.values())
        seq = now_us()
        send(srv, c, json.dumps({"v": 2, "id": host, "seq": seq, "reset": True}).encode())
        loop.next_tick()
        assert loop.state == State.STANDUP
        assert any(s.get("torque_enable") == 1 for s in world.servos.values())
        send(srv, c, json.dumps({"v": 2, "id": host, "seq": seq + 1, "vx": 0.1, "mode": "walk"}).encode())
        assert not srv.gate_stats.get("rejects", {}).get("old_seq")
    finally:
        rt.close()


def test_a_udp_flood_refused_as_not_console_leaves_the_consoles_rate_alone():
    """Unkeyed: UDP may only e-stop, so a local flood of drive datagrams (any ids, fresh seqs) is refused
    as not_console; it must not spend the gate's shared rate budget, or the console's own commands would
    come back rate_total while the flood lasts."""
    t = [0]
    g = Gate(None, max_rate_hz=50.0, console_uids={0}, clock_ns=lambda: t[0], wall_us=lambda: t[0] // 1000)
    seq = 1
    for k in range(2000):           # 2000 datagrams in 1 s from 500 ids
        t[0] += 500_000
        seq += 1
        data = json.dumps({"v": 2, "id": f"flood{k % 500}", "seq": seq, "vx": 0.3, "mode": "walk"}).encode()
        assert g.handle(data, ("127.0.0.1", 40000 + k % 500)) is None
        if k % 50 == 0:             # the console drives at 40 Hz meanwhile
            seq += 1
            mine = json.dumps({"v": 2, "id": "op", "seq": seq, "vx": 0.1, "mode": "walk"}).encode()
            assert g.handle(mine, ("console", 0), uid=0) is not None, g.rejects
    assert g.rejects["not_console"] == 2000 and not g.rejects["rate_total"]
