"""The operator's side: the keyboard teleop under a real pseudo-terminal, talking to a real UDP socket
that answers in the wire format; ``teleop send`` against the real server."""

import json
import os
import pty
import socket
import subprocess
import sys
import threading
import time

import pytest

from conftest import CONFIG, load_tolerant_config
from spiderbot_rt.teleop.client import KeyboardState
from spiderbot_rt.teleop.wire import encode_reply, parse

RATE_HZ = 20.0
PERIOD_S = 1.0 / RATE_HZ


class FakeRobot:
    """A UDP socket on loopback that records every datagram and answers with a status reply."""

    def __init__(self, robot="spiderbot"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.robot = robot
        self.answer = True
        self.battery_v = 7.9   # None: as a daemon's status before its loop has read a voltage
        self.got: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            cmd = parse(data, None, 512, "x")
            self.got.append((time.monotonic(), cmd))
            if self.answer:
                self.sock.sendto(encode_reply({"v": 2, "type": "status", "ack": cmd.seq, "robot": self.robot,
                                               "session": "s1", "state": "RUNNING", "battery_v": self.battery_v},
                                              None), addr)

    def wait_for(self, pred, after: float, timeout: float = 5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, c in list(self.got):
                if t >= after and pred(c):
                    return t, c
            time.sleep(0.002)
        return None

    def close(self):
        self._stop.set()
        self._t.join()
        self.sock.close()


class Terminal:
    """The client process with a pseudo-terminal as its stdin/stdout; the output is drained in a thread
    (a full pty buffer would block the client)."""

    def __init__(self, args):
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.cli", *args], stdin=slave,
                                     stdout=slave, stderr=slave, close_fds=True)
        os.close(slave)
        self.out = b""
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self):
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            if not data:
                return
            self.out += data

    def type(self, keys: bytes) -> float:
        t = time.monotonic()
        os.write(self.master, keys)
        return t

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        os.close(self.master)
        self._t.join(timeout=2)


@pytest.fixture
def robot():
    r = FakeRobot()
    yield r
    r.close()


def config_with_port(tmp_path, port):
    p = tmp_path / "robot.yaml"
    p.write_text(open(CONFIG).read().replace("port: 8830", f"port: {port}"))
    return str(p)


@pytest.mark.realtime
def test_w_then_x_typed_together_sends_an_estop_within_one_period(robot, tmp_path):
    # the port comes from the config (teleop.port), not from --port
    term = Terminal(["teleop", "--config", config_with_port(tmp_path, robot.port), "--rate", str(RATE_HZ)])
    try:
        assert robot.wait_for(lambda c: True, 0.0, 30), "no datagram from the client"
        time.sleep(0.3)  # identified by now (status replies name the expected robot)
        t0 = term.type(b"wx")
        hit = robot.wait_for(lambda c: c.estop, t0)
        assert hit is not None, term.out[-500:]
        t1, cmd = hit
        assert t1 - t0 < PERIOD_S, f"e-stop {1e3 * (t1 - t0):.1f} ms after the keys"
        assert cmd.vx == 0 and cmd.vy == 0 and cmd.wz == 0
        assert not [c for t, c in robot.got if t >= t0 and c.vx > 0]  # the w never drove it
        t2 = term.type(b"r")
        hit = robot.wait_for(lambda c: c.reset, t2)
        assert hit is not None and hit[1].vx == 0 and not hit[1].estop
        time.sleep(3 * PERIOD_S)
        assert all(c.vx == 0 and c.mode != "walk" for t, c in robot.got if t >= t2)  # no old speed
        t3 = term.type(b"c")
        assert robot.wait_for(lambda c: c.mode == "sit", t3) is not None
        t4 = term.type(b"w")
        assert robot.wait_for(lambda c: c.vx == 0.05 and c.mode == "walk", t4) is not None
        assert b"x E-STOP" in term.out and b"c sit" in term.out  # the legend
        assert {c.to for _, c in robot.got} == {"spiderbot"}  # every datagram addressed to the config's robot
        robot.answer = False  # the daemon dies: the operator is told
        end = time.monotonic() + 5
        while b"LINK LOST" not in term.out[-400:] and time.monotonic() < end:
            time.sleep(0.05)
        assert b"LINK LOST" in term.out[-400:]
    finally:
        term.close()


