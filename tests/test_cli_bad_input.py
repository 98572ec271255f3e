"""Every command, given bad arguments or bad files, answers with one line and exit code 2, never a
traceback; a bug (an exception nobody expected) is one 'internal error' line naming the log file."""

from __future__ import annotations

import json
import os
import shutil

import click
import pytest
from click.testing import CliRunner

from conftest import CONFIG
from spiderbot_rt.cli import main


def _write_mcap(path, ticks=100):
    """A small finished log in the recorder's layout (/command, /timing, /state)."""
    from mcap.writer import Writer
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("t", "jsonschema", b"{}")
        ch = {t: w.register_channel(t, "json", sid) for t in ("/command", "/timing", "/state")}
        for i in range(ticks):
            t = 1_000_000_000 + i * 20_000_000
            w.add_message(ch["/command"], t, json.dumps({"vx": 0.1, "vy": 0, "wz": 0, "mode": "walk", "tick": i}).encode(), t)
            w.add_message(ch["/timing"], t, json.dumps({"tick": i, "scheduled_ns": t, "actual_ns": t, "lateness_ms": 0.0,
                                                        "state": "RUNNING", "overruns": 0}).encode(), t)
        w.finish()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    p = {"dir": str(d)}
    p["garbage"] = str(d / "garbage.yaml")
    open(p["garbage"], "w").write("robot: [unclosed\n  buses: {{{\n")
    p["binary"] = str(d / "binary.bin")
    open(p["binary"], "wb").write(bytes(range(256)) * 8)
    p["text"] = str(d / "README.md")
    open(p["text"], "w").write("# not a log\n" * 20)
    p["good_mcap"] = str(d / "good.mcap")
    _write_mcap(p["good_mcap"])
    p["truncated"] = str(d / "truncated.mcap")
    data = open(p["good_mcap"], "rb").read()
    open(p["truncated"], "wb").write(data[: len(data) // 2])
    # a robot description whose calibration file asks for limits past the servo's reach, and non-numbers
    cal_dir = d / "badcal"
    cal_dir.mkdir()
    shutil.copy(CONFIG, cal_dir / "spiderbot.yaml")
    (cal_dir / "calibration.yaml").write_text("joints:\n  FL_coxa: {zero: 512, limits: [-9, 9]}\n")
    p["badcal"] = str(cal_dir / "spiderbot.yaml")
    numcal = d / "numcal"
    numcal.mkdir()
    shutil.copy(CONFIG, numcal / "spiderbot.yaml")
    (numcal / "calibration.yaml").write_text("joints:\n  FL_coxa: {zero: 512, limits: [low, high]}\n")
    p["numcal"] = str(numcal / "spiderbot.yaml")
    imucal = d / "imucal"
    imucal.mkdir()
    shutil.copy(CONFIG, imucal / "spiderbot.yaml")
    (imucal / "imu_calibration.yaml").write_text("accel_offset: [0, 0]\n")
    p["imucal"] = str(imucal / "spiderbot.yaml")
    bincal = d / "bincal"
    bincal.mkdir()
    shutil.copy(CONFIG, bincal / "spiderbot.yaml")
    (bincal / "calibration.yaml").write_bytes(b"\xff\xfe\x00binary")
    p["bincal"] = str(bincal / "spiderbot.yaml")
    text = open(CONFIG).read()
    p["mixed"] = str(d / "mixed.yaml")
    open(p["mixed"], "w").write(text.replace('"sim://right"', "/dev/null-right"))
    p["real"] = str(d / "real.yaml")
    open(p["real"], "w").write(text.replace('"sim://left"', "/dev/nonexistent-left")
                               .replace('"sim://right"', "/dev/nonexistent-right"))
    p["wrongtype"] = str(d / "wrongtype.yaml")
    open(p["wrongtype"], "w").write(text.replace("rate_hz: 50", "rate_hz: fast"))
    p["renamed"] = str(d / "renamed.yaml")  # a robot whose joints the policy does not know: contract mismatch
    open(p["renamed"], "w").write(text.replace("  FL_coxa:  {bus", "  FL_hip:   {bus"))
    p["shortkey"] = str(d / "short.key")
    open(p["shortkey"], "w").write("abc\n")
    os.chmod(p["shortkey"], 0o600)  # private, but far shorter than 16 bytes
    return p


# (command line, with {name} for a file from the fixture). Each must answer one line and exit 2.
CASES = [
    "run --config {binary}", "run --config {garbage}", "run --config {wrongtype}", "run --duration abc",
    "run --duration -1", "run --sim --no-log --no-teleop --policy {garbage}",
    "run --sim --no-log --no-teleop --policy {dir}/missing.onnx", "run --config {mixed} --no-log --no-teleop",
    "run --config {badcal}", "run --config {numcal}", "run --config {bincal}",
    "run --config {imucal} --no-log --no-teleop", "run --config {renamed} --no-log --no-teleop", "imu read --config {imucal} --count 1 --sim",
    "doctor --config {garbage}", "doctor --config {binary}",
    "service install --dry-run --config {CONFIG}", "service install --dry-run --config {binary}",
    "service uninstall --bogus", "service wheelhouse -o {dir}/wh --extras gamepad --dry-run",
    "service install --dry-run --wheelhouse {dir}/no-wheelhouse", "service install --dry-run --wheelhouse {dir}",
    "servo ping abc", "servo ping 999", "servo ping 1 --config {real}", "servo ping 1 --config {real} --port sim://left",
    "servo read 1 no_such_register --sim", "servo read abc present_position",
    "servo write 1 goal_position xyz", "servo write 1 no_such_register 3 --sim --yes",
    "servo torque maybe", "servo torque off --sim", "servo scan --ids abc", "servo scan --ids 5-999 --sim",
    "servo scan --baud 12345 --sim", "servo set-id 300", "servo set-baud abc", "servo setup --bus nope --yes",
    "servo prepare --config /nonexistent.yaml --yes",
    "servo monitor --rate 0", "servo dump abc", "servo dump 1 --model sc99 --sim",
    "servo restore {binary} --sim --yes", "servo restore {garbage} --sim --yes", "servo restore {text} --sim --yes",
    "calibrate zero --config {badcal} --sim --yes", "calibrate range --margin -1",
    "calibrate direction --step 5", "calibrate verify --config {numcal} --sim",
    "imu read --count x", "imu read --config {real} --count 1", "imu calibrate --seconds 0",
    "log recover {text}", "log recover {binary}", "log recover {dir}/nonexistent.mcap",
    "replay info {truncated}", "replay info {binary}", "replay info {text}",
    "replay policy {truncated}", "replay sim {good_mcap} --start-offset 9999", "replay sim {truncated}",
    "replay sim {good_mcap} --rate 0", "replay plot {truncated} --out {dir}/plots", "replay plot {text} --out {dir}/plots",
    "replay export {binary} --csv {dir}/csv", "replay export {good_mcap} --csv {dir}/csv --topics /nothing",
    "policy inspect {garbage}", "policy inspect {binary}", "policy inspect {dir}/missing.onnx",
    "policy inspect builtin:nope",
    "sim-bus --bus nope",
    "teleop --key {shortkey} send", "teleop --rate 5", "teleop send --mode fly", "teleop --port abc send",
    "bench loop --seconds abc", "bench bus --ticks x", "bench imu --bogus", "bench log --seconds x",
    "find-port --bogus", "no-such-command",
]


def _leaf_commands(cmd=main, path=()):
    if isinstance(cmd, click.Group):
        for name, sub in cmd.commands.items():
            yield from _leaf_commands(sub, path + (name,))
    else:
        yield " ".join(path)


def _check(args, env=None):
    r = CliRunner().invoke(main, args, env=env)
    out = r.output
    assert "Traceback" not in out, (args, out)
    assert r.exit_code == 2, (args, r.exit_code, out)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), (args, r.stderr)
    assert not isinstance(r.exception, Exception) or isinstance(r.exception, SystemExit), (args, r.exception)
    return lines[0]


@pytest.mark.parametrize("line", CASES)
def test_bad_input_is_one_line_and_exit_2(files, line):
    args = [a.format(CONFIG=CONFIG, **files) for a in line.split()]
    _check(args)


def test_every_command_has_a_case_and_rejects_unknown_options():
    covered = {" ".join(c.split()[:2]) if c.split()[0] in {"servo", "calibrate", "imu", "log", "replay", "policy",
                                                         "service", "bench", "teleop"} and not c.split()[1].startswith("-")
               else c.split()[0] for c in CASES}
    for leaf in _leaf_commands():
        _check(leaf.split() + ["--no-such-option"])  # every command, including ones added since
    # the command groups of this module's owner need a specific case each; commands other sessions add
    # (bench ..., teleop ..., fleet ..., faults, calibrate scale, ...) still get the generic check above
    groups = {"run", "doctor", "service", "servo", "calibrate", "imu", "log", "replay", "policy", "sim-bus", "find-port"}
    mine = [leaf for leaf in _leaf_commands() if leaf.split()[0] in groups and leaf != "calibrate scale"]
    missing = [leaf for leaf in mine if leaf not in covered]
    assert not missing, f"commands without a bad-input case: {missing}"


def test_messages_say_what_and_where(files):
    assert "log recover" in _check(["replay", "info", files["truncated"]])
    assert "not an MCAP" in _check(["log", "recover", files["text"]])
    assert "physical range" in _check(["run", "--config", files["badcal"]])
    assert "expected [min, max]" in _check(["run", "--config", files["numcal"]])
    assert "UTF-8" in _check(["run", "--config", files["bincal"]])
    assert "--ids" in _check(["servo", "scan", "--ids", "abc"])
    assert "9999" in _check(["replay", "sim", files["good_mcap"], "--start-offset", "9999"])
    assert "sim://" in _check(["run", "--config", files["mixed"], "--no-log", "--no-teleop"])
    assert "not configured: FL_coxa" in _check(["run", "--config", files["renamed"], "--no-log", "--no-teleop"])
    assert "16" in _check(["teleop", "--key", files["shortkey"], "send"])


def test_teleop_port_in_use_names_the_port_and_the_way_out(tmp_path):
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        cfg = tmp_path / "robot.yaml"
        cfg.write_text(open(CONFIG).read().replace("port: 8830", f"port: {port}"))
        line = _check(["run", "--config", str(cfg), "--no-log", "--duration", "1"])
    finally:
        s.close()
    assert str(port) in line and "--no-teleop" in line


def test_calibration_file_lists_every_problem_one_line_each(tmp_path):
    shutil.copy(CONFIG, tmp_path / "spiderbot.yaml")
    (tmp_path / "calibration.yaml").write_text(
        "joints:\n  FL_coxa: {zero: 512, limits: [-9, 9]}\n  FL_femur: {zero: abc}\n  XX_coxa: {zero: 1}\n")
    r = CliRunner().invoke(main, ["policy", "inspect", "builtin:demo_tripod", "--config", str(tmp_path / "spiderbot.yaml")])
    lines = r.stderr.splitlines()
    assert r.exit_code == 2 and len(lines) == 3, r.output
    assert all(line.startswith(f"error: {tmp_path / 'calibration.yaml'}:") for line in lines)
    assert ":2: joints.FL_coxa.limits" in lines[0] and ":3: joints.FL_femur.zero" in lines[1] and "XX_coxa" in lines[2]


def test_an_unexpected_exception_is_an_internal_error_line_with_the_log(files, tmp_path, monkeypatch):
    import spiderbot_rt.logs.replay as replay

    def broken(path):
        raise ZeroDivisionError("a bug")
    monkeypatch.setattr(replay, "info", broken)
    r = CliRunner().invoke(main, ["replay", "info", files["good_mcap"]], env={"XDG_STATE_HOME": str(tmp_path)})
    log = tmp_path / "spiderbot" / "internal-error.log"
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert r.stderr.strip().startswith("internal error: ZeroDivisionError: a bug") and str(log) in r.stderr
    assert "Traceback" in log.read_text() and "replay info" in log.read_text()
