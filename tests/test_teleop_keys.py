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
    """Without a key: an e-stop from anyone on loopback UDP, and nothing else from UDP (root's datagrams
    included); drive and reset only through the console socket, from the daemon's own user or root as
    the kernel attached it to the datagram (SCM_CREDENTIALS). The other user here is a real process
    running as nobody; the socket is opened to it (chmod 666) so its datagrams reach the uid check."""
    if os.geteuid() != 0:
        pytest.skip("needs root to run a sender as another user")
    import tempfile
    from spiderbot_rt.teleop.client import Sender
    where = tempfile.mkdtemp(prefix="console-", dir="/tmp")  # pytest's tmp_path is 700: nobody can reach it
    srv = server(console_socket=os.path.join(where, "teleop.sock"))
    assert srv.console_path and os.stat(srv.console_path).st_mode & 0o777 == 0o600
    c = udp()

    def other_user(target: str, lines):
        proc = subprocess.Popen([sys.executable, "-c", OTHER_USER, target], stdout=subprocess.PIPE,
                                stdin=subprocess.PIPE, text=True)
        out = []
        try:
            for line in lines:
                proc.stdin.write(line + "\n")
                proc.stdin.flush()
                end = time.monotonic() + 5
                while True:
                    srv.pump(0.05)
                    import select
                    if select.select([proc.stdout], [], [], 0)[0]:
                        out.append(json.loads(proc.stdout.readline()))
                        break
                    assert time.monotonic() < end, "no answer to the other user"
        finally:
            proc.stdin.close()
            proc.wait(timeout=10)
        return out
    drive, estop, reset = other_user(str(srv.address[1]), ['{"v": 2, "seq": 1, "vx": 0.3}',
                                                           '{"v": 2, "seq": 2, "estop": true}',
                                                           '{"v": 2, "seq": 3, "reset": true}'])
    assert (drive["type"], drive["reason"]) == ("nack", "not_console")
    assert estop["type"] == "status"
    assert (reset["type"], reset["reason"]) == ("nack", "not_console")
    assert srv.latest(clock.now_ns()).estop and srv.latest(clock.now_ns()).estop  # still latched
    r = answer(srv, c, b'{"v": 2, "seq": 4, "reset": true}', 4)     # root, but over UDP: not the console
    assert (r["type"], r["reason"]) == ("nack", "not_console") and srv.latest(clock.now_ns()).estop
    os.chmod(srv.console_path, 0o666)
    os.chmod(where, 0o755)
    (r,) = other_user(srv.console_path, ['{"v": 2, "seq": 5, "reset": true}'])
    assert (r["type"], r["reason"]) == ("nack", "not_console")     # nobody, on the console: refused
    assert srv.latest(clock.now_ns()).estop
    console = Sender("", 0, console=srv.console_path)              # the console (this process: root)
    console.send(reset=True, mode="stand")
    end = time.monotonic() + 5
    while srv.accepted < 2 and time.monotonic() < end:
        srv.pump(0.05)
    r = srv.latest(clock.now_ns())
    assert r.reset and r.source.startswith("console:")
    assert console.poll_status(2.0)["type"] == "status"             # the reply comes back on the console
    console.send(vx=0.3)
    while srv.accepted < 3 and time.monotonic() < end:
        srv.pump(0.05)
    assert srv.latest(clock.now_ns()).vx == pytest.approx(0.3)
    assert srv.gate_stats["rejects"] == {"not_console": 4}
    srv.stop()
    assert not os.path.exists(srv.console_path)                     # removed at the end
    os.rmdir(where)


