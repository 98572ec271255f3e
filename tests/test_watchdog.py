"""The loop watchdog (issue #23 item 4): torque off when the loop's thread is blocked, judged from the
simulated servos' registers; its deadlines pinned at their boundaries; the daemon's exit code."""

import json
import signal
import subprocess
import sys
import threading
import time
import types

import pytest

from spiderbot_rt import runtime
from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.control.watchdog import WATCHDOG_EXIT, LoopWatchdog, watchdog_timeout_s
from spiderbot_rt.sim.scenario import apply, parse
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import RealClock

from conftest import CONFIG, wait_for_stderr

RUN = [sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--config", CONFIG, "--no-teleop", "--quiet",
       "--no-log"]


def all_off(world) -> bool:
    return all(s.get("torque_enable") == 0 for s in world.servos.values())


def _dog(**kw):
    loop = types.SimpleNamespace(robot=types.SimpleNamespace(buses={}), exiting=False)
    return LoopWatchdog(loop, **{"timeout_s": 0.25, "shutdown_s": 2.0, "stop_grace_s": 0.5, **kw}), loop


# -- the deadlines, at their boundaries -------------------------------------------------------------------
def test_no_tick_for_the_timeout_fires_and_not_a_moment_before():
    dog, _ = _dog()
    assert dog.check(1000.0) is None                 # not ticking yet: start-up (torque off)
    dog._last_beat = 100.0
    assert dog.check(100.25) is None
    assert "no control tick completed for 250 ms" in dog.check(100.25 + 1e-6)


def test_a_stop_not_honoured_within_shutdown_s_plus_grace_fires_though_ticks_go_on():
    dog, _ = _dog()
    dog._stop_t = 100.0
    dog._last_beat = 102.5                           # still ticking
    assert dog.check(102.5) is None
    assert "stop request was not honoured within 2.50 s" in dog.check(102.5 + 1e-6)
    dog.stop_requested()                             # a second signal does not move the deadline
    assert dog._stop_t == 100.0


def test_the_final_torque_off_has_the_latched_bound_not_the_tick_timeout():
    dog, loop = _dog()
    dog._last_beat = 100.0
    loop.exiting = True
    assert dog.check(200.0) is None                  # the tick loop ended here
    assert dog.check(202.0) is None
    assert "final torque off did not finish within 2 s" in dog.check(202.0 + 1e-6)


def test_latched_ticks_have_the_latched_bound():
    """In FAULT or ESTOP the loop's thread is turning torque off itself (a silent servo's read-back
    retries take a while): 2 s, not 0.25."""
    from spiderbot_rt.control.safety import State
    dog, loop = _dog()
    loop.state = State.FAULT
    dog._last_beat = 100.0
    assert dog.check(102.0) is None
    assert "limit 2000 ms while latched" in dog.check(102.0 + 1e-6)
    loop.state = State.RUNNING
    assert "limit 250 ms)" in dog.check(100.25 + 1e-6)


def test_the_timeout_is_watchdog_periods_of_the_control_period(config):
    assert watchdog_timeout_s(config) == config.safety.watchdog_periods / config.control.rate_hz == 0.24
    assert LoopWatchdog(_dog()[1], timeout_s=0.24, shutdown_s=2.0).stop_grace_s == 0.5


@pytest.mark.realtime
@pytest.mark.timeout(20)
def test_a_fenced_bus_never_sends_again(robot, world):
    """After the fence the loop's own bus objects block: a thread that wakes up cannot put anything on
    the wire (a goal position, a torque on)."""
    loop = types.SimpleNamespace(robot=robot, exiting=False)
    LoopWatchdog(loop, timeout_s=0.25, shutdown_s=2.0).fence()
    sent = {n: w.bytes_from_host for n, w in world.wires.items()}
    bus = robot.buses["left"]
    goals = {sid: 2048 for sid in bus.servos}
    t = threading.Thread(target=bus.sync_write, args=("goal_position", goals), daemon=True)
    t.start()
    t.join(0.3)
    assert t.is_alive()                                                       # parked
    assert {n: w.bytes_from_host for n, w in world.wires.items()} == sent   # nothing reached the servos


# -- a blocked loop thread: torque off within the bound, read back from the servos ------------------------
def _real_clock_runtime(config, tmp_path):
    """The simulated robot in real time, in this (loaded, 2-CPU) test process: the overrun and stall
    triggers off, so that only what a test provokes ends the run."""
    import dataclasses
    from spiderbot_rt.robot.config import TRIGGER_OFF
    config = dataclasses.replace(config, safety=dataclasses.replace(config.safety, overrun_limit=TRIGGER_OFF))
    world = SimWorld(config, RealClock())
    rt = runtime.build(config, world=world, commands=FixedCommand(Command(vx=0.3, source="test")),
                       latch_file=str(tmp_path / "state.json"))
    return rt, world


