"""Per-operator keys, roles and a reset's authority, the console rule without a key, and sequence
state that one skewed clock cannot poison: real UDP sockets on loopback through the real gate process
(the loop's side pumped by the test, on a simulated clock)."""

import json
import logging
import os
import socket
import subprocess
import sys
import time

import pytest

from spiderbot_rt.robot.config import TeleopConfig
from spiderbot_rt.teleop import gate as gate_mod
from spiderbot_rt.teleop.gate import Gate
from spiderbot_rt.teleop.keys import add_to_table, write_operator_key
from spiderbot_rt.teleop.server import TeleopServer
from spiderbot_rt.teleop.wire import (KeyTable, TeleopCommand, TeleopError, decode_reply, encode, load_key,
                                      new_operator_key)

KEY = b"0123456789abcdef0123456789abcdef"


def now_us() -> int:
    return time.time_ns() // 1000


@pytest.fixture
def keys(tmp_path):
    """A robot key table with alice and bob (operators), olga (observer) and sam (supervisor), and each
    one's signer, as an operator's machine holds it."""
    table = str(tmp_path / "teleop-keys")
    signers = {}
    for kid, role in (("alice", "operator"), ("bob", "operator"), ("olga", "observer"), ("sam", "supervisor")):
        path = str(tmp_path / f"{kid}.key")
        add_to_table(table, kid, role, write_operator_key(path, kid))
        signers[kid] = load_key(path)
    return table, signers


@pytest.fixture
def server(clock, tmp_path):
    opened = []

    def make(**cfg):
        srv = TeleopServer(TeleopConfig(port=0, **cfg), 0.5, clock_ns=clock.now_ns, state_dir=str(tmp_path / "st"))
        opened.append(srv)
        return srv.start(pump_thread=False)
    yield make
    for srv in opened:
        if srv._pipe is not None:
            srv.stop()


def udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(3.0)
    return s


def answer(srv, sock, data, seq):
    """Send one datagram, pump the server until its answer to ``seq`` (a status or a NACK) arrives."""
    sock.sendto(data, srv.address)
    end = time.monotonic() + 5
    sock.setblocking(False)
    try:
        while time.monotonic() < end:
            srv.pump(0.02)
            try:
                r = decode_reply(sock.recv(4096), None)
            except BlockingIOError:
                continue
            if r and (r.get("ack") == seq or r.get("nack") == seq):
                return r
    finally:
        sock.settimeout(3.0)
    raise AssertionError(f"no answer to {seq}")


def cmd(signer, seq=None, sender="laptop", to="spiderbot", **fields):
    seq = seq or now_us()
    return seq, encode(TeleopCommand(seq, sender=sender, to=to, **fields), signer)


@pytest.mark.realtime
def test_a_reset_is_taken_only_from_the_operator_who_latched_or_a_supervisor(clock, keys, server, caplog):
    caplog.set_level(logging.INFO, "spiderbot.teleop")
    table, k = keys
    srv, c = server(keys_file=table), udp()
    seq, d = cmd(k["alice"], vx=0.2)
    assert answer(srv, c, d, seq)["type"] == "status" and srv.latest(clock.now_ns()).vx == pytest.approx(0.2)
    seq, d = cmd(k["olga"], vx=0.2)                       # an observer may not drive
    assert answer(srv, c, d, seq)["reason"] == "role"
    seq, d = cmd(k["alice"], estop=True)
    st = answer(srv, c, d, seq)
    assert st["estop_latched"] and st["estop_by"] == ["alice"]
    assert srv.latest(clock.now_ns()).estop

    for who, reason in (("bob", "not_owner"), ("olga", "role")):   # another operator; an observer
        seq, d = cmd(k[who], reset=True, mode="stand")
        assert answer(srv, c, d, seq)["reason"] == reason, who
        assert srv.latest(clock.now_ns()).estop, who       # still latched
    forged = cmd(k["bob"], reset=True, mode="stand")[1].replace(b'"kid":"bob"', b'"kid":"alice"')
    c.sendto(forged, srv.address)                          # bob's signature under alice's name
    seq, d = cmd(k["alice"], sender="fleet-cli", reset=True, mode="stand")  # alice's key, another client
    st = answer(srv, c, d, seq)
    assert st["type"] == "status"
    r = srv.latest(clock.now_ns())
    assert r.reset and not r.estop and r.source == "udp:alice/fleet-cli"
    assert srv.gate_stats["rejects"]["bad_sig"] == 1 and srv.rejects["not_owner"] == 1

    # an observer's e-stop is taken; only its latcher (an observer may not reset) or a supervisor clears it
    seq, d = cmd(k["olga"], estop=True)
    assert answer(srv, c, d, seq)["type"] == "status" and srv.latest(clock.now_ns()).estop
    seq, d = cmd(k["alice"], reset=True, mode="stand")
    assert answer(srv, c, d, seq)["reason"] == "not_owner"
    seq, d = cmd(k["sam"], reset=True, mode="stand")
    assert answer(srv, c, d, seq)["type"] == "status" and srv.latest(clock.now_ns()).reset
    msgs = [rec.getMessage() for rec in caplog.records]
    assert any("reset from bob/laptop REFUSED (not_owner: e-stop latched by alice" in m for m in msgs)
    assert any("reset from sam/laptop (role supervisor" in m for m in msgs)
    assert any("reset from alice/fleet-cli (role operator" in m for m in msgs)


