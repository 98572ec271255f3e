"""Servo tools on the simulated robot: scan covers every configured bus, honours --ids (broadcast replies
included) and names the joint; read shows physical units."""

import json

from click.testing import CliRunner

from conftest import CONFIG
from spiderbot_rt.cli import main


def test_scan_covers_every_bus_filters_ids_and_names_joints():
    r = CliRunner().invoke(main, ["servo", "scan", "--ids", "5-8", "--json", "--config", CONFIG])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    # ST3215s answer the broadcast PING with every ID on the bus: only 5..8 may come back
    assert sorted((x["bus"], x["id"], x["joint"]) for x in rows) == [
        ("left", 5, "RL_coxa"), ("left", 6, "RL_femur"), ("right", 7, "FR_coxa"), ("right", 8, "FR_femur")]


def test_read_shows_physical_units():
    r = CliRunner().invoke(main, ["servo", "read", "2", "present_position", "present_voltage", "--config", CONFIG])
    assert r.exit_code == 0, r.output
    assert "rad" in r.output and "at FL_femur" in r.output and " V" in r.output


def test_find_port_names_the_board_that_was_unplugged(monkeypatch):
    from spiderbot_rt.robot import ports
    left = ports.PortInfo("/dev/ttyACM0", "USB Single Serial", "5A7A0123", "1a86:55d3")
    right = ports.PortInfo("/dev/ttyACM1", "USB Single Serial", "5A7A0456", "1a86:55d3")
    seen = iter([{left.device: left, right.device: right}, {right.device: right}])
    monkeypatch.setattr(ports, "list_ports", lambda: next(seen))
    r = CliRunner().invoke(main, ["find-port", "--json"], input="\n")
    assert r.exit_code == 0, r.output
    found = json.loads(r.stdout)
    assert found["device"] == "/dev/ttyACM0" and found["udev_match"] == 'ATTRS{serial}=="5A7A0123"'
    seen = iter([{left.device: left}, {left.device: left}])  # nothing unplugged: one line, exit 2
    r = CliRunner().invoke(main, ["find-port"], input="\n")
    assert r.exit_code == 2 and r.stderr.strip().splitlines()[-1].startswith("error: 0 ports disappeared")


def _each_world(monkeypatch, change):
    """Every simulated world this test makes gets ``change(world)`` once built."""
    from spiderbot_rt.sim import world as sim_world
    original = sim_world.SimWorld.__init__

    def init(self, *a, **kw):
        original(self, *a, **kw)
        change(self)
    monkeypatch.setattr(sim_world.SimWorld, "__init__", init)


def _without(monkeypatch, joint):
    """Every simulated world this test makes lacks ``joint``'s servo (its wire has no such device)."""
    def remove(world):
        for wire in world.wires.values():
            if world.servos[joint] in wire.servos:
                wire.servos.remove(world.servos[joint])
    _each_world(monkeypatch, remove)


def test_scan_summary_counts_its_rows_and_names_a_silent_configured_joint(monkeypatch):
    r = CliRunner().invoke(main, ["servo", "scan", "--config", CONFIG])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == "12 servos found (left 6, right 6): 12 ok, 0 with warnings, 0 with problems"
    _without(monkeypatch, "ML_femur")
    r = CliRunner().invoke(main, ["servo", "scan", "--config", CONFIG])
    assert r.exit_code == 1, r.output
    lines = r.stdout.strip().splitlines()
    assert len([ln for ln in lines if ln.startswith(("left", "right"))]) == 11
    assert lines[-2] == "11 servos found (left 5, right 6): 11 ok, 0 with warnings, 0 with problems"
    assert lines[-1] == "configured but silent: ML_femur (left ID 4)"
    r = CliRunner().invoke(main, ["servo", "scan", "--ids", "5-8", "--config", CONFIG])  # not scanned for: not missing
    assert r.exit_code == 0 and "silent" not in r.output, r.output


def test_calibrate_verify_counts_servos_not_lines(monkeypatch):
    r = CliRunner().invoke(main, ["calibrate", "verify", "--config", CONFIG])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == "12 servos checked: 12 match, 0 do not: the servos match the files"
    def unlock_and_multi_turn(world):   # two mismatches on one servo: one servo counted, two lines
        world.servos["RR_femur"].set("lock", 0)
        world.servos["RR_femur"].set("phase", world.servos["RR_femur"].get("phase") | 0x10)
    _each_world(monkeypatch, unlock_and_multi_turn)
    r = CliRunner().invoke(main, ["calibrate", "verify", "--config", CONFIG])
    assert r.exit_code == 1, r.output
    lines = r.stdout.strip().splitlines()
    n = len([ln for ln in lines if ln.startswith("MISMATCH RR_femur")])
    assert n >= 2 and len([ln for ln in lines if ln.startswith("MISMATCH")]) == n, r.output
    assert lines[-1] == f"12 servos checked: 11 match, 1 do not (RR_femur; {n} mismatches)", r.output
