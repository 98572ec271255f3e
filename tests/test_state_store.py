"""The persisted state (issue #23 items 1 and 9): no torque without a latch that persists, one store for
the loop, `safety latch` and the next start, per-config simulator state. Judged from the simulated
servos' registers (torque never on) and the state file itself."""

import errno
import json
import os
import subprocess
import sys
import time

import pytest

from spiderbot_rt import runtime
from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.control.persist import (RESERVE_BYTES, RESERVE_NAME, StateStore, StateStoreError, _OsFs,
                                          default_state_dir, state_path)
from spiderbot_rt.control.safety import State
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import SimClock

from conftest import CONFIG

RUN = [sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", "--config", CONFIG, "--no-teleop", "--quiet",
       "--no-log"]


class Disk(_OsFs):
    """The state directory's disk: ``free`` bytes left (None: plenty), or every write failing with
    ``fail`` (EROFS: read-only). Reserve files give their bytes back when deleted."""

    def __init__(self, free=None, fail=None):
        self.free, self.fail = free, fail

    def _take(self, n):
        if self.free is not None:
            if n > self.free:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.free -= n

    def open(self, path, flags, mode=0o777):
        if self.fail and flags & (os.O_WRONLY | os.O_CREAT):
            raise OSError(self.fail, os.strerror(self.fail), path)
        return os.open(path, flags, mode)

    def write(self, fd, data):
        if self.fail:
            raise OSError(self.fail, os.strerror(self.fail))
        self._take(len(data))
        return os.write(fd, data)

    def fallocate(self, fd, size):
        self._take(size)
        os.ftruncate(fd, size)

    def unlink(self, path):
        if self.free is not None and path.endswith(RESERVE_NAME):
            self.free += os.path.getsize(path)
        os.unlink(path)


def torque_ons(world) -> int:
    return sum(s.torque_on_count for s in world.servos.values())


def all_off(world) -> bool:
    return all(s.get("torque_enable") == 0 for s in world.servos.values())


def build(config, clock, world, path, command=None):
    return runtime.build(config, clock=clock, world=world, latch_file=str(path),
                         commands=FixedCommand(command or Command(vx=0.3, source="test")))


def saved(path) -> dict:
    return json.loads(open(path).read())


# -- the state directory cannot hold the latch: refused in IMU_CALIBRATION, torque never on ---------------
@pytest.mark.parametrize("disk", [Disk(fail=errno.EROFS), Disk(free=1000)], ids=["read-only", "full"])
def test_a_state_directory_that_cannot_hold_the_latch_refuses_before_any_torque(config, clock, world,
                                                                                 tmp_path, disk):
    rt = build(config, clock, world, tmp_path / "state" / "state.json")
    rt.loop.supervisor.latch.fs = disk
    try:
        with pytest.raises(StateStoreError) as e:
            rt.loop.run(duration_s=10)
    finally:
        rt.close()
    msg = str(e.value)
    assert "\n" not in msg and "cannot hold the latch" in msg and "torque stays off" in msg
    assert ("Read-only" in msg) if disk.fail else (f"reserve {RESERVE_BYTES // 1024} KiB" in msg)
    assert rt.loop.state == State.IMU_CALIBRATION                       # never left it
    assert [t.new for t in rt.loop.transitions] == ["IMU_CALIBRATION"]
    assert torque_ons(world) == 0 and all_off(world)                   # the servos' own record


def test_a_real_read_only_directory_is_refused_by_run_with_one_line(tmp_path):
    """A state directory that is a file (a real OS error, no root needed to provoke it)."""
    f = tmp_path / "not-a-dir"
    f.write_text("x")
    r = subprocess.run(RUN + ["--duration", "5"], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "SPIDERBOT_STATE_DIR": str(f)})
    assert r.returncode == 2, r.stderr[-2000:]
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "cannot hold the latch" in err[0], r.stderr[-2000:]
    assert "STANDUP" not in r.stderr and "Traceback" not in r.stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through a read-only mode")
