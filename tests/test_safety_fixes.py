"""The independent review's findings on the safety core (one section per finding), each judged from the
simulated robot itself: the servos' registers, the bytes on the simulated wire, the state file, the log."""

from __future__ import annotations

import os
import shutil
import threading
import types

import pytest

from spiderbot_rt.feetech.bus import ReadGroup, drive


# -- 1. a fenced bus stops the exchange already in flight ------------------------------------------------
def _park_probe(target, *args):
    t = threading.Thread(target=target, args=args, daemon=True)
    t.start()
    return t


@pytest.mark.timeout(20)
def test_a_fence_after_the_first_attempt_stops_the_retry(robot, world):
    """A Write(torque_enable=1) whose first request is lost on the wire (no reply), fenced right after
    that first send (as the watchdog does from its thread): the retry never reaches the servo."""
    bus = robot.buses["left"]
    sid = min(bus.servos)
    name = next(j.name for j in robot.joints if j.bus == "left" and j.id == sid)
    world.wires["left"].drop_requests(sid, 1)
    line = bus.line
    inner_send = line.send
    sends = []

    def send(data):
        inner_send(data)
        sends.append(data)
        if len(sends) == 1:
            bus.fence()
    line.send = send
    t = _park_probe(bus.write, sid, "torque_enable", 1)
    t.join(1.0)
    assert t.is_alive()                                   # parked in the exchange, for good
    assert len(sends) == 1                                # the retry never went out
    assert world.servos[name].get("torque_enable") == 0   # the servo's register: still off


@pytest.mark.timeout(20)
def test_a_fence_between_two_sends_of_one_exchange_stops_the_second(robot, world):
    """An exchange whose steps send twice without waiting (writes that wait for nothing), fenced right
    after the first: the second never reaches its servo."""
    from spiderbot_rt.feetech import protocol
    from spiderbot_rt.feetech.bus import Exchange, Step

    class TwoTorqueOns(Exchange):
        __slots__ = ("ids",)

        def __init__(self, ids):
            self.ids = ids

        def steps(self, bus):
            for sid in self.ids:
                yield Step(protocol.write(sid, 40, b"\x01"))   # torque_enable, no reply awaited

    bus = robot.buses["left"]
    first, second = sorted(bus.servos)[:2]
    line = bus.line
    inner_send = line.send

    def send(data):
        inner_send(data)
        bus.fence()
    line.send = send
    t = _park_probe(bus.run, TwoTorqueOns([first, second]))
    t.join(1.0)
    assert t.is_alive()
    by_id = {j.id: j.name for j in robot.joints if j.bus == "left"}
    assert world.servos[by_id[first]].get("torque_enable") == 1     # sent before the fence
    assert world.servos[by_id[second]].get("torque_enable") == 0    # never sent


@pytest.mark.timeout(20)
def test_a_fence_during_meanwhile_stops_the_exchanges_in_flight(robot, world):
    """Fenced while the loop's thread is inside drive() (in ``meanwhile``, where the IMU read or a stall
    would be): nothing more goes on either wire, and the thread parks."""
    gate, inside = threading.Event(), threading.Event()

    def meanwhile():
        inside.set()
        gate.wait()
    buses = list(robot.buses.values())
    t = _park_probe(drive, buses, [ReadGroup(["present_position"]) for _ in buses], meanwhile)
    assert inside.wait(5)
    for b in buses:
        b.fence()
    before = {n: w.bytes_from_host for n, w in world.wires.items()}
    gate.set()
    t.join(1.0)
    assert t.is_alive()
    assert {n: w.bytes_from_host for n, w in world.wires.items()} == before


@pytest.mark.realtime
@pytest.mark.timeout(30)
def test_a_fence_during_meanwhile_on_a_tty_stops_reads_and_sends(config):
    """The file-descriptor path (a USB adapter; here a pty with the emulated firmware behind it): the
    poll path reads nothing more from the fd once fenced (the shadow's replies are its own) and sends
    no next request."""
    from spiderbot_rt.feetech.bus import FeetechBus
    from spiderbot_rt.sim.pty_server import PtyBus
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import RealClock
    world = SimWorld(config, RealClock(), register=False)
    server = PtyBus("left", world.wires["left"], 1_000_000, world.clock).start()
    bus = FeetechBus.open(server.path, 1_000_000, {j.id: j.model for j in config.joints_on("left")}, name="left")
    try:
        assert bus.line.kind == "fd"
        gate, inside = threading.Event(), threading.Event()

        def meanwhile():
            inside.set()
            gate.wait()
        t = _park_probe(drive, [bus], [ReadGroup(["present_position"])], meanwhile)
        assert inside.wait(5)
        bus.fence()
        import time
        time.sleep(0.05)                     # the first request's reply is in the fd by now
        sent, got = world.wires["left"].bytes_from_host, bus.bus_stats.bytes_received
        gate.set()
        t.join(1.0)
        assert t.is_alive()
        assert world.wires["left"].bytes_from_host == sent     # no next request on the wire
        assert bus.bus_stats.bytes_received == got == 0         # and the reply left in the fd
        # the shadow's bus on the same port (a long allowance: a loaded machine's pty server is slow)
        fresh = FeetechBus(bus.port, bus.servos, name="left", reply_allowance_s=1.0)
        fresh.stale = True
        assert not fresh.read_group(["present_position"]).missing
    finally:
        bus.close()
        server.stop()


