"""Teleop over real UDP sockets on loopback. The command timeout is judged on a simulated clock."""

import json
import os
import random
import socket

import numpy as np
import pytest

from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.robot.config import TeleopConfig
from spiderbot_rt.teleop.server import TeleopServer
from spiderbot_rt.teleop.wire import TeleopCommand, encode, load_key


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "teleop.key"
    p.write_bytes(b"0123456789abcdef0123456789abcdef")
    os.chmod(p, 0o600)
    return str(p)


def make_server(clock, key_file=""):
    srv = TeleopServer(TeleopConfig(port=0, key_file=key_file), 0.5, clock_ns=clock.now_ns)
    return srv


@pytest.fixture
def link(clock):
    """``link(key_file="")`` -> (server, client socket) on loopback; both closed after the test."""
    opened = []

    def make(key_file=""):
        srv, c = make_server(clock, key_file), client()
        opened.append((srv, c))
        return srv, c
    yield make
    for srv, c in opened:
        c.close()
        srv.sock.close()


def client():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(2.0)
    return s


def send_and_wait(srv, sock, data):
    """Send one datagram and let the server handle it synchronously (no wall-clock waits)."""
    sock.sendto(data, srv.address)
    payload, addr = srv.sock.recvfrom(65536)
    return srv.handle(payload, addr)


def test_command_accepted_clamped_and_answered(clock, link):
    srv, c = link()
    assert send_and_wait(srv, c, b'{"seq": 1, "vx": 0.9, "wz": -0.2}')
    status = json.loads(c.recv(4096))
    assert status["ack"] == 1
    cmd = srv.latest(clock.now_ns())
    assert cmd.fresh and cmd.vx == 0.5 and cmd.wz == pytest.approx(-0.2)


def test_timeout_zeroes_the_command(clock, link):
    srv, c = link()
    send_and_wait(srv, c, b'{"seq": 1, "vx": 0.3}')
    clock.advance_ns(400_000_000)
    assert srv.latest(clock.now_ns()).vx == 0.3
    clock.advance_ns(200_000_000)
    cmd = srv.latest(clock.now_ns())
    assert not cmd.fresh and cmd.vx == 0 and cmd.mode == "stand"


def test_old_and_duplicate_sequence_rejected(clock, link):
    srv, c = link()
    assert send_and_wait(srv, c, b'{"seq": 5, "vx": 0.1}')
    assert not send_and_wait(srv, c, b'{"seq": 5, "vx": 0.4}')
    assert not send_and_wait(srv, c, b'{"seq": 3, "vx": 0.4}')
    assert send_and_wait(srv, c, b'{"seq": 6, "vx": 0.2}')
    assert srv.rejects["duplicate_seq"] == 1 and srv.rejects["old_seq"] == 1
    assert srv.latest(clock.now_ns()).vx == 0.2


def test_hmac_required_when_key_set(clock, key_file, link):
    srv, c = link(key_file)
    key = load_key(key_file)
    assert not send_and_wait(srv, c, b'{"seq": 1, "vx": 0.3}')
    bad = encode(TeleopCommand(2, vx=0.3), b"wrong key wrong key wrong key!!!")
    assert not send_and_wait(srv, c, bad)
    assert send_and_wait(srv, c, encode(TeleopCommand(3, vx=0.3), key))
    assert srv.rejects["unauthenticated"] == 1 and srv.rejects["bad_hmac"] == 1
    assert srv.latest(clock.now_ns()).vx == 0.3


def test_world_readable_key_refused(tmp_path):
    p = tmp_path / "k"
    p.write_bytes(b"0123456789abcdef0123")
    os.chmod(p, 0o644)
    with pytest.raises(PermissionError, match="chmod 600"):
        load_key(str(p))


def test_non_loopback_bind_needs_key_or_explicit_opt_in():
    with pytest.raises(PermissionError, match="allow_unauthenticated"):
        TeleopServer(TeleopConfig(bind="0.0.0.0", port=0))
    srv = TeleopServer(TeleopConfig(bind="0.0.0.0", port=0, allow_unauthenticated=True))
    srv.sock.close()


def test_estop_latches_until_reset(clock, link):
    srv, c = link()
    send_and_wait(srv, c, b'{"seq": 1, "estop": true}')
    send_and_wait(srv, c, b'{"seq": 2, "vx": 0.2}')
    assert srv.latest(clock.now_ns()).estop
    send_and_wait(srv, c, b'{"seq": 3, "reset": true}')
    cmd = srv.latest(clock.now_ns())
    assert not cmd.estop and cmd.reset