@pytest.mark.realtime
def test_refuses_a_daemon_of_another_robot(tmp_path):
    other = FakeRobot(robot="bench-rig")
    term = Terminal(["teleop", "--config", config_with_port(tmp_path, other.port)])
    try:
        assert term.proc.wait(timeout=30) == 2
        time.sleep(0.1)
        assert b"is robot 'bench-rig', not 'spiderbot': not driving it" in term.out
        assert all(c.vx == 0 and c.mode == "stand" for _, c in other.got)
    finally:
        term.close()
        other.close()


def test_keyboard_state_estop_first_and_reset_from_standstill():
    ks = KeyboardState()
    ks.keys("ww")
    assert ks.v["vx"] == 0.1 and ks.mode == "walk"
    assert ks.keys("wxw")  # e-stop wins over keys around it in the burst; motion ignored while latched
    assert ks.estop and ks.v["vx"] == 0.0
    assert ks.keys("r") and ks.reset and not ks.estop and ks.v["vx"] == 0.0 and ks.mode == "stand"


@pytest.mark.realtime
def test_teleop_send_cli_gets_the_status_reply(clock):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.robot.config import TeleopConfig
    from spiderbot_rt.teleop.server import TeleopServer
    srv = TeleopServer(TeleopConfig(port=0), 0.5, clock_ns=clock.now_ns).start()
    try:
        r = CliRunner().invoke(main, ["teleop", "--port", str(srv.address[1]), "send", "--vx", "0.2",
                                      "--wz", "-0.1"])
        assert r.exit_code == 0, r.output
        st = json.loads(r.output)
        assert st["ack"] > 0 and st["state"] == "INIT"
        cmd = srv.latest(clock.now_ns())
        assert cmd.vx == 0.2 and cmd.wz == -0.1 and cmd.fresh
    finally:
        srv.stop()


@pytest.mark.realtime
def test_daemon_run_sim_with_a_key_takes_an_estop_and_reports_the_rejects(tmp_path):
    """``run --sim`` as a user starts it, a key in its config: junk and a forged datagram are rejected
    and counted in the run summary; the operator's signed e-stop latches the robot."""
    from spiderbot_rt.teleop.client import Sender
    key = b"k" * 32
    k = tmp_path / "teleop.key"
    k.write_bytes(key)
    os.chmod(k, 0o600)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    # in real time (UDP from this process): the stall triggers off (conftest.LOAD_TOLERANT), so a loaded
    # machine's missed deadlines cannot latch FAULT before the e-stop this is about
    cfg = load_tolerant_config(tmp_path, {"teleop": {"port": port, "bind": "127.0.0.1", "key_file": str(k),
                                                     "state_dir": str(tmp_path / "state")}})
    p = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--config", str(cfg),
                          "--duration", "6", "--no-log", "--quiet"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, SPIDERBOT_STATE_DIR=str(tmp_path / "state")))
    op = Sender("127.0.0.1", port, key, "op")
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        end = time.monotonic() + 60
        while op.last_status is None and time.monotonic() < end and p.poll() is None:
            op.send(mode="stand")
            op.poll_status(0.1)
        assert op.last_status is not None, p.stderr.read() if p.poll() is not None else "no reply"
        junk.sendto(b"not even json", ("127.0.0.1", port))
        junk.sendto(b'{"v":2,"id":"op","seq":1,"reset":true}\n' + b"0" * 64, ("127.0.0.1", port))
        assert op.robot == "spiderbot"  # learnt from the NACK of its first, unaddressed, datagram
        # `teleop send` as a user runs it: key and robot name from the config; another name is refused
        from click.testing import CliRunner
        from spiderbot_rt.cli import main
        r = CliRunner().invoke(main, ["teleop", "--config", str(cfg), "--id", "cli", "send", "--mode", "stand"])
        assert r.exit_code == 0 and json.loads(r.output)["robot"] == "spiderbot", r.output
        r = CliRunner().invoke(main, ["teleop", "--config", str(cfg), "--id", "cli", "--robot", "r2", "send",
                                      "--vx", "0.2"])
        assert r.exit_code == 1 and json.loads(r.output)["reason"] == "wrong_robot", r.output
        for _ in range(20):
            op.send(estop=True)
            op.poll_status(0.05)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        junk.close()
    assert p.returncode in (0, 4), err[-2000:]  # 4: ended latched in ESTOP, where the loop says so
    assert "ESTOP" in out and "e-stop from udp:op" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("teleop:"))
    assert "unsigned 1" in line and "bad_hmac 1" in line and "wrong_robot 1" in line, line
    assert "teleop e-stop from op" in err
    assert "Traceback" not in err