@pytest.mark.realtime
@pytest.mark.timeout(30)
def test_a_fence_during_the_poll_leaves_the_shadows_reply_to_the_shadow(config):
    """The loop's thread waiting in the fd poll for a reply that will not come (its request was lost),
    fenced there; the shadow's bus then asks on the same port: the woken loop thread must not read the
    shadow's reply off the fd (it parks), so the shadow's first attempt is answered."""
    import time
    from spiderbot_rt.feetech.bus import FeetechBus, Ping
    from spiderbot_rt.sim.pty_server import PtyBus
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import RealClock
    world = SimWorld(config, RealClock(), register=False)
    server = PtyBus("left", world.wires["left"], 1_000_000, world.clock).start()
    servos = {j.id: j.model for j in config.joints_on("left")}
    bus = FeetechBus.open(server.path, 1_000_000, servos, name="left", retries=0, reply_allowance_s=5.0)
    try:
        sid = min(servos)
        world.wires["left"].drop_requests(sid, 1)
        t = _park_probe(drive, [bus], [Ping(sid)])
        time.sleep(0.3)                     # in the poll, waiting up to 5 s
        bus.fence()
        shadow = FeetechBus(bus.port, servos, name="left", retries=0, reply_allowance_s=1.0)
        assert shadow.ping(sid) is not None                      # answered on its first and only try
        t.join(0.5)
        assert t.is_alive() and bus.bus_stats.bytes_received == 0
    finally:
        bus.close()
        server.stop()


# -- 2. a restart from the persisted latch keeps its causes when the IMU calibration fails ---------------
JAM = ("servo FL_femur does not follow its target: moved 0.01 rad while the target swept 0.30 rad over 50 "
       "ticks (jammed?)")


def _state_build(config, clock, world, path, command=None):
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command, FixedCommand
    return runtime.build(config, clock=clock, world=world, latch_file=str(path),
                         commands=FixedCommand(command or Command(source="test")))


def _saved(path) -> dict:
    import json
    return json.loads(open(path).read())


@pytest.mark.timeout(60)
def test_a_latched_restart_whose_imu_calibration_fails_keeps_the_earlier_causes(config, clock, world, tmp_path,
                                                                               caplog):
    """The jam persisted, FL_femur still jammed, I2C errors during this start's calibration: the reset
    still needs the jammed joint moved by hand (torque stays off on the servo), the earlier cause stays
    in the state file, and the restart line is said."""
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.control.persist import StateStore
    from spiderbot_rt.control.safety import State
    path = tmp_path / "state.json"
    StateStore(str(path)).save(State.FAULT, [JAM])
    world.servos["FL_femur"].faults.jammed = True
    rt = _state_build(config, clock, world, path)
    loop = rt.loop
    try:
        world.imu.faults.errno, world.imu.faults.count = 5, 10**9    # EIO through the calibration
        loop._begin_session = True
        with caplog.at_level("INFO", logger="spiderbot.loop"):
            loop.start()
        assert loop.state == State.FAULT
        assert "latched by an earlier run" in caplog.text
        assert JAM in [c.text for c in loop._causes]
        texts = [c["text"] for c in _saved(path)["causes"]]
        assert texts[0] == JAM and any(t.startswith("IMU calibration failed") for t in texts)
        world.imu.faults.errno, world.imu.faults.count = 0, 0       # the IMU recovers
        loop.run_for(1.0)
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        loop.run_for(0.3)
        assert loop.state == State.FAULT
        assert any("move FL_femur by hand" in f for f in loop.faults)
        assert world.servos["FL_femur"].get("torque_enable") == 0
        assert world.servos["FL_femur"].torque_on_count == 0
        assert JAM in [c["text"] for c in _saved(path)["causes"]]
    finally:
        rt.close()


@pytest.mark.timeout(60)
def test_a_persisted_estop_stays_an_estop_when_the_imu_calibration_fails(config, clock, world, tmp_path):
    from spiderbot_rt.control.loop import exit_code
    from spiderbot_rt.control.persist import StateStore
    from spiderbot_rt.control.safety import State
    path = tmp_path / "state.json"
    StateStore(str(path)).save(State.ESTOP, ["e-stop from op"])
    rt = _state_build(config, clock, world, path)
    world.imu.faults.errno, world.imu.faults.count = 5, 10**9    # after the build's probe: EIO from here
    try:
        summary = rt.loop.run(duration_s=0.5)
    finally:
        rt.close()
    assert summary["final_state"] == "ESTOP" and exit_code(summary) == 4
    s = _saved(path)
    assert s["state"] == "ESTOP" and s["causes"][0]["text"] == "e-stop from op"
    assert all(v.get("torque_enable") == 0 for v in world.servos.values())


