"""The fleet under attack, through a real zenoh router on loopback: junk on the fleet key does not delay
a robot's own e-stop; the shipped TLS + access-control configs keep an unauthorised publisher's samples
from ever reaching a robot; a robot's link forwards what it cannot forge."""

import dataclasses
import re
import statistics
import threading
import time

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from spiderbot_rt.bench.fleet import free_port  # noqa: E402
from spiderbot_rt.control.loop import Command, FixedCommand  # noqa: E402
from spiderbot_rt.fleet.certs import make_fleet_certs  # noqa: E402
from spiderbot_rt.fleet.client import Commander, FleetView  # noqa: E402
from spiderbot_rt.fleet.doors import TeleopGate, validation_only_server  # noqa: E402
from spiderbot_rt.fleet.link import FleetLink  # noqa: E402
from spiderbot_rt.fleet.session import open_session  # noqa: E402
from spiderbot_rt.service.install import DATA  # noqa: E402
from spiderbot_rt.teleop.keys import add_to_table, write_operator_key  # noqa: E402
from spiderbot_rt.teleop.wire import load_key  # noqa: E402


class ManualClock:
    def __init__(self):
        self.t = 1_000_000_000

    def __call__(self):
        return self.t


def _keys(tmp_path):
    table = str(tmp_path / "teleop-keys")
    add_to_table(table, "alice", "operator", write_operator_key(str(tmp_path / "alice.key"), "alice"))
    return table, load_key(str(tmp_path / "alice.key"))


def _robot(config, tmp_path, session, name="a", table=None):
    teleop = dataclasses.replace(config.teleop, key_file="", keys_file=table, state_dir=str(tmp_path / name))
    server = validation_only_server(teleop, 0.5, fallback=FixedCommand(Command(source="cli")),
                                    clock_ns=ManualClock(), robot=name).start()
    return server, FleetLink(session, name, TeleopGate(server)).start()


def _wait(pred, timeout):
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.001)
    return True