@pytest.mark.realtime
@pytest.mark.timeout(60)
def test_a_hung_loop_thread_gets_torque_off_from_the_watchdog(config, tmp_path):
    rt, world = _real_clock_runtime(config, tmp_path)
    exits, done = [], threading.Event()
    # 1 s rather than the default 0.24 s: a loaded test machine must not fire it before the hang (the
    # default's boundary is pinned above, and the daemon test below runs with it)
    dog = LoopWatchdog(rt.loop, timeout_s=1.0, shutdown_s=config.safety.shutdown_s,
                       exit_fn=lambda code: (exits.append(code), done.set()))
    rt.loop.observers.add(dog)
    apply(rt, parse(["standup+0.5s loop hang"], config))    # a driver call that never returns
    dog.start()
    threading.Thread(target=rt.loop.run, kwargs={"duration_s": 30}, daemon=True, name="test-loop").start()
    try:
        assert done.wait(40), "the watchdog never fired"
        assert exits == [WATCHDOG_EXIT]
        assert all_off(world)                                         # the servos' registers
        assert dog.torque_problems == [] and dog.latch_problem is None
        # fired within one check interval (plus a loaded machine's scheduling) of the deadline, and
        # torque off verified within the take-over's bound
        late = dog.fired_at - dog._last_beat - dog.timeout_s
        assert 0 < late < 0.5, late
        assert dog.torque_off_at - dog.fired_at < dog.takeover_s
        s = json.load(open(tmp_path / "state.json"))
        assert s["state"] == "FAULT" and s["causes"][-1]["text"].startswith("watchdog: no control tick")
        assert "scenario.py" in s["causes"][-1]["text"]               # where the loop's thread is stuck
        assert s["running"] is not None                               # the next start knows it was unclean
    finally:
        dog.close()
        world.close()


@pytest.mark.realtime
@pytest.mark.timeout(60)
def test_a_stop_the_loop_never_takes_is_enforced_by_the_watchdog(config, tmp_path):
    """Ticks go on but the stop never reaches the loop (a broken handler): after shutdown_s + grace the
    watchdog turns torque off."""
    rt, world = _real_clock_runtime(config, tmp_path)
    exits, done = [], threading.Event()
    dog = LoopWatchdog(rt.loop, timeout_s=5.0, shutdown_s=config.safety.shutdown_s, stop_grace_s=0.5,
                       exit_fn=lambda code: (exits.append(code), done.set()))
    rt.loop.observers.add(dog)
    dog.start()
    threading.Thread(target=rt.loop.run, kwargs={"duration_s": 60}, daemon=True, name="test-loop").start()
    try:
        deadline = time.monotonic() + 30
        while rt.loop.state.value not in ("STANDUP", "STAND", "RUNNING") and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
        assert not all_off(world)
        t0 = time.monotonic()
        dog.stop_requested()                     # the signal arrived; the loop is never told
        assert done.wait(10)
        took = time.monotonic() - t0
        assert config.safety.shutdown_s + dog.stop_grace_s < took < config.safety.shutdown_s + dog.stop_grace_s + 1.0
        assert exits == [WATCHDOG_EXIT] and all_off(world)
        assert "stop request was not honoured" in dog.fired
    finally:
        dog.close()
        world.close()


@pytest.mark.realtime
@pytest.mark.timeout(90)
def test_the_daemon_blocked_in_a_driver_call_ignores_no_stop_and_exits_5(tmp_path):
    """`--inject 'running+0.3s loop hang'`: SIGTERMs cannot reach the blocked loop; the watchdog ends the
    run with torque off (verified) and exit 5, and the next start is latched. (The config's watchdog at
    1 s and its overrun trigger off: a test machine under a load of 10 has 0.3 s gaps of its own.)"""
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(open(CONFIG).read().replace("  overrun_limit: 10\n", "  overrun_limit: null\n  watchdog_periods: 50\n"))
    run = [c if c != CONFIG else str(cfg) for c in RUN]
    p = subprocess.Popen(run + ["--vx", "0.3", "--duration", "30", "--inject", "running+0.3s loop hang"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = wait_for_stderr(p, "-> RUNNING", 60)
        assert "-> RUNNING" in seen, seen
        time.sleep(0.35)
        p.send_signal(signal.SIGTERM)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=20)
        assert p.returncode == WATCHDOG_EXIT, err[-2000:]
        assert "watchdog: no control tick completed" in err and "scenario.py" in err
        assert "watchdog: torque off verified on every servo; FAULT latched" in err
        assert "spiderbot-rt safety latch --clear --sim" in err
    finally:
        p.kill()
        p.wait()
    r = subprocess.run(run + ["--duration", "1", "--inject", "running+0.3s loop hang"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 3 and "latched by an earlier run" in r.stdout, r.stdout[-1000:]
    assert "watchdog: no control tick" in r.stdout and "STANDUP" not in r.stdout


def test_a_starved_process_gets_one_more_look_but_never_two():
    """The watchdog's own late wake-up means the whole process waited for a CPU: one round is skipped
    so the loop can tick; a second late round in a row counts."""
    dog, _ = _dog()
    dog._last_beat = 100.0
    assert dog.round(100.3, late_s=0.126) is None            # starved: skipped
    assert "no control tick" in dog.round(100.35, late_s=0.126)   # again late: it counts now
    dog2, _ = _dog()
    dog2._last_beat = 100.0
    assert "no control tick" in dog2.round(100.3, late_s=0.125)   # half the timeout is not starved
