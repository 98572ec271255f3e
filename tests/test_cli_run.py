"""The daemon as a user starts it: `spiderbot-rt run --sim`, as a subprocess: a whole cycle on the
simulated clock (`--clock sim`: the same loop, a machine's load cannot make it stall), SIGTERM in real time
(a signal arrives on the wall clock: marked ``realtime``, on a load-tolerant config)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import CONFIG, load_tolerant_config, wait_for_stderr

RUN = [sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--config", CONFIG]


def test_run_sim_duration_10_does_a_whole_cycle(tmp_path):
    r = subprocess.run(RUN + ["--clock", "sim", "--duration", "10", "--log-dir", str(tmp_path), "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    for step in ("INIT -> IMU_CALIBRATION", "IMU_CALIBRATION -> STANDUP", "STANDUP -> STAND", "STAND -> RUNNING",
                 "RUNNING -> SHUTDOWN"):
        assert step in out
    assert "final state SHUTDOWN" in out and "log:" in out and "simulated clock: 12.0 s simulated in" in out  # 10 s + the 2 s shutdown
    assert any(f.endswith(".mcap") for f in os.listdir(tmp_path))


@pytest.mark.realtime
@pytest.mark.timeout(90)  # stop handling: a regression fails here, it does not hang
def test_sigterm_stands_then_shuts_down_in_bounded_time(tmp_path):
    """SIGTERM while RUNNING: SHUTDOWN (stand, sit, torque off) and exit 0 within a bound. The stall
    triggers are off (conftest.LOAD_TOLERANT): a loaded machine's missed deadlines would latch FAULT before
    the signal, which is not what this is about (the stall trigger is pinned in tests/test_safety.py)."""
    run = [c if c != CONFIG else load_tolerant_config(tmp_path) for c in RUN]
    p = subprocess.Popen(run + ["--no-log", "--no-teleop"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        seen = wait_for_stderr(p, "STAND -> RUNNING", 70)
        assert "STAND -> RUNNING" in seen, seen[-2000:]
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
        # shutdown_s is 2 s; 10 s bounds it with a loaded machine's slack (the watchdog would end an
        # unhonoured stop at shutdown_s + 0.5 s with exit 5, which the exit code below rules out)
        assert time.monotonic() - t0 < 10
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-2000:]
    assert "RUNNING -> SHUTDOWN (stop requested)" in out


def test_a_crash_in_the_loop_leaves_every_servo_without_torque(config, clock, world):
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command, FixedCommand
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(source="t")))
    calls = {"n": 0}

    def broken(obs):
        calls["n"] += 1
        if calls["n"] > 20:
            raise RuntimeError("simulated bug in inference")
        return np.zeros(12, dtype=np.float32)
    rt.loop.policy.act = broken
    try:
        with pytest.raises(RuntimeError, match="simulated bug"):
            rt.loop.run(duration_s=30)
    finally:
        rt.close()
    assert all(s.get("torque_enable") == 0 for s in world.servos.values())


def test_bad_config_is_one_line_not_a_traceback(tmp_path):
    bad = tmp_path / "robot.yaml"
    bad.write_text(open(CONFIG).read().replace("rate_hz: 50", "rate_hz: 5000"))
    r = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert f"{bad}:" in r.stderr and "control.rate_hz: must be 1..1000 Hz" in r.stderr