@pytest.mark.realtime
def test_a_robots_own_estop_lands_under_a_junk_flood_on_the_fleet_key(config, tmp_path):
    """1,000 junk datagrams a second on spiderbot/fleet/cmd, half of them shaped like signed commands of
    a real key (so they reach the gate and cost it a signature check), while the operator e-stops robot
    a on its own key, five times (reset in between). The old link (one queue, a 50 ms wait per unsigned
    datagram) did not deliver it within 4 s at 100/s. Figures under load: `bench fleet`; here a bound
    that a loaded 2-core machine meets, and no drop of the robot's own key at all."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(mode="router", listen=[endpoint])
    table, alice = _keys(tmp_path)
    robot_s = open_session(mode="client", connect=[endpoint])
    server, link = _robot(config, tmp_path, robot_s, table=table)
    op = open_session(mode="client", connect=[endpoint])
    junk_s = open_session(mode="client", connect=[endpoint])
    view = FleetView(op)
    stop = threading.Event()
    sent = [0]

    def flood():
        shaped = (b'{"v":2,"id":"x","kid":"alice","to":"*","seq":1,"estop":true}\n' + b"0" * 128)
        pub = junk_s.declare_publisher("spiderbot/fleet/cmd")
        t = time.monotonic()
        while not stop.is_set():
            pub.put(shaped if sent[0] % 2 else b"junk " * 20)
            sent[0] += 1
            t += 0.001
            time.sleep(max(0.0, t - time.monotonic()))
    flooder = threading.Thread(target=flood, daemon=True)
    try:
        assert view.wait(lambda v: "a" in v.alive, 5)
        cmd = Commander(op, alice, sender="op")
        cmd.send(["a"], mode="stand")  # the operator was there before the flood (zenoh's route is warm)
        assert _wait(lambda: link.keys["own"].accepted == 1, 5.0)
        t_flood = time.monotonic()
        flooder.start()
        time.sleep(1.0)  # the flood is on
        latencies = []
        for _ in range(5):
            t0 = time.monotonic()
            cmd.send(["a"], estop=True)
            assert _wait(lambda: server._latched, 5.0), "the e-stop never landed"
            latencies.append(time.monotonic() - t0)
            assert server.latest(ManualClock()()).estop
            cmd.send(["a"], reset=True, mode="stand")
            assert _wait(lambda: any(e[0] == "reset" for e in server._edges), 5.0)
            assert server.latest(ManualClock()()).reset
            time.sleep(0.2)
        stop.set()
        flooder.join(5)
        rate = sent[0] / (time.monotonic() - t_flood)
        fleet_key, own = link.keys["fleet"], link.keys["own"]
        print(f"e-stop ms under {rate:.0f}/s junk: {[round(1e3 * x, 1) for x in latencies]}; "
              f"fleet key {fleet_key.json()}; own key {own.json()}")
        assert fleet_key.received > 1000 and fleet_key.dropped["unsigned"] > 500  # the flood was real
        assert own.dropped == {} and own.accepted == 11 and own.rejected == 0     # nothing of a's own lost
        assert statistics.median(latencies) < 0.25 and max(latencies) < 1.0, latencies
    finally:
        stop.set()
        view.close()
        link.close()
        server.stop()
        for s in (op, junk_s, robot_s, router):
            s.close()


def _shipped(name: str, certs: str) -> str:
    with open(f"{DATA}/zenoh/{name}.json5") as f:
        return f.read().replace("/etc/spiderbot/zenoh/", certs + "/")


@pytest.mark.realtime
def test_the_shipped_acl_keeps_an_unauthorised_publishers_samples_from_any_robot(config, tmp_path):
    """TLS + access control as shipped: the router takes commands only from the operator's certificate.
    An intruder with a certificate from the same CA (say a dashboard's) and even a stolen operator
    signing key publishes e-stops and walk commands on every command key; a robot publishes to its
    peer; a client without TLS tries to connect: none of it reaches robot a, whose link counts only
    the operator's samples."""
    certs = str(tmp_path / "certs")
    make_fleet_certs(certs, extra={"intruder": "spiderbot-dashboard"})
    files = {}
    for name in ("router", "robot", "operator"):
        files[name] = tmp_path / f"{name}.json5"
        files[name].write_text(_shipped(name, certs))
    files["intruder"] = tmp_path / "intruder.json5"
    files["intruder"].write_text(_shipped("operator", certs).replace(f"{certs}/operator", f"{certs}/intruder"))
    assert "spiderbot-operator" in files["router"].read_text()
    port = free_port()
    listen, connect = f"tls/127.0.0.1:{port}", [f"tls/localhost:{port}"]
    router = open_session(mode="router", listen=[listen], zenoh_config=str(files["router"]))
    table, alice = _keys(tmp_path)

    def client(name):
        return open_session(mode="client", connect=connect, zenoh_config=str(files[name]))
    robot_a, robot_b, op, intruder = client("robot"), client("robot"), client("operator"), client("intruder")
    server, link = _robot(config, tmp_path, robot_a, table=table)
    peer_server, peer_link = _robot(config, tmp_path, robot_b, name="b", table=table)
    view = FleetView(op)
    try:
        assert view.wait(lambda v: {"a", "b"} <= set(v.alive), 10)  # robots may report ...
        with pytest.raises(Exception, match="zenoh"):                   # ... a client without TLS cannot join
            open_session(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
        bad = Commander(intruder, alice, sender="intruder")            # a stolen operator key, even
        for _ in range(20):
            bad.send(["a"], estop=True)
            bad.send(None, estop=True)
            bad.send(["a"], vx=0.3)
            robot_b.put("spiderbot/a/cmd", b"a peer robot's sample")
        intruder.put("spiderbot/a/status", b'{"robot": "a", "state": "forged"}')
        intruder.liveliness().declare_token("spiderbot/ghost/alive")
        time.sleep(1.0)
        assert link.keys["own"].received == 0 and link.keys["fleet"].received == 0
        assert not server._latched and "ghost" not in view.alive
        assert all(st.get("state") != "forged" for st, _ in view.status.values())
        good = Commander(op, alice, sender="op")                        # the operator's certificate
        good.send(["a"], estop=True)
        assert _wait(lambda: server._latched, 5.0)
        assert _wait(lambda: link.keys["own"].accepted == 1, 5.0) and link.keys["own"].received == 1
        good.send(None, estop=True)
        assert _wait(lambda: link.keys["fleet"].accepted == 1 and peer_link.keys["fleet"].accepted == 1, 5.0)
    finally:
        view.close()
        for ln, srv in ((link, server), (peer_link, peer_server)):
            ln.close()
            srv.stop()
        for s in (op, intruder, robot_a, robot_b, router):
            s.close()


def test_the_shipped_zenoh_configs_name_only_what_exists(tmp_path):
    """Every certificate path in the shipped files is one `fleet certs` writes."""
    certs = str(tmp_path)
    written = {p for pair in make_fleet_certs(certs).values() for p in pair}
    for name in ("router", "robot", "operator"):
        paths = set(re.findall(r'"(/[^"]+\.pem)"', _shipped(name, certs)))
        assert paths and paths <= written, (name, paths - written)


WILDCARDS = ["spiderbot/*/cmd", "spiderbot/**", "**", "spiderbot/a/*", "*/a/cmd", "spiderbot/a/**",
             "spiderbot/a$*/cmd", "spiderbot/fleet/*"]


def _tls_fleet(tmp_path):
    """The shipped router/robot/operator configs with fresh certificates, and an intruder's config with a
    certificate of the same CA (a dashboard's); returns (files, router session, client opener)."""
    certs = str(tmp_path / "certs")
    make_fleet_certs(certs, extra={"intruder": "spiderbot-dashboard"})
    files = {}
    for name in ("router", "robot", "operator"):
        files[name] = tmp_path / f"{name}.json5"
        files[name].write_text(_shipped(name, certs))
    files["intruder"] = tmp_path / "intruder.json5"
    files["intruder"].write_text(_shipped("operator", certs).replace(f"{certs}/operator", f"{certs}/intruder"))
    port = free_port()
    router = open_session(mode="router", listen=[f"tls/127.0.0.1:{port}"], zenoh_config=str(files["router"]))

    def client(name):
        return open_session(mode="client", connect=[f"tls/localhost:{port}"], zenoh_config=str(files[name]))
    return router, client


@pytest.mark.realtime
def test_the_shipped_acl_refuses_commands_on_wildcard_keys(config, tmp_path):
    """zenoh matches a message to an ACL rule only when the rule's key includes the message's key, so
    under default "allow" a put on spiderbot/** (or **, spiderbot/a/*, */a/cmd) slipped past the deny
    rules on spiderbot/** and spiderbot/*/cmd. As shipped now (default deny), a robot's and a dashboard's
    certificate with a stolen operator key put e-stops on every wildcard form: nothing reaches a plain
    subscriber on spiderbot/a/cmd, let alone robot a; the operator's own exact keys still do."""
    router, client = _tls_fleet(tmp_path)
    table, alice = _keys(tmp_path)
    robot_a, robot_b, op, intruder = client("robot"), client("robot"), client("operator"), client("intruder")
    server, link = _robot(config, tmp_path, robot_a, table=table)
    seen = []
    raw = op.declare_subscriber("spiderbot/a/cmd", lambda s: seen.append(str(s.key_expr)))
    view = FleetView(op)
    try:
        assert view.wait(lambda v: "a" in v.alive, 10)
        for src in (robot_b, intruder):
            bad = Commander(src, alice, sender="evil")
            for ke in WILDCARDS + ["spiderbot/a/cmd", "spiderbot/fleet/cmd"]:
                src.put(ke, bad.payload("a" if "fleet" not in ke else "*", estop=True))
        time.sleep(1.0)
        assert seen == [] and link.keys["own"].received == 0 and link.keys["fleet"].received == 0, seen
        assert not server._latched
        good = Commander(op, alice, sender="op")
        good.send(["a"], mode="stand")
        assert _wait(lambda: link.keys["own"].accepted == 1, 5.0) and seen == ["spiderbot/a/cmd"]
        good.send(None, estop=True)
        assert _wait(lambda: link.keys["fleet"].accepted == 1 and server._latched, 5.0)
        assert _wait(lambda: view.acks and view.status.get("a"), 5.0)  # robots still report
    finally:
        raw.undeclare()
        view.close()
        link.close()
        server.stop()
        for s in (op, intruder, robot_a, robot_b, router):
            s.close()


@pytest.mark.realtime
def test_a_robots_link_takes_commands_only_on_its_two_exact_keys(config, tmp_path):
    """Without an ACL (a plain router; or the operator's own wildcard put, which its ACL rule on
    spiderbot/*/cmd includes), a signed e-stop put on a wildcard key reaches the link's subscriber: the
    link drops it (counted as `wrong_key`), so only spiderbot/a/cmd and spiderbot/fleet/cmd command a."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(mode="router", listen=[endpoint])
    table, alice = _keys(tmp_path)
    robot_s, op = open_session(mode="client", connect=[endpoint]), open_session(mode="client", connect=[endpoint])
    server, link = _robot(config, tmp_path, robot_s, table=table)
    view = FleetView(op)
    try:
        assert view.wait(lambda v: "a" in v.alive, 5)
        cmd = Commander(op, alice, sender="op")
        for ke in WILDCARDS:
            op.put(ke, cmd.payload("*" if "fleet" in ke else "a", estop=True))
        assert _wait(lambda: sum(k.received for k in link.keys.values()) >= len(WILDCARDS), 5.0)
        time.sleep(0.3)
        assert not server._latched and server.accepted == 0
        dropped = sum(k.dropped["wrong_key"] for k in link.keys.values())
        assert dropped == sum(k.received for k in link.keys.values()) >= len(WILDCARDS)
        cmd.send(["a"], estop=True)   # the exact keys still work
        assert _wait(lambda: server._latched, 5.0)
    finally:
        view.close()
        link.close()
        server.stop()
        for s in (op, robot_s, router):
            s.close()