def test_a_chmod_read_only_directory_is_refused(config, clock, world, tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    rt = build(config, clock, world, d / "state.json")
    try:
        with pytest.raises(StateStoreError):
            rt.loop.run(duration_s=5)
    finally:
        rt.close()
        d.chmod(0o755)
    assert torque_ons(world) == 0


def test_logs_that_fill_the_disk_cannot_take_the_latch_with_them(config, clock, world, tmp_path):
    """The reserve: a fault on a full disk is still persisted (the reserve is released for it); the
    next start, with no room for a new reserve, refuses before any torque."""
    path = tmp_path / "state" / "state.json"
    disk = Disk(free=RESERVE_BYTES + 64 * 1024)
    rt = build(config, clock, world, path)
    rt.loop.supervisor.latch.fs = disk

    def on_tick(r):
        if r.state == "RUNNING" and disk.free:
            disk.free = 0                                   # the logs took the rest
            world.servos["FL_coxa"].faults.no_reply = -1
    try:
        summary = rt.loop.run(duration_s=8, on_tick=on_tick)
    finally:
        rt.close()
    assert summary["ended"] == "fault" and all_off(world)
    s = saved(path)
    assert s["state"] == "FAULT" and "FL_coxa unresponsive" in s["causes"][0]["text"]
    assert rt.loop.supervisor.latch.reserve_used and not (path.parent / RESERVE_NAME).exists()
    assert not any("not persisted" in c for c in summary["causes"])
    # restarted on the same full disk: no reserve can be made, so no start
    clock2 = SimClock()
    world2 = SimWorld(config, clock2)
    rt2 = build(config, clock2, world2, path)
    rt2.loop.supervisor.latch.fs = Disk(free=0)
    try:
        with pytest.raises(StateStoreError):
            rt2.loop.run(duration_s=5)
    finally:
        rt2.close()
        world2.close()
    assert torque_ons(world2) == 0


def test_a_latch_write_that_fails_while_running_keeps_torque_off_until_it_persists(config, clock, world, tmp_path):
    path = tmp_path / "state.json"
    rt = build(config, clock, world, path)
    loop = rt.loop
    store = loop.supervisor.latch
    try:
        loop.start()
        loop.run_for(config.safety.standup_s + 0.3)
        assert loop.state == State.RUNNING
        ons = torque_ons(world)
        store.fs = Disk(fail=errno.EIO)
        loop.commands = FixedCommand(Command(estop=True, source="test"))
        loop.run_for(0.1)
        assert loop.state == State.ESTOP and all_off(world)
        assert any(c.startswith("latch not persisted") for c in loop.supervisor.causes)
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        loop.run_for(0.5)
        assert loop.state == State.ESTOP and "latch not persisted" in loop.faults[-1]   # refused
        assert torque_ons(world) == ons and all_off(world)
        store.fs = _OsFs()                                  # the disk is back
        loop.run_for(0.2)
        assert loop.state in (State.STANDUP, State.STAND) and torque_ons(world) == ons + 12
    finally:
        rt.close()


# -- one store: structured causes, restarts, the unclean end, the commands -------------------------------
def _run_once(config, path, command, seconds=2.0):
    clock = SimClock()
    world = SimWorld(config, clock)
    rt = build(config, clock, world, path, command)
    try:
        return rt.loop.run(duration_s=seconds), world
    finally:
        rt.close()
        world.close()


def test_restarts_are_counted_on_the_cause_and_never_rewrap_it(config, tmp_path):
    path = tmp_path / "state.json"
    summary, _ = _run_once(config, path, Command(estop=True, source="op"))
    assert summary["ended"] == "estop"
    for n in (1, 2):
        summary, world = _run_once(config, path, Command(source="test"), 1.5)
        assert summary["ended"] == "estop" and torque_ons(world) == 0
        s = saved(path)
        assert [c["text"] for c in s["causes"]] == ["e-stop from op held at start-up"]
        assert s["causes"][0]["restarts"] == n and s["running"] is None
        reason = summary["transitions"][-1][3]
        assert f"restart {n}" in reason and "spiderbot-rt teleop send --reset" in reason
        assert "spiderbot-rt safety latch --clear" in reason


def test_clear_clears_everything_it_reports_then_a_clean_start(config, tmp_path):
    """`safety latch --clear` on the store the daemon uses (the default one for this config): the latch,
    its causes and an unclean run's marker; then the next start stands up."""
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    path = state_path(default_state_dir(), simulated=True, config_path=CONFIG)
    store = StateStore(path)
    store.save(State.FAULT, ["servo FL_coxa unresponsive for 5 ticks"])
    s = saved(path)
    s["running"] = {"pid": 999999, "boot": "another boot", "started": time.time() - 60}   # a killed run
    open(path, "w").write(json.dumps(s))
    r = CliRunner().invoke(main, ["safety", "latch", "--config", CONFIG])
    assert r.exit_code == 0 and "latched: FAULT" in r.output and "unclean" in r.output
    assert "FL_coxa unresponsive" in r.output and "spiderbot-rt safety latch --clear --sim" in r.output
    r = CliRunner().invoke(main, ["safety", "latch", "--config", CONFIG, "--clear"])
    assert r.exit_code == 0 and "cleared" in r.output and not os.path.exists(path)
    r = CliRunner().invoke(main, ["safety", "latch", "--config", CONFIG, "--json"])
    rep = json.loads(r.output)["stores"][0]
    assert not rep["latched"] and not rep["unclean_previous_run"]
    # the daemon's default store, same config: a clean start
    clock = SimClock()
    world = SimWorld(config, clock)
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(source="test")))
    try:
        assert rt.loop.supervisor.latch.path == path
        summary = rt.loop.run(duration_s=config.safety.standup_s + 2)
    finally:
        rt.close()
        world.close()
    assert summary["ended"] == "clean" and "STAND" in [t[2] for t in summary["transitions"]]
    assert torque_ons(world) == 12 and all_off(world)
    assert saved(path)["running"] is None and saved(path)["state"] is None