# -- 3. a latch whose write failed is written by the next write, never replaced by "unlatched" ------------
@pytest.mark.timeout(120)
def test_a_latch_write_that_failed_is_written_once_the_disk_is_back(config, clock, world, tmp_path):
    """The LATCH write fails (EIO); the disk comes back; a reset is refused (the jam not moved by hand),
    which re-proves the directory; then a clean stop. The state file holds the latch after the refused
    reset and after the stop, and the next start stays latched with torque off on every servo."""
    import errno
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.control.persist import StateStore, _OsFs
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import SimClock
    from test_state_store import Disk
    path = tmp_path / "state.json"
    rt = _state_build(config, clock, world, path, Command(vx=0.3, source="test"))
    loop, store = rt.loop, rt.loop.supervisor.latch
    phase, seen = [0], {}

    def on_tick(rec):
        if phase[0] == 0 and loop.state == State.RUNNING and rec.tick > 200:
            store.fs = Disk(fail=errno.EIO)
            world.servos["FL_femur"].faults.jammed = True
            phase[0] = 1
        elif phase[0] == 1 and loop.state == State.FAULT:
            assert any(c.startswith("latch not persisted") for c in loop.supervisor.causes)
            store.fs = _OsFs()
            loop.commands = FixedCommand(Command(reset=True, source="test"))
            phase[0] = 2
        elif phase[0] == 2 and loop.faults and loop.faults[-1].startswith("reset refused"):
            seen["after_refusal"] = StateStore(str(path)).load()
            phase[0] = 3
            loop.request_stop()
    try:
        summary = loop.run(duration_s=20, on_tick=on_tick)
    finally:
        rt.close()
    assert phase[0] == 3 and summary["ended"] == "fault"
    assert seen["after_refusal"] is not None and seen["after_refusal"][0] == State.FAULT
    assert any("does not follow" in c for c in seen["after_refusal"][1])
    st = StateStore(str(path)).status()
    assert st.latched and st.running is None and any("does not follow" in c.text for c in st.causes)
    clock2 = SimClock()
    world2 = SimWorld(config, clock2)
    rt2 = _state_build(config, clock2, world2, path, Command(vx=0.3, source="test"))
    try:
        summary2 = rt2.loop.run(duration_s=1.0)
    finally:
        rt2.close()
        world2.close()
    assert summary2["ended"] == "fault"
    assert sum(s.torque_on_count for s in world2.servos.values()) == 0


# -- 5. the watchdog allows the loop's own torque off (SHUTDOWN rows, run()'s finally) -------------------
class _DogOnSimClock:
    """The real ``LoopWatchdog``'s decision (``check``) taken on the simulated clock: its heartbeat is
    each tick's simulated time, and it looks at every frame the host puts on either wire (every step of
    a torque-off round), so a loop thread busy in its own torque off is judged as the thread would be."""

    def __init__(self, config, clock, world, loop):
        from spiderbot_rt.control.watchdog import LoopWatchdog, watchdog_timeout_s
        self.clock = clock
        self.dog = LoopWatchdog(loop, timeout_s=watchdog_timeout_s(config), shutdown_s=config.safety.shutdown_s,
                                exit_fn=lambda code: None)
        self.fired: list[str] = []
        loop.observers.add(self)
        for wire in world.wires.values():
            inner = wire.on_transmit

            def hook(t_ns, inner=inner):
                why = self.dog.check(t_ns / 1e9)
                if why:
                    self.fired.append(why)
                if inner is not None:
                    inner(t_ns)
            wire.on_transmit = hook

    def on_start(self, session):
        pass

    def on_tick(self, record):
        self.dog._last_beat = self.clock.now_ns() / 1e9

    def on_stop(self, summary):
        pass


def _all_silent(world):
    for s in world.servos.values():
        s.inject(no_reply=10**6)


@pytest.mark.timeout(120)
def test_every_servo_silent_in_shutdown_the_watchdog_waits_for_the_loops_torque_off(config, clock, world,
                                                                                   tmp_path, caplog):
    """The reviewer's run: every servo goes silent once the shutdown began; the unresponsive trigger
    ends the shutdown (its FAULT row: torque off, latch, exit), whose verified torque off with every
    servo silent takes far longer than the tick timeout. The watchdog must not fire there; the round
    runs once (the finally does not repeat it); the run ends with exit 6, its final record and summary."""
    from spiderbot_rt.control.loop import Command, exit_code
    from spiderbot_rt.control.safety import State
    rt = _state_build(config, clock, world, tmp_path / "state.json", Command(vx=0.3, source="test"))
    loop = rt.loop
    dog = _DogOnSimClock(config, clock, world, loop)
    rounds = []
    deactivate = rt.robot.deactivate
    rt.robot.deactivate = lambda retries=3: rounds.append((loop.state.value, retries)) or deactivate(retries)

    def on_tick(rec):
        if loop.state == State.SHUTDOWN and not world.servos["FL_coxa"].faults.no_reply:
            _all_silent(world)
    try:
        with caplog.at_level("INFO", logger="spiderbot.loop"):
            summary = loop.run(duration_s=config.safety.standup_s + 1.0, on_tick=on_tick)
    finally:
        rt.close()
    assert dog.fired == []
    assert any("SHUTDOWN" in t[2] and "unresponsive" in t[3] for t in summary["transitions"])
    full = [r for r in rounds if r[1] == config.safety.torque_retries]
    # the start's, then the shutdown's FAULT row: the finally does not run the same round again
    assert [r[0] for r in full] == ["IMU_CALIBRATION", "SHUTDOWN"], rounds
    assert exit_code(summary) == 6 and "final torque off NOT verified" in caplog.text
    assert "run summary: " in caplog.text