OTHER_USER = """
import os, socket, sys
os.setgid(65534); os.setuid(65534)
target = sys.argv[1]
if target.isdigit():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); to = ("127.0.0.1", int(target))
else:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM); s.bind(""); to = target
s.settimeout(5)
for line in sys.stdin:
    s.sendto(line.strip().encode(), to)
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
    before = open(key, "rb").read()
    with pytest.raises(TeleopError, match="already in the table"):
        _make_keys(table, key)  # never overwrites a key
    assert open(key, "rb").read() == before


def test_service_install_keeps_an_operator_key_left_when_the_table_is_gone(tmp_path):
    """An earlier install's /root/spiderbot-operator.key survives, the table does not: the key step
    puts that key's public half into a new table (before: the O_EXCL write raised an uncaught
    TeleopError after the venv and the config were installed); a step's error is one line, exit 1
    (review2 finding 8)."""
    from spiderbot_rt.service.install import Step, _make_keys, execute
    table, key = str(tmp_path / "etc" / "teleop-keys"), str(tmp_path / "operator.key")
    _make_keys(table, key, echo=lambda *_: None)
    before = open(key, "rb").read()
    os.unlink(table)
    out = []
    _make_keys(table, key, echo=out.append)
    assert open(key, "rb").read() == before and "kept the operator key 'operator'" in out[0]
    assert KeyTable.load(table).public["operator"].hex() == load_key(key).public_hex()
    os.unlink(table)
    with open(key, "wb") as f:
        f.write(b"s" * 32)   # a shared key where the operator key was: refused in one line
    out = []
    rc = execute([Step("keys", action=lambda: _make_keys(table, key, echo=out.append)),
                  Step("never reached", action=lambda: out.append("reached"))], False, out.append,
                 need_root=False)
    assert rc == 1 and out[-1].startswith("error: step 1 failed:") and "not an operator key" in out[-1], out
    assert not os.path.exists(table)


def test_an_estop_after_a_reset_the_loop_has_not_taken_yet_is_not_lost(clock, keys, server):
    """alice latches and resets; bob's e-stop (carrying a walk at 1 m/s, as any datagram may) arrives
    before the loop has taken the reset. The e-stop wins: the queued reset is dropped, the loop gets the
    e-stop edge and stays latched, and the e-stop's velocities never reach it."""
    table, k = keys
    srv, c = server(keys_file=table), udp()
    seq, d = cmd(k["alice"], estop=True)
    answer(srv, c, d, seq)
    assert srv.latest(clock.now_ns()).estop
    seq, d = cmd(k["alice"], reset=True, mode="stand")
    assert answer(srv, c, d, seq)["type"] == "status"          # accepted; the loop has not taken it yet
    bob_seq, d = cmd(k["bob"], estop=True, vx=1.0, mode="walk")
    assert answer(srv, c, d, bob_seq)["estop_latched"]
    taken = []
    for _ in range(3):
        taken.append(srv.latest(clock.now_ns()))
        clock.advance_ns(20_000_000)
    assert not any(t.reset for t in taken), taken
    assert all(t.estop and t.vx == 0.0 and t.mode == "stand" for t in taken), taken
    assert taken[0].sequence == bob_seq and taken[0].source == "udp:bob/laptop"
    srv.pump(0.0)
    st = srv.status()
    assert st["estop_latched"] and st["last_estop"] == bob_seq and st["estop_by"] == ["alice", "bob"]
    # and a fresh e-stop's velocities are never the loop's command, after the reset either
    seq, d = cmd(k["sam"], reset=True, mode="stand")
    answer(srv, c, d, seq)
    assert srv.latest(clock.now_ns()).reset
    seq, d = cmd(k["alice"], estop=True, vx=1.0, mode="walk")
    answer(srv, c, d, seq)
    first = srv.latest(clock.now_ns())
    assert first.estop and first.vx == 0.0
    assert srv.latest(clock.now_ns()).vx == 0.0


def _estop_record():
    """What the loop's first tick record says after a restart that was latched in ESTOP (state.json)."""
    import types
    return types.SimpleNamespace(state="ESTOP", torque_on=False, battery_v=7.9, tick=1, faults=[])


def test_who_latched_the_estop_survives_a_restart(clock, keys, tmp_path):
    """The e-stop latch persists across a restart (the daemon starts in ESTOP), so who latched it must
    too: after the restart bob still may not clear alice's e-stop, not even in the moment before the
    loop's first tick; alice may. Once the loop has left ESTOP after her reset, the next start knows of
    no latcher."""
    import types
    table, k = keys
    st = str(tmp_path / "st")

    def start():
        return TeleopServer(TeleopConfig(port=0, keys_file=table), 0.5, clock_ns=clock.now_ns,
                            state_dir=st).start(pump_thread=False)
    c = udp()
    srv = start()
    try:
        seq, d = cmd(k["alice"], estop=True)
        answer(srv, c, d, seq)
        assert srv.latest(clock.now_ns()).estop
    finally:
        srv.stop()                                           # systemd: Restart=on-failure
    srv = start()
    try:
        seq, d = cmd(k["bob"], reset=True, mode="stand")      # before the loop's first tick
        assert answer(srv, c, d, seq)["reason"] == "not_owner"
        srv.on_tick(_estop_record())
        seq, d = cmd(k["bob"], reset=True, mode="stand")
        r = answer(srv, c, d, seq)
        assert r["reason"] == "not_owner" and not srv._edges
        assert srv.status()["estop_by"] == ["alice"]
        # (alice's key from another client: the restart pads laptop's saved seq by a second)
        seq, d = cmd(k["alice"], sender="tablet", reset=True, mode="stand")
        assert answer(srv, c, d, seq)["type"] == "status" and srv.latest(clock.now_ns()).reset
        srv.on_tick(types.SimpleNamespace(state="STANDUP", torque_on=True, battery_v=7.9, tick=2, faults=[]))
        srv.pump(0.0)           # the loop left ESTOP: the teleop thread acks it and forgets alice
    finally:
        srv.stop()
    srv = start()
    try:
        srv.on_tick(_estop_record())                         # latched again, by nobody known to teleop
        seq, d = cmd(k["bob"], sender="tablet", reset=True, mode="stand")
        assert answer(srv, c, d, seq)["type"] == "status"
    finally:
        srv.stop()