@pytest.mark.realtime
def test_reset_by_operator_lets_any_operator_clear_it(clock, keys, server):
    table, k = keys
    srv, c = server(keys_file=table, reset_by="operator"), udp()
    seq, d = cmd(k["alice"], estop=True)
    answer(srv, c, d, seq)
    assert srv.latest(clock.now_ns()).estop
    seq, d = cmd(k["bob"], reset=True, mode="stand")
    assert answer(srv, c, d, seq)["type"] == "status" and srv.latest(clock.now_ns()).reset


@pytest.mark.realtime
def test_the_taken_estop_is_acknowledged_when_the_loop_takes_it(clock, keys, server):
    table, k = keys
    srv, c = server(keys_file=table), udp()
    seq, d = cmd(k["alice"], estop=True)
    first = answer(srv, c, d, seq)
    assert first["last_estop"] is None  # accepted, not yet taken
    assert srv.latest(clock.now_ns()).estop
    srv.pump(0.0)  # the teleop thread's turn: the second status, from after the loop took it
    c.setblocking(True)
    second = decode_reply(c.recv(4096), None)
    assert second["ack"] == seq and second["last_estop"] == seq


@pytest.mark.realtime
def test_an_estop_is_never_refused_for_its_sequence_or_the_rate(clock, keys, server):
    table, k = keys
    srv, c = server(keys_file=table, max_rate_hz=5.0), udp()
    seq, estop = cmd(k["alice"], estop=True)
    answer(srv, c, estop, seq)
    assert srv.latest(clock.now_ns()).estop
    seq, d = cmd(k["alice"], reset=True, mode="stand")
    answer(srv, c, d, seq)
    assert srv.latest(clock.now_ns()).reset
    for _ in range(12):  # past the command rate's burst of 10: drive commands are refused ...
        seq, d = cmd(k["alice"], vx=0.1)
        c.sendto(d, srv.address)
    seq, d = cmd(k["alice"], vx=0.1)
    assert answer(srv, c, d, seq)["reason"] == "rate"
    # ... an e-stop is not, nor is the replay of an old one (it can only make the robot safer)
    r = answer(srv, c, estop, json.loads(estop.split(b"\n")[0])["seq"])
    assert r["type"] == "status" and srv.latest(clock.now_ns()).estop
    seq, late = cmd(k["alice"], seq=now_us() - 3_600_000_000, estop=True)  # an hour outside the window
    assert answer(srv, c, late, seq)["type"] == "status"


@pytest.mark.realtime
def test_an_unkeyed_robot_takes_drive_and_reset_only_from_its_console(clock, server):
    """Without a key: an e-stop from anyone on loopback; a reset (or a drive command) only from the
    daemon's own user or root. The other user here is a real process running as nobody."""
    if os.geteuid() != 0:
        pytest.skip("needs root to run a sender as another user")
    srv = server()
    c = udp()
    other = subprocess.Popen([sys.executable, "-c", OTHER_USER, str(srv.address[1])], stdout=subprocess.PIPE,
                             stdin=subprocess.PIPE, text=True)
    try:
        out = []
        for line in ('{"v": 2, "seq": 1, "vx": 0.3}', '{"v": 2, "seq": 2, "estop": true}',
                     '{"v": 2, "seq": 3, "reset": true}'):
            other.stdin.write(line + "\n")
            other.stdin.flush()
            end = time.monotonic() + 5
            while True:  # the gate looks the sender's socket up while the sender waits for the answer
                srv.pump(0.05)
                import select
                if select.select([other.stdout], [], [], 0)[0]:
                    out.append(json.loads(other.stdout.readline()))
                    break
                assert time.monotonic() < end, "no answer to the other user"
        drive, estop, reset = out
        assert (drive["type"], drive["reason"]) == ("nack", "not_console")
        assert estop["type"] == "status"
        assert (reset["type"], reset["reason"]) == ("nack", "not_console")
        assert srv.latest(clock.now_ns()).estop and srv.latest(clock.now_ns()).estop  # still latched
        # the console (this process: root) resets it
        r = answer(srv, c, b'{"v": 2, "seq": 4, "reset": true}', 4)
        assert r["type"] == "status" and srv.latest(clock.now_ns()).reset
        assert srv.gate_stats["rejects"] == {"not_console": 2}
    finally:
        other.stdin.close()
        other.wait(timeout=10)


OTHER_USER = """
import os, socket, sys
os.setgid(65534); os.setuid(65534)
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); s.settimeout(5)
for line in sys.stdin:
    s.sendto(line.strip().encode(), ("127.0.0.1", int(sys.argv[1])))
    print(s.recv(4096).decode(), flush=True)
"""


