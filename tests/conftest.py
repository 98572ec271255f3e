"""Shared fixtures: a simulated robot on a simulated clock, built from the shipped robot description."""

from __future__ import annotations

import os
import tempfile

import pytest

from spiderbot_rt.robot.config import load_config
from spiderbot_rt.robot.hardware import Robot
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import SimClock

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(REPO, "config", "spiderbot.yaml")

# module- and session-scoped fixtures run before the per-test state directory below is set: they get
# one of their own for the whole session, never the user's real latch
os.environ["SPIDERBOT_STATE_DIR"] = tempfile.mkdtemp(prefix="spiderbot-test-state-")


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    """Each test gets its own state directory (latched faults persist there), subprocesses included."""
    d = tmp_path / "state"
    monkeypatch.setenv("SPIDERBOT_STATE_DIR", str(d))
    return d


@pytest.fixture
def config():
    return load_config(CONFIG)


@pytest.fixture
def clock():
    return SimClock()


@pytest.fixture
def world(config, clock):
    w = SimWorld(config, clock)  # registering its buses teaches pyserial sim:// (nothing does on import)
    yield w
    w.close()


@pytest.fixture
def robot(world, config, clock):
    """The Robot configured (buses open, servos verified) on the simulated world's ports."""
    r = Robot(config.with_ports(world.port_urls()), clock)
    r.configure()
    yield r
    r.close()


# What a wall-clock test (marked ``realtime``) switches off when it is not about loop timing: on a loaded
# 2-core machine (two CPU hogs, other jobs) a real-time loop misses deadlines of its own, and the stall
# trigger (one gap > overrun_limit periods: 220 ms at 50 Hz) or the loop watchdog (12 periods: 240 ms)
# would end the run before what the test provokes. null switches the overrun and stall triggers off; the
# watchdog stays on at its widest bound (1 s of ticks at 50 Hz). The triggers themselves are pinned on the
# simulated clock (tests/test_faults.py, test_safety.py, test_watchdog.py).
LOAD_TOLERANT = {"safety": {"overrun_limit": None, "watchdog_periods": 50}}


def load_tolerant_config(directory, overrides: dict | None = None, base: str = CONFIG) -> str:
    """A copy of ``base`` (default config/spiderbot.yaml) in ``directory`` with LOAD_TOLERANT and
    ``overrides`` (nested dicts, e.g. {"buses": {"left": {"retries": 3}}}, merged key by key) applied;
    returns its path. Relative paths in the copy resolve
    against ``directory`` (none of the shipped config's exists beside it either)."""
    import yaml

    def merge(into: dict, changes: dict) -> None:
        for k, v in changes.items():
            if isinstance(v, dict) and isinstance(into.get(k), dict):
                merge(into[k], v)
            else:
                into[k] = v
    with open(base) as f:
        doc = yaml.safe_load(f)
    merge(doc, LOAD_TOLERANT)
    merge(doc, overrides or {})
    path = os.path.join(str(directory), "load-tolerant.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
    return path


def wait_for_stderr(proc, text: str, timeout_s: float = 60.0) -> str:
    """Read a running process's stderr line by line until ``text`` appears (or it ends, or the timeout);
    returns what was read. The caller asserts on it."""
    import time
    deadline = time.monotonic() + timeout_s
    seen = ""
    while text not in seen and time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        seen += line
    return seen


def recorded_run(config, clock, world, directory, seconds, commands=None):
    """The daemon's loop run for ``seconds`` on the simulated clock with an MCAP recorder in
    ``directory`` (default command: walk at 0.3 m/s); returns (runtime, log path)."""
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.logs.recorder import Recorder
    rec = Recorder(config, str(directory), clock_ns=clock.now_ns)
    rt = runtime.build(config, clock=clock, world=world, recorder=rec,
                       commands=commands or FixedCommand(Command(vx=0.3, source="t")))
    rec.start(rt)
    try:
        rt.loop.run(duration_s=seconds)
    finally:
        path = rec.close()
        rt.close()
    return rt, path


def faulted_run(directory, inject, seconds: float = 9.0, vx: float = 0.3, config_path: str = CONFIG):
    """A recorded run on the simulated clock (the recorder on the same clock, so log times are tick times)
    with ``inject`` (``--inject`` lines, e.g. ``["6s ML_femur jam"]``) scripted into the simulated parts;
    returns (summary, log path). Its own latch in ``directory``/state."""
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.logs.recorder import Recorder
    from spiderbot_rt.sim.scenario import apply, parse
    config = load_config(config_path)
    clock = SimClock()
    world = SimWorld(config, clock)
    rec = Recorder(config, os.path.join(str(directory), "logs"), clock_ns=clock.now_ns)
    rt = runtime.build(config, clock=clock, world=world, recorder=rec,
                       commands=FixedCommand(Command(vx=vx, source="t")),
                       latch_file=os.path.join(str(directory), "state", "latch.json"))
    apply(rt, parse(list(inject), config))
    rec.start(rt)
    try:
        summary = rt.loop.run(duration_s=seconds)
    finally:
        path = rec.close()
        rt.close()
        world.close()
    return summary, path