def test_junk_in_one_senders_lane_does_not_hold_up_anothers_estop(clock, keys, server):
    """Junk spoofed from bob's address, shaped like bob's signed datagrams (each costs the gate an
    Ed25519 check), fills bob's lane while alice e-stops from hers. The gate serves the lanes round-robin,
    one datagram of each in turn: alice's e-stop is checked after at most a couple of bob's junk, not
    after a batch of 256 of them. The gate process is stopped while both queue, so the order is the gate's
    choice, not the machine's load."""
    import signal
    table, k = keys
    srv = server(keys_file=table)
    bob, alice = udp(), udp()
    for who, sock in (("bob", bob), ("alice", alice), ("alice", alice), ("bob", bob)):
        # bob's lane first (the gate looks at it first) and last (where the gate may be stopped, mid-lane);
        # each lane exists once a second datagram is answered
        seq, d = cmd(k[who], vx=0.1)
        answer(srv, sock, d, seq)
    junk = b'{"v":2,"id":"laptop","kid":"bob","to":"spiderbot","seq":1,"vx":0.1}\n' + b"0" * 128
    seen_at_estop = []
    accept = srv._accept

    def spy(msg):
        if msg["estop"]:
            seen_at_estop.append(srv.gate_stats.get("rejects", {}).get("bad_sig", 0))
        accept(msg)
    srv._accept = spy
    os.kill(srv._proc.pid, signal.SIGSTOP)
    try:
        _wait_stopped(srv._proc.pid)
        for _ in range(300):
            bob.sendto(junk, srv.address)
        seq, d = cmd(k["alice"], estop=True)
        alice.sendto(d, srv.address)
    finally:
        os.kill(srv._proc.pid, signal.SIGCONT)
    end = time.monotonic() + 30
    while not seen_at_estop and time.monotonic() < end:
        srv.pump(0.05)
    assert seen_at_estop and seen_at_estop[0] <= 3, seen_at_estop
    end = time.monotonic() + 30
    while srv.gate_stats.get("rejects", {}).get("bad_sig", 0) < 300 and time.monotonic() < end:
        srv.pump(0.05)
    assert srv.gate_stats["rejects"]["bad_sig"] == 300       # every junk datagram was read and checked
    assert srv.gate_stats["lanes"]["bob/laptop"]["rejected"] == 300


def _wait_stopped(pid: int, timeout: float = 10.0) -> None:
    """Until the kernel reports ``pid`` stopped (SIGSTOP is asynchronous)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with open(f"/proc/{pid}/stat") as f:
            if f.read().rsplit(")", 1)[1].split()[0] == "T":
                return
        time.sleep(0.005)
    raise AssertionError("the gate did not stop")


RACER = """
import json, os, socket, sys, time
port, shared = int(sys.argv[1]), int(sys.argv[2])
os.setgid(65534); os.setuid(65534)
junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for i in range(10):
    for _ in range(200):   # keep the gate busy, so it reads the reset after the sender has gone
        junk.sendto(b'{"v":2,"seq":1,"vx":"x"}', ("127.0.0.1", port))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", shared))   # beside root's 0.0.0.0:shared (SO_REUSEADDR: any user may)
    s.sendto(json.dumps({"v": 2, "seq": 100 + i, "reset": True}).encode(), ("127.0.0.1", port))
    s.close()
    time.sleep(0.05)
"""


@pytest.mark.realtime
def test_another_user_cannot_pass_for_the_console_by_sharing_a_roots_port(clock, server):
    """The console rule must not guess the sender from who owns its source port: a root socket bound to
    0.0.0.0:P with SO_REUSEADDR (dhclient-style) lets user nobody bind 127.0.0.1:P too, send a reset and
    close before the gate looks /proc/net/udp up, which then finds only root's socket. Unkeyed UDP now
    takes only e-stops; none of nobody's resets is taken."""
    if os.geteuid() != 0:
        pytest.skip("needs root to run a sender as another user")
    srv = server()
    svc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    svc.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    svc.bind(("0.0.0.0", 0))
    try:
        subprocess.run([sys.executable, "-c", RACER, str(srv.address[1]), str(svc.getsockname()[1])],
                       timeout=60, check=True)
        end = time.monotonic() + 10
        while srv.gate_stats.get("received", 0) < 2010 and time.monotonic() < end:
            srv.pump(0.05)
        assert srv.gate_stats["received"] >= 2000
        assert srv.accepted == 0 and not srv._edges, (srv.accepted, srv.gate_stats["rejects"])
        assert srv.gate_stats["rejects"].get("not_console") == 10
    finally:
        svc.close()