@pytest.mark.timeout(120)
def test_an_exception_out_of_the_loop_the_watchdog_waits_for_the_final_torque_off(config, clock, world, tmp_path):
    """run()'s finally after an exception, every servo silent: its verified torque off (in RUNNING
    still) has the latched bound too."""
    from spiderbot_rt.control.loop import Command
    from spiderbot_rt.control.safety import State
    rt = _state_build(config, clock, world, tmp_path / "state.json", Command(vx=0.3, source="test"))
    loop = rt.loop
    dog = _DogOnSimClock(config, clock, world, loop)

    def on_tick(rec):
        if loop.state == State.RUNNING and rec.tick > 200:
            _all_silent(world)
            raise RuntimeError("boom")
    try:
        with pytest.raises(RuntimeError):
            loop.run(duration_s=20, on_tick=on_tick)
    finally:
        rt.close()
    assert dog.fired == []
    assert loop.summary()["torque_off_verified"] is False


def test_the_loops_own_torque_off_has_the_latched_bound_in_any_state():
    import types
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.control.watchdog import LoopWatchdog
    loop = types.SimpleNamespace(robot=types.SimpleNamespace(buses={}), exiting=False, state=State.SHUTDOWN,
                                 torque_off_in_progress=True)
    dog = LoopWatchdog(loop, timeout_s=0.25, shutdown_s=2.0, stop_grace_s=0.5)
    dog._last_beat = 100.0
    assert dog.check(102.0) is None
    assert "limit 2000 ms while turning torque off" in dog.check(102.0 + 1e-6)
    loop.torque_off_in_progress = False
    assert "limit 250 ms)" in dog.check(100.25 + 1e-6)


# -- 4. the root cause is never dropped from the store ------------------------------------------------------
def test_the_root_cause_and_every_class_survive_many_later_causes(tmp_path):
    """A jam (FL_femur), one on RL_femur, then 30 each of battery causes whose texts differ (a pack
    flickering round the cutoff while latched), restarts' unclean-end lines and FL_femur jams: the first
    jam stays first (what the restart line names) and every class and jammed joint stays to be
    re-checked."""
    from spiderbot_rt.control.faults import classify
    from spiderbot_rt.control.persist import MAX_CAUSES, StateStore
    from spiderbot_rt.control.safety import State
    path = str(tmp_path / "state.json")
    store = StateStore(path)
    causes = [JAM, JAM.replace("FL_femur", "RL_femur"), "servo ML_coxa reports overheat"]
    store.save(State.FAULT, causes)
    for k in range(30):   # each a later run's (or the latched trigger's) new cause
        causes.append(f"battery {6.39 - k * 0.001:.3f} V below 6.4 V for 50 ticks")
        store.save(State.FAULT, causes[-1:])
        causes.append(f"the previous run (pid {1000 + k}, started ?) did not shut down cleanly (crash, watchdog, "
                      "kill or power loss)")
        store.save(State.FAULT, causes[-1:])
        causes.append(JAM.replace("0.01", f"{0.02 + k / 1000:.3f}"))   # the same joint again, jammed again
        store.save(State.FAULT, causes[-1:])
    state, texts = StateStore(path).load()
    assert len(texts) <= MAX_CAUSES
    assert texts[0] == JAM
    assert {classify(t).kind for t in texts} == {"jam", "bits", "battery", "other"}
    assert {classify(t).joint for t in texts if classify(t).kind == "jam"} == {"FL_femur", "RL_femur"}
    assert texts[-1] == causes[-1]                     # the newest kept too
    assert f": {JAM}" in StateStore(path).restart_reason()


@pytest.mark.timeout(60)
def test_a_restart_after_many_later_causes_still_rechecks_the_jam(config, clock, world, tmp_path):
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.control.persist import StateStore
    from spiderbot_rt.control.safety import State
    path = tmp_path / "state.json"
    store = StateStore(str(path))
    store.save(State.FAULT, [JAM])
    for k in range(25):   # each a later run's (or the latched trigger's) new cause
        store.save(State.FAULT, [f"battery {6.39 - k * 0.001:.3f} V below 6.4 V for 50 ticks"])
    world.servos["FL_femur"].faults.jammed = True
    rt = _state_build(config, clock, world, path)
    loop = rt.loop
    try:
        loop._begin_session = True
        loop.start()
        loop.run_for(1.0)
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        loop.run_for(0.3)
        assert loop.state == State.FAULT and any("move FL_femur by hand" in f for f in loop.faults)
        assert world.servos["FL_femur"].torque_on_count == 0
    finally:
        rt.close()


# -- 8. the real robot's state is the service's, whoever asks -----------------------------------------------
HARDWARE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "spiderbot_rt", "data",
                        "spiderbot-hardware.yaml")


@pytest.fixture
def service_dir(tmp_path, monkeypatch):
    """The service's StateDirectory (/var/lib/spiderbot) as a directory of the test's, with no
    $SPIDERBOT_STATE_DIR; ``as_operator()`` makes it not writable for this process (the tests run as
    root, which writes through any mode: os.access is what an operator's process would be told)."""
    from spiderbot_rt.control import persist
    d = tmp_path / "var-lib-spiderbot"
    d.mkdir()
    monkeypatch.setattr(persist, "SERVICE_STATE_DIR", str(d))
    monkeypatch.delenv("SPIDERBOT_STATE_DIR", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "home-state"))
    real_access = os.access

    def as_operator():
        monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if str(p).startswith(str(d)) and mode & os.W_OK
                            else real_access(p, mode, **kw))
    return types.SimpleNamespace(path=d, as_operator=as_operator)