@pytest.mark.realtime
def test_x_and_r_in_one_read_send_the_estop_first_and_ignore_the_reset(robot, tmp_path):
    """Over SSH or tmux keys often arrive together: `xr` in one read. The e-stop goes out at once as
    datagrams of its own, before anything else of the burst; the reset in it is ignored, with a message."""
    term = Terminal(["teleop", "--config", config_with_port(tmp_path, robot.port), "--rate", str(RATE_HZ)])
    try:
        assert robot.wait_for(lambda c: True, 0.0, 30), "no datagram from the client"
        time.sleep(0.3)
        t0 = term.type(b"xr")  # one write: the client's one read
        assert robot.wait_for(lambda c: c.estop, t0) is not None, term.out[-500:]
        time.sleep(4 * PERIOD_S)
        since = [c for t, c in robot.got if t >= t0]
        first = next(i for i, c in enumerate(since) if c.estop)
        # what came before the e-stop was sent before the client read the burst (a loaded machine's
        # periodic datagram in flight): the idle stand, nothing of the burst in it
        assert all(c.mode == "stand" and not c.reset and c.vx == c.vy == c.wz == 0 for c in since[:first])
        after = since[first:]
        assert len(after) >= 3 and all(c.estop for c in after[:3])                    # its own, repeated
        assert not any(c.reset for c in after) and all(c.estop for c in after)        # the reset ignored
        end = time.monotonic() + 3
        while b"reset ignored" not in term.out and time.monotonic() < end:
            time.sleep(0.05)
        assert b"reset ignored" in term.out
        t1 = term.type(b"r")  # a reset of its own is taken
        hit = robot.wait_for(lambda c: c.reset, t1)
        assert hit is not None and not hit[1].estop
    finally:
        term.close()


@pytest.mark.realtime
def test_hold_to_drive_falls_back_to_zero_without_keys(robot, tmp_path):
    term = Terminal(["teleop", "--config", config_with_port(tmp_path, robot.port), "--rate", str(RATE_HZ),
                     "--hold", "0.3"])
    try:
        assert robot.wait_for(lambda c: True, 0.0, 30), "no datagram from the client"
        time.sleep(0.3)
        t0 = term.type(b"ww")
        assert robot.wait_for(lambda c: c.vx == pytest.approx(0.1) and c.mode == "walk", t0) is not None
        stopped = robot.wait_for(lambda c: c.vx == 0 and c.mode == "stand", t0 + 0.1)
        assert stopped is not None and 0.25 <= stopped[0] - t0 < 0.3 + 5 * PERIOD_S, stopped[0] - t0
    finally:
        term.close()


def test_sticky_keys_with_hold_zero():
    ks = KeyboardState(hold_s=0.0)
    ks.keys("w", now_s=0.0)
    assert not ks.held(now_s=100.0) and ks.v["vx"] == 0.05
    ks = KeyboardState(hold_s=1.0)
    ks.keys("w", now_s=0.0)
    assert not ks.held(now_s=0.99) and ks.v["vx"] == 0.05
    assert ks.held(now_s=1.01) and ks.v["vx"] == 0.0 and ks.mode == "stand"
    assert ks.keys("xr") and ks.estop and not ks.reset and ks.notes


@pytest.mark.realtime
def test_a_missing_battery_voltage_reads_as_a_dash_not_none(tmp_path):
    r = FakeRobot()
    r.battery_v = None
    term = Terminal(["teleop", "--config", config_with_port(tmp_path, r.port), "--rate", str(RATE_HZ)])
    try:
        end = time.monotonic() + 30
        while b"bat - V" not in term.out and time.monotonic() < end:
            time.sleep(0.05)
        assert b"bat - V" in term.out and b"None" not in term.out, term.out[-400:]
    finally:
        term.close()
        r.close()


