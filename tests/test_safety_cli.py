"""The safety core as a user meets it: `run --sim --inject ...` in a real process, exit codes, strict JSON
in the log, SIGTERM during the IMU calibration, `safety table|latch`."""

import json

import pytest
import os
import signal
import subprocess
import sys
import time

from mcap.reader import make_reader

from conftest import CONFIG, wait_for_stderr

RUN = [sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--config", CONFIG, "--no-teleop", "--quiet"]
SIM_TIME = ["--clock", "sim"]   # behaviour, not timing: the simulated clock (a loaded machine cannot stall it)


def _messages(path, topic):
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[topic]):
            yield message.data


def test_policy_nan_scenario_ends_latched_with_exit_3_and_strict_json(tmp_path):
    r = subprocess.run(RUN + SIM_TIME + ["--duration", "6", "--log-dir", str(tmp_path), "--inject", "3s policy nan"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr[-2000:]
    assert "non-finite policy output" in r.stdout
    logs = [os.path.join(tmp_path, f) for f in os.listdir(tmp_path) if f.endswith(".mcap")]
    assert logs
    n = 0

    def strict(x):
        raise AssertionError(f"non-standard JSON constant {x} in the log")
    for data in _messages(logs[0], "/policy"):
        json.loads(data, parse_constant=strict)
        n += 1
    assert n > 0
    # the same rehearsal restarted starts latched and never stands up (each rehearsal its own robot)
    r2 = subprocess.run(RUN + SIM_TIME + ["--duration", "1", "--no-log", "--inject", "3s policy nan"],
                        capture_output=True, text=True, timeout=60)
    assert r2.returncode == 3 and "latched by an earlier run" in r2.stdout
    assert "STANDUP" not in r2.stdout
    assert "spiderbot-rt safety latch --clear --sim" in r2.stdout   # the exit message names the command


def test_unplugged_bus_scenario_names_the_bus(tmp_path):
    r = subprocess.run(RUN + SIM_TIME + ["--duration", "6", "--no-log", "--inject", "4s right unplug"],
                       capture_output=True, text=True, timeout=120)
    # latched in FAULT, and the right bus's torque state cannot be read back at the end: exit 6, not 3
    assert r.returncode == 6, r.stderr[-2000:]
    assert "final torque off NOT verified" in r.stderr
    assert "bus right: port failed" in r.stdout


@pytest.mark.realtime
@pytest.mark.timeout(60)  # stop handling: a regression fails here, it does not hang
def test_sigterm_during_imu_calibration_never_stands_up():
    p = subprocess.Popen(RUN + ["--no-log"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "INIT -> IMU_CALIBRATION" in wait_for_stderr(p, "INIT -> IMU_CALIBRATION")
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
        assert time.monotonic() - t0 < 2.0 + 0.5 + 1.0  # shutdown_s + 0.5 s, plus process exit
        assert p.returncode == 0
        assert "STANDUP" not in out + err
    finally:
        p.kill()
        p.wait()


def test_bad_inject_line_is_one_line_exit_2():
    r = subprocess.run(RUN + ["--duration", "1", "--inject", "5s FL_coax no_reply"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "unknown target 'FL_coax'" in r.stderr


def test_safety_table_and_latch_commands(tmp_path):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    r = CliRunner().invoke(main, ["safety", "table", "--json"])
    rows = json.loads(r.output)
    assert r.exit_code == 0 and len(rows) == 88
    r = CliRunner().invoke(main, ["safety", "latch", "--config", CONFIG])
    assert r.exit_code == 0 and "not latched" in r.output
    from spiderbot_rt.control.persist import StateStore, default_state_dir, state_path
    from spiderbot_rt.control.safety import State
    path = state_path(default_state_dir(), simulated=True, config_path=CONFIG)
    StateStore(path).save(State.ESTOP, ["e-stop from test"])
    r = CliRunner().invoke(main, ["safety", "latch", "--config", CONFIG])
    assert "latched: ESTOP" in r.output and "e-stop from test" in r.output
    r = CliRunner().invoke(main, ["safety", "latch", "--config", CONFIG, "--clear"])
    assert r.exit_code == 0 and not os.path.exists(path)


def test_safety_table_says_how_many_rows_it_shows():
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.control.supervisor import TABLE
    for args, shown in ((["safety", "table"], None), (["safety", "table", "--all"], len(TABLE))):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 0, r.output
        lines = r.output.strip().splitlines()
        rows = len(lines) - 2   # the header and the count
        assert lines[-1].startswith(f"{rows} of {len(TABLE)} rows"), lines[-1]
        assert shown is None or rows == shown
    assert "the other" in CliRunner().invoke(main, ["safety", "table"]).output