def test_an_operator_sees_the_services_latch_and_cannot_clear_or_run_with_another_store(service_dir):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.control.persist import StateStore, StateStoreError, open_store
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.robot.config import load_config
    path = service_dir.path / "state.json"
    old = os.umask(0o027)                                  # the unit's UMask
    try:
        StateStore(str(path)).save(State.FAULT, [JAM])     # the service (User=spiderbot) latched
    finally:
        os.umask(old)
    assert oct(os.stat(path).st_mode & 0o777) == "0o644"   # an operator outside the group reads it
    service_dir.as_operator()
    cfg = load_config(HARDWARE)
    store = open_store(cfg, simulated=False)
    assert store.path == str(path)                          # the same file, not ~/.local/state
    r = CliRunner().invoke(main, ["safety", "latch", "--config", HARDWARE])
    assert r.exit_code == 0 and "latched: FAULT" in r.output and str(path) in r.output, r.output
    r = CliRunner().invoke(main, ["safety", "latch", "--clear", "--config", HARDWARE])
    assert r.exit_code == 2 and "not writable" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert StateStore(str(path)).load()[0] == State.FAULT   # not cleared
    with pytest.raises(StateStoreError, match="not writable"):
        store.begin_session()                               # `run`: refused, torque off, no other store
    assert StateStore(str(path)).load() == (State.FAULT, [JAM])


# -- 9. `safety latch --clear` and a starting daemon are serialized -----------------------------------------
@pytest.mark.timeout(60)
def test_the_start_acts_on_what_its_begin_session_found_and_wrote(config, clock, world, tmp_path):
    """A clear that lands right after the daemon's begin_session (one its marker check let through: here
    the same process, elsewhere another pid namespace): the daemon acts on the latch its begin_session
    found, never on a second read, and the file holds that latch and its marker again."""
    from spiderbot_rt.control.persist import StateStore
    from spiderbot_rt.control.safety import State
    path = tmp_path / "state.json"
    StateStore(str(path)).save(State.FAULT, [JAM])            # an earlier run's latch, no marker
    rt = _state_build(config, clock, world, path)
    loop, store = rt.loop, rt.loop.supervisor.latch
    found = []
    begin = store.begin_session

    def begin_session():
        st = begin()
        found.append(st)
        StateStore(str(path)).clear_all()                     # the operator's clear, just after
        return st
    store.begin_session = begin_session
    try:
        loop._begin_session = True
        loop.start()
        loop.run_for(0.5)
        on_disk = StateStore(str(path)).status()
        assert found[0].latched and loop.state == State.FAULT
        assert on_disk.latched and JAM in [c.text for c in on_disk.causes]
        assert on_disk.running is not None and on_disk.running["pid"] == os.getpid()
        assert world.servos["FL_femur"].torque_on_count == 0
    finally:
        rt.close()


@pytest.mark.realtime
@pytest.mark.timeout(60)
@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv"), reason="needs root and setpriv")
def test_a_lock_file_left_by_root_still_locks_the_service_users_start():
    """Root's `safety latch --clear` on a fresh install makes the lock file (root's, 0644); the service's
    user can only read it, and a read-only descriptor still takes the flock: its begin_session waits for
    root's clear instead of going on unlocked (review 3 finding 3). An unreadable lock file refuses."""
    import fcntl
    import subprocess
    import sys
    import pathlib
    import tempfile
    from spiderbot_rt.control.persist import StateStore
    top = tempfile.mkdtemp()        # not under pytest's tmp_path: its parent is root's 0700
    os.chmod(top, 0o755)
    state = pathlib.Path(top) / "state"
    state.mkdir()
    os.chown(state, 65534, 65534)
    path = state / "state.json"
    StateStore(str(path)).clear_all()                      # root's clear before the service's first start
    lock = state / ".state.json.lock"
    assert lock.stat().st_uid == 0 and lock.stat().st_mode & 0o777 == 0o644
    child = ("import sys; from spiderbot_rt.control.persist import StateStore, StateStoreError\n"
             "try:\n    StateStore(sys.argv[1]).begin_session(); print('started', flush=True)\n"
             "except StateStoreError as e:\n    print('refused:', e, flush=True)")
    nobody = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-c", child,
              str(path)]
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    fd = os.open(lock, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)                          # root's clear, holding the lock right now
    p = subprocess.Popen(nobody, stdout=subprocess.PIPE, text=True, env=env)
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            p.wait(timeout=1.5)                             # the service's start waits for it
    finally:
        os.close(fd)                                        # the clear is done
    out, _ = p.communicate(timeout=30)
    assert out.strip() == "started" and StateStore(str(path)).status().running["pid"] == p.pid
    os.chmod(lock, 0o600)                                   # a lock file the service cannot even read
    out = subprocess.run(nobody, capture_output=True, text=True, env=env, timeout=30).stdout
    assert out.startswith("refused:") and ".state.json.lock cannot be opened to lock the state" in out
    shutil.rmtree(top)