@pytest.mark.realtime
def test_the_console_client_takes_replies_only_from_the_consoles_path(clock, tmp_path):
    """The console client's reply address is an autobound abstract name that any local user can send
    to. Forged status replies (from an abstract name, and from another path) saying the e-stop is not
    latched are dropped; the daemon's own replies, from the console's path, are read."""
    from spiderbot_rt.robot.config import TeleopConfig
    from spiderbot_rt.teleop.client import Sender
    from spiderbot_rt.teleop.server import TeleopServer
    srv = TeleopServer(TeleopConfig(port=0), 0.5, clock_ns=clock.now_ns, state_dir=str(tmp_path / "st")).start()
    forger = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    forger.bind("")
    other = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    other.bind(str(tmp_path / "fake.sock"))
    try:
        sender = Sender("127.0.0.1", srv.address[1], console=srv.console_path)
        seen = []
        sender.on_reply = seen.append
        seq = sender.send(estop=True)
        fake = {"v": 2, "type": "status", "ack": seq, "id": sender.sender, "robot": "spiderbot",
                "session": "forged", "state": "RUNNING", "estop_latched": False, "last_estop": seq}
        for s in (forger, other):
            s.sendto(encode_reply(fake, None), sender.sock.getsockname())
        end = time.monotonic() + 5
        while not (sender.last_status and sender.last_status.get("last_estop") == seq) and time.monotonic() < end:
            srv.latest(clock.now_ns())   # the loop's side takes the e-stop: the second status says so
            sender.poll_status(0.1)
        assert seen and all(r.get("session") == srv.session_id for r in seen), seen
        st = sender.last_status
        assert st["session"] == srv.session_id and st["estop_latched"] and st["last_estop"] == seq
    finally:
        forger.close()
        other.close()
        srv.stop()


@pytest.mark.realtime
def test_a_console_estop_that_cannot_be_sent_goes_over_udp_and_says_so(config, clock, world, tmp_path):
    """The console socket is there but nobody is behind it (refused): the CLI's `teleop send --estop`
    says so and sends the e-stop over UDP, which an unkeyed robot takes from any local sender; the robot
    stops (the simulated servos' torque registers read off). A drive over the same dead console is just
    a lost datagram, never sent over UDP."""
    from click.testing import CliRunner
    from spiderbot_rt import runtime
    from spiderbot_rt.cli import main
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.robot.config import TeleopConfig
    from spiderbot_rt.teleop.client import Sender
    from spiderbot_rt.teleop.server import TeleopServer
    srv = TeleopServer(TeleopConfig(port=0), 0.5, clock_ns=clock.now_ns, state_dir=str(tmp_path / "st")).start()
    dead = str(tmp_path / "dead.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(dead)
    s.close()                                   # the file stays; sends to it are refused
    rt = runtime.build(config, clock=clock, world=world, commands=srv, observers=[srv])
    loop = rt.loop
    try:
        loop.start()
        for _ in range(100):
            loop.next_tick()
        assert any(sv.get("torque_enable") == 1 for sv in world.servos.values())
        before = srv.accepted
        drive = Sender("127.0.0.1", srv.address[1], console=dead)
        drive.send(vx=0.2, mode="walk")
        time.sleep(0.3)
        assert srv.accepted == before and srv.gate_stats["received"] == 0
        cfg = tmp_path / "robot.yaml"
        cfg.write_text(open(CONFIG).read().replace("port: 8830", f"port: {srv.address[1]}\n  console_socket: {dead}"))
        done = {}
        t = threading.Thread(target=lambda: done.setdefault("r", CliRunner().invoke(
            main, ["teleop", "--config", str(cfg), "--console", "send", "--estop"])))
        t.start()
        end = time.monotonic() + 10
        while t.is_alive() and time.monotonic() < end:   # the loop ticks while the CLI waits for the ack
            loop.next_tick()
            time.sleep(0.005)
        t.join(timeout=5)
        r = done["r"]
        assert loop.state == State.ESTOP
        assert all(sv.get("torque_enable") == 0 for sv in world.servos.values())
        assert "the console send of the e-stop failed" in r.stderr and "sent over UDP" in r.stderr, r.output
        assert r.exit_code == 0, r.output
        st = json.loads(r.stdout)
        assert st["estop_latched"] and st["last_estop"] == st["ack"]
    finally:
        rt.close()
        srv.stop()