def test_random_datagrams_raise_nothing_and_loop_stays_on_time(config, clock, world):
    """10,000 random datagrams through a live server thread while the loop runs on the simulated clock."""
    from spiderbot_rt import runtime
    from spiderbot_rt.control.safety import State
    srv = TeleopServer(config.teleop.__class__(port=0, max_rate_hz=1e9), 0.5,
                       fallback=FixedCommand(Command(source="test")), clock_ns=clock.now_ns).start()
    rt = runtime.build(config, clock=clock, world=world, commands=srv)
    rng = random.Random(7)
    c = client()
    try:
        rt.loop.start()
        samples = [b"", b"{", b"[]", b"null", b'{"seq": -1}', b'{"seq": 1e400}', b'{"seq": 1, "vx": "x"}',
                   b'{"seq": 2, "vx": NaN}', b'{"seq": true}', b'{"seq": 3, "mode": "fly"}', b"\xff\xfe",
                   b'{"payload": 1, "hmac": 2}', b"[" * 5000, b'{"seq": 4, "id": ' + b'"a' * 100 + b'"}']
        next_ns = clock.now_ns()
        for i in range(10_000):
            if i % 3 == 0:
                data = rng.choice(samples)
            else:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
            c.sendto(data, srv.address)
            if i % 50 == 0:
                next_ns = rt.loop._wait(next_ns)
                rt.loop.step()
        assert srv.rejects["internal"] == 0
        assert sum(srv.rejects.values()) + srv.accepted > 0
        assert rt.loop.stats.overruns == 0
        assert rt.loop.state in (State.STANDUP, State.RUNNING, State.STAND)
    finally:
        c.close()
        srv.stop()
        rt.close()


def test_command_reaches_the_observation(config, clock, world):
    from spiderbot_rt import runtime
    from spiderbot_rt.control.safety import State
    srv = make_server(clock)
    rt = runtime.build(config, clock=clock, world=world, commands=srv)
    c = client()
    try:
        loop = rt.loop
        loop.start()
        next_ns = clock.now_ns()
        seq = 0
        while loop.state != State.RUNNING or seq < 200:
            seq += 1
            send_and_wait(srv, c, json.dumps({"seq": seq, "vx": 0.25, "wz": -0.1}).encode())
            next_ns = loop._wait(next_ns)
            loop.step()
        a, b = loop.builder.c.offsets()["command"]
        assert loop.last_record.observation[a:b] == pytest.approx([0.25, 0.0, -0.1])
        clock.advance_ns(600_000_000)  # operator gone: timeout
        next_ns = clock.now_ns()
        for _ in range(30):  # the stale command ramps to zero over 0.5 s, then the robot stands
            next_ns = loop._wait(next_ns)
            loop.step()
        assert loop.state == State.STAND
    finally:
        c.close()
        srv.sock.close()
        rt.close()


def test_teleop_send_cli_gets_the_status_reply(config, clock):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    srv = TeleopServer(TeleopConfig(port=0), 0.5, clock_ns=clock.now_ns).start()
    try:
        r = CliRunner().invoke(main, ["teleop", "--port", str(srv.address[1]), "send", "--vx", "0.2",
                                      "--wz", "-0.1"])
        assert r.exit_code == 0, r.output
        assert json.loads(r.output)["ack"] > 0
        cmd = srv.latest(clock.now_ns())
        assert cmd.vx == 0.2 and cmd.wz == -0.1 and cmd.fresh
    finally:
        srv.stop()


def test_gamepad_mapping_deadzone_and_deadman():
    from spiderbot_rt.teleop.gamepad import command_from_axes, normalise
    assert normalise(128, 0, 255) == 0.0            # centre, inside the deadzone
    assert normalise(255, 0, 255) == pytest.approx(1.0)
    assert normalise(0, 0, 255) == pytest.approx(-1.0, abs=0.01)
    assert command_from_axes(0.0, -1.0, 0.5, deadman=True) == (0.5, -0.0, -0.25)
    assert command_from_axes(0.0, -1.0, 0.5, deadman=False) == (0.0, 0.0, 0.0)


def test_default_bind_is_loopback_without_key_and_all_interfaces_with_one(key_file):
    srv = TeleopServer(TeleopConfig(port=0))
    assert srv.address[0] == "127.0.0.1"
    srv.sock.close()
    srv = TeleopServer(TeleopConfig(port=0, key_file=key_file))
    assert srv.address[0] == "0.0.0.0"
    srv.sock.close()
