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