@pytest.mark.realtime
@pytest.mark.timeout(60)
def test_a_clear_never_removes_the_marker_of_a_daemon_that_started_meanwhile(tmp_path):
    """The daemon's begin_session in another process while the operator's clear is between its check
    (no daemon running) and its unlink: once the daemon has started, its marker is on disk (a crash from
    here is an unclean end the next start must see), whichever of the two came first."""
    import subprocess
    import sys
    from spiderbot_rt.control.persist import StateStore, _OsFs
    from spiderbot_rt.control.safety import State
    path = tmp_path / "state.json"
    StateStore(str(path)).save(State.FAULT, [JAM])
    daemon = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from spiderbot_rt.control.persist import StateStore; "
         "sys.stdin.readline(); StateStore(sys.argv[1]).begin_session(); print('started', flush=True); "
         "time.sleep(30)", str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    started = threading.Event()

    class PausingFs(_OsFs):
        @staticmethod
        def unlink(p):
            if p == str(path):
                daemon.stdin.write("go\n")
                daemon.stdin.flush()
                started.wait(3.0)     # the daemon starts in between (unless the lock holds it off)
            os.unlink(p)
    try:
        t = threading.Thread(target=lambda: StateStore(str(path), fs=PausingFs()).clear_all(), daemon=True)
        t.start()
        assert daemon.stdout.readline().strip() == "started"
        started.set()
        t.join(5)
        st = StateStore(str(path)).status()
        assert st.running is not None and st.running["pid"] == daemon.pid and st.marker_alive()
    finally:
        daemon.kill()
        daemon.wait()


# -- 6. exit 6 whenever the final torque off is not verified: the watchdog's and a crash's too -------------
@pytest.mark.timeout(60)
@pytest.mark.parametrize("silent", [False, True], ids=["answering", "all-silent"])
def test_the_watchdog_exits_6_when_its_torque_off_is_not_verified(config, clock, world, tmp_path, silent):
    """The watchdog's take-over on the simulated robot: 5 when its shadow read every servo back off, 6
    when it could not (every servo silent), as the README's table says for every exit path."""
    from spiderbot_rt.control.watchdog import LoopWatchdog
    rt = _state_build(config, clock, world, tmp_path / "state.json")
    exits = []
    dog = LoopWatchdog(rt.loop, timeout_s=0.25, shutdown_s=2.0, exit_fn=exits.append)
    try:
        for s in world.servos.values():
            s.set("torque_enable", 1)
        if silent:
            _all_silent(world)
        dog.fire("a test's firing")
    finally:
        rt.close()
    if silent:
        assert exits == [6] and dog.torque_problems
    else:
        assert exits == [5] and dog.torque_problems == []
        assert all(s.get("torque_enable") == 0 for s in world.servos.values())


@pytest.mark.timeout(120)
def test_an_internal_error_with_torque_off_unverified_exits_6_with_the_internal_error_line(tmp_path, monkeypatch):
    """A bug out of the loop (an exception nobody expected) while every servo is silent: the one
    'internal error' line with its log, the FAULT latched, and exit 6 (a servo may still hold torque),
    not 1."""
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.control import loop as loop_mod
    from conftest import CONFIG
    check = loop_mod.ControlLoop._check

    def buggy(self, t_ns, imu, rs, action):
        if not rs.responded.any():
            raise ZeroDivisionError("a bug")
        return check(self, t_ns, imu, rs, action)
    monkeypatch.setattr(loop_mod.ControlLoop, "_check", buggy)
    joints = [f"{leg}_{part}" for leg in ("FL", "FR", "ML", "MR", "RL", "RR") for part in ("coxa", "femur")]
    args = ["run", "--sim", "--clock", "sim", "--config", CONFIG, "--no-teleop", "--quiet", "--no-log",
            "--vx", "0.3", "--duration", "6"]
    for j in joints:
        args += ["--inject", f"running+0.5s {j} no_reply"]
    r = CliRunner().invoke(main, args, env={"XDG_STATE_HOME": str(tmp_path)})
    assert "internal error: ZeroDivisionError: a bug" in r.stderr, r.output[-2000:]
    assert r.exit_code == 6, r.output[-2000:]


# -- 7. replay sim and the benches have no state of their own to share with the quick start ---------------
@pytest.fixture
def estop_log(config, tmp_path):
    """A run on the simulated clock with an e-stop at tick 200 (its own state file)."""
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command
    from spiderbot_rt.logs.recorder import Recorder
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import SimClock
    clock = SimClock()
    world = SimWorld(config, clock)
    rec = Recorder(config, str(tmp_path / "orig"), clock_ns=clock.now_ns)

    class Operator:
        def latest(self, now):
            tick = rt.loop.tick
            return Command(0.2 if tick > 160 else 0.0, estop=tick == 200, source="op", sequence=tick)
    rt = runtime.build(config, clock=clock, world=world, commands=Operator(), recorder=rec,
                       latch_file=str(tmp_path / "orig-state.json"))
    rec.start(rt)
    try:
        rt.loop.run(duration_s=5.0)
    finally:
        path = rec.close()
        rt.close()
        world.close()
    return path


def _quick_start_store(config):
    from spiderbot_rt.control.persist import open_store
    return open_store(config, simulated=True)   # what `run --sim` with this config uses


@pytest.mark.timeout(120)
def test_replay_sim_and_a_bench_neither_read_nor_write_the_quick_starts_state(config, estop_log):
    from spiderbot_rt.bench.loop import _simulated_io_ms
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.daemon import replay_sim
    import math
    store = _quick_start_store(config)
    store.save(State.FAULT, ["a rehearsal's fault, latched in run --sim"])
    before = open(store.path).read()
    out = replay_sim(config, estop_log)
    assert out["replayed_estops"] == 1
    assert any(t[1] == "RUNNING" and t[2] == "ESTOP" for t in out["transitions"]), out["transitions"]
    assert math.isfinite(_simulated_io_ms(config, 50.0, seconds=0.5))   # it reached RUNNING
    assert open(store.path).read() == before                             # the quick start's, untouched
    os.unlink(store.path)
    out = replay_sim(config, estop_log)                                   # ends latched in ESTOP
    assert out["final_state"] == "ESTOP" and not os.path.exists(store.path)