@pytest.mark.realtime
def test_a_reset_the_loop_refuses_keeps_who_latched(config, clock, world, keys, server):
    """alice latches; bob's reset is refused here (not_owner). The robot is tipped over, so alice's reset,
    which teleop accepts and the loop takes, is refused by the loop (tilt): it stays in ESTOP with torque
    off. Teleop must still know alice latched it: bob's reset is refused again, and alice's later one,
    once the robot is upright, clears it. Judged from the simulated servos' torque registers."""
    import math

    from spiderbot_rt import runtime
    from spiderbot_rt.control.safety import State
    table, k = keys
    srv, c = server(keys_file=table), udp()
    rt = runtime.build(config, clock=clock, world=world, commands=srv, observers=[srv])  # as the daemon does
    loop = rt.loop

    def torque_off():
        return all(s.get("torque_enable") == 0 for s in world.servos.values())

    def ticks(n):
        for _ in range(n):
            loop.next_tick()
            srv.pump(0.0)  # the teleop thread's turn: acks, and judging a taken reset

    try:
        loop.start()
        ticks(100)
        seq, d = cmd(k["alice"], estop=True)
        assert answer(srv, c, d, seq)["type"] == "status"
        ticks(2)
        assert loop.state == State.ESTOP and torque_off()
        seq, d = cmd(k["bob"], reset=True, mode="stand")
        assert answer(srv, c, d, seq)["reason"] == "not_owner"
        world.body.roll = math.radians(150)           # tipped over while latched
        ticks(100)
        seq, d = cmd(k["alice"], sender="tablet", reset=True, mode="stand")
        assert answer(srv, c, d, seq)["type"] == "status"   # teleop takes it: alice latched
        ticks(3)
        assert srv.status()["last_reset"] == seq           # the loop took it ...
        assert loop.state == State.ESTOP and torque_off()  # ... and refused it (tilt)
        assert srv.status()["estop_by"] == ["alice"]
        seq, d = cmd(k["bob"], sender="phone", reset=True, mode="stand")
        assert answer(srv, c, d, seq)["reason"] == "not_owner"   # still alice's e-stop
        ticks(3)
        assert loop.state == State.ESTOP and torque_off()
        world.body.roll = 0.0
        ticks(150)                                     # the attitude settles
        seq, d = cmd(k["alice"], sender="tablet", reset=True, mode="stand")
        assert answer(srv, c, d, seq)["type"] == "status"
        ticks(3)
        assert loop.state != State.ESTOP and not torque_off()
        assert srv.status()["estop_by"] == [] and srv._owners == set()
    finally:
        rt.close()


def test_an_estop_added_after_a_restart_is_saved_for_the_next_one(clock, keys, tmp_path):
    """Run 1: alice latches. Run 2 (restarted latched): bob e-stops too; that must reach the file. Run 3:
    alice alone may not clear an e-stop bob also latched; bob's reset is refused too, a supervisor's
    is taken."""
    import types
    table, k = keys
    st = str(tmp_path / "st")
    latched = types.SimpleNamespace(state="ESTOP", torque_on=False, battery_v=7.9, tick=1, faults=[])

    def start():
        return TeleopServer(TeleopConfig(port=0, keys_file=table), 0.5, clock_ns=clock.now_ns,
                            state_dir=st).start(pump_thread=False)
    c = udp()
    srv = start()
    try:
        seq, d = cmd(k["alice"], estop=True)
        answer(srv, c, d, seq)
        assert srv.latest(clock.now_ns()).estop
    finally:
        srv.stop()
    srv = start()
    try:
        srv.on_tick(latched)
        seq, d = cmd(k["bob"], estop=True)
        answer(srv, c, d, seq)
        assert srv.latest(clock.now_ns()).estop
        srv.pump(0.0)
        assert srv.status()["estop_by"] == ["alice", "bob"]
    finally:
        srv.stop()
    with open(os.path.join(st, "teleop_latch.json"), encoding="utf-8") as f:
        assert json.load(f)["owners"] == ["alice", "bob"]
    srv = start()
    try:
        srv.on_tick(latched)
        for who in ("alice", "bob"):
            seq, d = cmd(k[who], sender="tablet", reset=True, mode="stand")
            assert answer(srv, c, d, seq)["reason"] == "not_owner", who
            assert not srv.latest(clock.now_ns()).reset, who
        seq, d = cmd(k["sam"], reset=True, mode="stand")
        assert answer(srv, c, d, seq)["type"] == "status" and srv.latest(clock.now_ns()).reset
    finally:
        srv.stop()