def test_one_skewed_identity_evicted_does_not_block_new_identities(monkeypatch):
    """A sender whose clock runs 50 s fast is accepted (inside the 60 s window); once enough newer
    identities push it out of every table, what it leaves behind is clamped to the robot's clock, so a
    new identity's e-stops and commands are still taken."""
    monkeypatch.setattr(gate_mod, "RETIRED", 16)
    wall = [now_us()]
    g = Gate(KEY, max_senders=4, max_rate_hz=1e6, wall_us=lambda: wall[0])

    def signed(seq, sender, **f):
        return encode(TeleopCommand(seq, sender=sender, to="spiderbot", **f), KEY)
    assert g.handle(signed(wall[0] + 50_000_000, "skewed"), ("127.0.0.1", 1))
    for i in range(40):  # 4 live + 16 retired: "skewed" falls out of both
        wall[0] += 1000
        assert g.handle(signed(wall[0], f"s{i}"), ("127.0.0.2", 1))
    assert "skewed" not in g.senders and "skewed" not in g.retired
    assert g.floors[""] <= wall[0]  # clamped: not the skewed seq, 50 s ahead
    wall[0] += 1000
    assert g.handle(signed(wall[0], "newcomer", estop=True), ("127.0.0.3", 1)).estop
    wall[0] += 1000
    assert g.handle(signed(wall[0], "another"), ("127.0.0.4", 1))
    assert not g.rejects


@pytest.mark.realtime
def test_the_clock_window_nack_says_which_clock_looks_wrong(clock, keys, server):
    table, k = keys
    srv, c = server(keys_file=table, clock_window_s=5.0), udp()
    seq, d = cmd(k["alice"], seq=now_us() + 50_000_000, vx=0.1)
    r = answer(srv, c, d, seq)
    assert r["reason"] == "clock_window" and 49 < r["skew_s"] < 51
    synced = gate_mod.robot_clock_synced()
    assert r["robot_clock_synced"] == synced and r["clock"] == ("robot" if synced is False else "sender")


@pytest.mark.realtime
def test_nacks_stay_within_ten_in_any_second(keys, server):
    table, k = keys
    srv, c = server(keys_file=table), udp()
    seq, d = cmd(k["alice"], vx=0.1)
    answer(srv, c, d, seq)
    t0 = time.monotonic()
    for _ in range(60):  # 60 rejected datagrams in about a second
        c.sendto(cmd(k["alice"], to="r9", vx=0.1)[1], srv.address)
        time.sleep(0.015)
    c.setblocking(False)
    nacks, end = [], time.monotonic() + 1.0
    while time.monotonic() < end:
        srv.pump(0.02)
        try:
            r = decode_reply(c.recv(4096), None)
        except BlockingIOError:
            continue
        if r.get("type") == "nack":
            nacks.append(time.monotonic())
    elapsed = time.monotonic() - t0
    assert 5 <= len(nacks) <= 10 + 5 * (elapsed - 1.0) + 1, (len(nacks), elapsed)


def test_key_files_are_checked(tmp_path):
    data, pub = new_operator_key("alice")
    p = tmp_path / "alice.key"
    p.write_bytes(data)
    os.chmod(p, 0o644)
    with pytest.raises(TeleopError, match="chmod 600"):
        load_key(str(p))
    os.chmod(p, 0o600)
    assert load_key(str(p)).kid == "alice" and load_key(str(p)).public_hex() == pub
    t = tmp_path / "table"
    t.write_text(f"alice operator {pub}\n")
    os.chmod(t, 0o664)
    with pytest.raises(TeleopError, match="writable by group"):
        KeyTable.load(str(t))
    os.chmod(t, 0o644)
    assert KeyTable.load(str(t)).roles == {"alice": "operator"}
    t.write_text(f"alice admin {pub}\n")
    with pytest.raises(TeleopError, match=":1: expected"):
        KeyTable.load(str(t))
    with pytest.raises(TeleopError, match="not both"):
        TeleopServer(TeleopConfig(port=0, key_file=str(p), keys_file=str(t)))
    with pytest.raises(TeleopError, match="private key"):  # an operator's private key never on a robot
        TeleopServer(TeleopConfig(port=0, key_file=str(p)))


def test_service_install_makes_the_table_and_an_operator_key_with_the_right_modes(tmp_path, capsys):
    from spiderbot_rt.service.install import _make_keys
    table, key = str(tmp_path / "etc" / "teleop-keys"), str(tmp_path / "operator.key")
    _make_keys(table, key)
    assert os.stat(table).st_mode & 0o777 == 0o644 and os.stat(key).st_mode & 0o777 == 0o600
    signer = load_key(key)
    assert KeyTable.load(table).roles == {"operator": "operator"}
    assert KeyTable.load(table).public["operator"].hex() == signer.public_hex()
    out = capsys.readouterr().out
    assert "scp" in out and "shred" in out and key in out
    with pytest.raises(TeleopError, match="exists"):
        _make_keys(table, key)  # never overwrites a key