# -- 10. a reset after "IMU calibration failed" calibrates (torque off) before any torque ------------------
def _latched_by_a_failed_imu_calibration(config, clock, world, tmp_path):
    """A runtime whose start-up gyro calibration failed (I2C errors) and latched FAULT; the IMU has
    recovered since and the robot has a gyro bias of 2, -1, 0.5 deg/s. The caller closes it."""
    import numpy as np
    from spiderbot_rt.control.safety import State
    rt = _state_build(config, clock, world, tmp_path / "state.json")
    world.imu.gyro_bias_dps = np.array([2.0, -1.0, 0.5])
    try:
        world.imu.faults.errno, world.imu.faults.count = 5, 10**9
        rt.loop._begin_session = True
        rt.loop.start()
        assert rt.loop.state == State.FAULT and "IMU calibration failed" in rt.loop.faults[-1]
        world.imu.faults.errno, world.imu.faults.count = 0, 0
        rt.loop.run_for(1.0)
    except BaseException:
        rt.close()
        raise
    return rt


@pytest.mark.timeout(60)
def test_a_reset_after_a_failed_imu_calibration_calibrates_before_torque(config, clock, world, tmp_path):
    """The start-up's gyro calibration failed (I2C errors); the IMU recovers; the robot has a gyro bias
    of 2, -1, 0.5 deg/s. The first reset calibrates with torque off and is refused (its readings are
    from before the calibration); the next one passes and stands up with the bias estimated."""
    import numpy as np
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.control.safety import State
    rt = _latched_by_a_failed_imu_calibration(config, clock, world, tmp_path)
    loop = rt.loop
    try:
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        loop.tick_once()                                           # one reset request
        loop.commands = FixedCommand(Command(source="test"))
        assert loop.state == State.FAULT and "IMU calibrated" in loop.faults[-1]
        assert sum(s.torque_on_count for s in world.servos.values()) == 0
        assert np.allclose(rt.imu.cal.gyro_bias, np.radians([2.0, -1.0, 0.5]), atol=np.radians(0.2))
        loop.run_for(1.0)
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        loop.run_for(0.2)
        assert loop.state in (State.STANDUP, State.STAND)
        assert all(s.get("torque_enable") == 1 for s in world.servos.values())
    finally:
        rt.close()


@pytest.mark.timeout(60)
def test_a_resets_calibration_ends_inside_the_watchdogs_latched_bound_with_a_long_bias_time(
        config, clock, world, tmp_path):
    """imu.bias_seconds 3 (a slow, careful start-up calibration): the reset's calibration on the loop's
    thread is cut to RESET_CALIBRATION_MAX_S, so its tick takes under the watchdog's latched 2 s on the
    loop's clock (review 3 finding 5: a longer one turned a reset into a watchdog kill), and still
    estimates the bias."""
    import dataclasses

    import numpy as np
    from spiderbot_rt.control.loop import Command, FixedCommand
    config = dataclasses.replace(config, imu=dataclasses.replace(config.imu, bias_seconds=3.0))
    rt = _latched_by_a_failed_imu_calibration(config, clock, world, tmp_path)
    loop = rt.loop
    try:
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        t0 = clock.now_ns()
        loop.tick_once()
        took = (clock.now_ns() - t0) / 1e9
        assert 1.4 < took < 1.9, took        # the watchdog fires past 2.0 s without a tick
        assert "IMU calibrated" in loop.faults[-1]
        assert np.allclose(rt.imu.cal.gyro_bias, np.radians([2.0, -1.0, 0.5]), atol=np.radians(0.2))
        assert sum(s.torque_on_count for s in world.servos.values()) == 0
    finally:
        rt.close()

# -- 11. the watchdog's cause is a stall, after a restart too ---------------------------------------------
@pytest.mark.timeout(60)
def test_a_restart_latched_by_the_watchdog_needs_ticks_on_time_before_torque(config, clock, world, tmp_path):
    """Run 1 stands up; the real watchdog fires (its own text, from its own check) and latches. Run 2
    starts latched from the store; one late tick (3 deadlines missed) just before the reset: the
    reset is refused until ticks have been on time for ``reset_settle_ms`` (a stall's re-check), the
    servos' torque stays off; once they have, the reset passes."""
    import time
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.control.watchdog import LoopWatchdog
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import SimClock
    path = tmp_path / "state.json"
    rt = _state_build(config, clock, world, path)
    exits = []
    try:
        rt.loop._begin_session = True
        rt.loop.start()
        rt.loop.run_for(1.0)
        assert rt.loop.state in (State.STANDUP, State.STAND)
        dog = LoopWatchdog(rt.loop, timeout_s=0.25, shutdown_s=2.0, exit_fn=exits.append)
        dog.on_tick(None)
        why = dog.check(time.monotonic() + 1.0)
        assert why and why.startswith("no control tick completed")
        dog.fire(why)
    finally:
        rt.close()
    assert exits == [5] and any(c["text"].startswith("watchdog: ") for c in _saved(path)["causes"])
    clock2 = SimClock()
    world2 = SimWorld(config, clock2)
    rt2 = _state_build(config, clock2, world2, path)
    loop = rt2.loop
    try:
        loop._begin_session = True
        loop.start()
        assert loop.state == State.FAULT
        loop.run_for(1.0)
        original, late = loop.robot.read, [1]

        def late_read(**kw):   # one tick 60 ms late: 3 deadlines at 50 Hz
            if late[0]:
                late[0] = 0
                clock2.advance_ns(60_000_000)
            return original(**kw)
        loop.robot.read = late_read
        loop.tick_once()
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        loop.run_for(0.2)
        assert loop.state == State.FAULT and "ticks on time for less than" in loop.faults[-1]
        assert sum(s.torque_on_count for s in world2.servos.values()) == 0
        loop.run_for(0.6)
        assert loop.state in (State.STANDUP, State.STAND)
        assert all(s.get("torque_enable") == 1 for s in world2.servos.values())
    finally:
        rt2.close()
        world2.close()