@pytest.mark.realtime
def test_a_running_daemon_is_not_cleared_and_not_started_twice(tmp_path):
    from spiderbot_rt.control.persist import _boot_id
    p = subprocess.Popen(["bash", "-c", "exec -a spiderbot-rt sleep 30"])
    try:
        path = tmp_path / "state.json"
        path.write_text(json.dumps({"format": 1, "state": None, "causes": [],
                                    "running": {"pid": p.pid, "boot": _boot_id(), "started": time.time()}}))
        time.sleep(0.1)
        with pytest.raises(StateStoreError, match="is running"):
            StateStore(str(path)).clear_all()
        with pytest.raises(StateStoreError, match="another spiderbot-rt"):
            StateStore(str(path)).begin_session()
    finally:
        p.kill()
        p.wait()
    StateStore(str(path)).clear_all()     # dead now: cleared
    assert not path.exists()


def test_the_earlier_layout_is_honoured_for_the_robot_and_ignored_for_the_simulator(config, tmp_path):
    from spiderbot_rt.control.persist import open_store
    d = tmp_path / "state"
    d.mkdir()
    (d / "latch.json").write_text(json.dumps({"state": "ESTOP", "causes": ["e-stop from op"], "time": 1.0}))
    (d / "latch-sim.json").write_text(json.dumps({"state": "FAULT", "causes": ["old rehearsal"], "time": 1.0}))
    import dataclasses
    cfg = dataclasses.replace(config, safety=dataclasses.replace(config.safety, state_dir=str(d)))
    robot = open_store(cfg, simulated=False)
    assert robot.load() == (State.ESTOP, ["e-stop from op"])
    robot.begin_session()
    assert not (d / "latch.json").exists() and saved(robot.path)["state"] == "ESTOP"   # moved, not lost
    assert open_store(cfg, simulated=True).load() is None     # the old one-for-every-checkout sim latch


def test_simulator_state_is_per_config_and_per_rehearsal(tmp_path):
    d = str(tmp_path)
    a = state_path(d, simulated=True, config_path=CONFIG)
    b = state_path(d, simulated=True, config_path=str(tmp_path / "other.yaml"))
    r1 = state_path(d, simulated=True, config_path=CONFIG, scenario=["5s FL_coxa no_reply"])
    r2 = state_path(d, simulated=True, config_path=CONFIG, scenario=["5s policy nan"])
    assert len({a, b, r1, r2, state_path(d, simulated=False)}) == 5


@pytest.mark.timeout(150)
def test_readme_quick_start_works_right_after_a_readme_rehearsal():
    """The README's rehearsal (latched, exit 6: the silent servo's final torque off cannot be read back), then the README's quick start in the same environment.
    Both on the simulated clock (``--clock sim``: the same loop and the same state store; in real time a
    loaded machine latches "repeated stalls" first, which is not what this is about)."""
    sim_time = ["--clock", "sim"]
    r = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", *sim_time, "--vx", "0.3",
                        "--duration", "8", "--inject", "running+1s FL_coxa no_reply"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 6 and "FL_coxa unresponsive" in r.stdout, r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "run", "--sim", *sim_time, "--duration", "10"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "STANDUP -> STAND" in r.stderr and "latched" not in r.stdout


def test_doctor_proves_the_state_directory_and_reports_the_latch(config, tmp_path, monkeypatch):
    from spiderbot_rt.service.doctor import FAIL, PASS, WARN, _state_dir
    rows = {c.name: c for c in _state_dir(config, True)}
    assert rows["state dir"].status == PASS and "writable (proved)" in rows["state dir"].detail
    assert rows["latch"].status == PASS
    store = StateStore(state_path(default_state_dir(), simulated=True, config_path=config.path))
    store.save(State.ESTOP, ["e-stop from op"])
    rows = {c.name: c for c in _state_dir(config, True)}
    assert rows["latch"].status == WARN and "e-stop from op" in rows["latch"].detail
    assert "spiderbot-rt safety latch --clear --sim" in rows["latch"].detail
    f = tmp_path / "file"
    f.write_text("x")
    monkeypatch.setenv("SPIDERBOT_STATE_DIR", str(f))
    rows = {c.name: c for c in _state_dir(config, True)}
    assert rows["state dir"].status == FAIL and "not writable" in rows["state dir"].detail