# -- 12. a reset's policy smoke inference is the load-time one, nothing stricter ----------------------------
@pytest.mark.timeout(60)
def test_a_policy_accepted_at_load_passes_the_smoke_inference_of_a_reset(config, clock, world, tmp_path):
    """A policy that saturates (actions of 50) only on observations the robot never feeds it: commands
    beyond its trained ranges (+-0.5 here), or gravity pointing up (upside down; the tilt trigger stops
    long before). The load-time smoke check accepts it. After a policy fault (a NaN) and the policy sane
    again, the reset's smoke inference must accept it too (the loop's own uniform(-1, 1) observation,
    gravity (-0.97, 0.63, +0.83) with its seed, refused it at every reset); torque goes on on the
    simulated servos."""
    import numpy as np
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.sim.scenario import apply, parse
    rt = _state_build(config, clock, world, tmp_path / "state.json", Command(vx=0.3, source="test"))
    loop = rt.loop
    policy = loop.policy
    a, b = policy.contract.offsets()["command"]
    g = policy.contract.offsets()["projected_gravity"][0] + 2   # its z
    upper = float(np.max(np.abs(np.r_[policy.contract.command_map.lower, policy.contract.command_map.upper])))
    sane = type(policy).act.__get__(policy)

    def act(obs):   # past the trained command ranges, or upside down: saturated
        out = sane(obs)
        return np.full_like(out, 50.0) if np.max(np.abs(obs[a:b])) > upper + 0.05 or obs[g] > 0 else out
    policy.act = act
    try:
        policy.smoke_check(config)   # the load-time check accepts it
        loop.start()
        loop.run_for(config.safety.standup_s + 0.3)
        assert loop.state == State.RUNNING
        apply(rt, parse(["0.02s policy nan"], config))
        loop.run_for(0.2)
        assert loop.state == State.FAULT and "non-finite" in loop.supervisor.causes[0]
        loop.policy.nan = False   # the scenario's seam around the policy: sane again
        loop.run_for(1.0)
        ons = sum(s.torque_on_count for s in world.servos.values())
        loop.commands = FixedCommand(Command(reset=True, source="test"))
        loop.run_for(0.2)
        assert loop.state in (State.STANDUP, State.STAND, State.RUNNING), loop.faults[-1:]
        assert sum(s.torque_on_count for s in world.servos.values()) == ons + 12
        assert all(s.get("torque_enable") == 1 for s in world.servos.values())
    finally:
        rt.close()


# -- 13. the latched torque-off round is time-based: at most twice a second at any rate -------------------
@pytest.mark.timeout(60)
@pytest.mark.parametrize("rate_hz", [40.0, 100.0])
def test_latched_a_servo_turned_back_on_is_turned_off_twice_a_second_at_any_rate(config, tmp_path, rate_hz):
    """Latched (ESTOP), something turns FL_coxa's torque back on (its register, right after each
    turn-off): the loop turns it off again every 0.5 s of the simulated clock, at 40 Hz and at 100 Hz
    (25 ticks was 0.625 s and 0.25 s), never sooner, as the README says."""
    import dataclasses
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.control.safety import State
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.timebase import SimClock
    config = dataclasses.replace(config, control=dataclasses.replace(config.control, rate_hz=rate_hz))
    clock = SimClock()
    world = SimWorld(config, clock)
    rt = _state_build(config, clock, world, tmp_path / "state.json")
    loop = rt.loop
    servo = world.servos["FL_coxa"]
    offs = []

    def on_tick(record):
        if servo.get("torque_enable") == 0:   # the loop's round turned it off: note when, turn it on again
            offs.append(clock.now_ns())
            servo.set("torque_enable", 1)
    try:
        loop.start()
        loop.run_for(0.5)
        loop.commands = FixedCommand(Command(estop=True, source="test"))
        loop.run_for(0.2)
        assert loop.state == State.ESTOP
        loop.commands = FixedCommand(Command(source="test"))
        servo.set("torque_enable", 1)
        loop.run_for(3.0, on_tick=on_tick)
        assert loop.state == State.ESTOP
    finally:
        rt.close()
        world.close()
    gaps = [(b - a) / 1e9 for a, b in zip(offs, offs[1:])]
    assert len(gaps) >= 4, offs
    period = 1.0 / rate_hz
    assert all(0.5 - 1e-6 <= g < 0.5 + 1.5 * period for g in gaps), gaps   # the first tick past 0.5 s
