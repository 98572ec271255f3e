"""Both buses driven from one thread with one poll (``feetech.bus.drive``), the way the daemon reads
its servos: real file descriptors (the emulated firmware on two ptys, served in threads here),
replies interleaved, faults on one bus while the other carries on, a port that dies mid-run."""

import dataclasses
import threading

import pytest

from spiderbot_rt.feetech.bus import ReadGroup, drive
from spiderbot_rt.feetech.errors import BusError
from spiderbot_rt.robot.hardware import POSITION_SPEED, Robot
from spiderbot_rt.sim.pty_server import PtyBus
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import RealClock

pytestmark = pytest.mark.realtime   # ptys served by threads, on the real clock


@pytest.fixture
def two(config):
    """The simulated servos of both buses on ptys, and a Robot on those ptys (not ``sim://``)."""
    world = SimWorld(config, RealClock(), register=False)
    seen = []   # (bus, first byte's arrival order) of every request the emulated wires receive
    servers = {}
    for name, wire in world.wires.items():
        transmit = wire.transmit

        def logged(data, t_ns, baud, name=name, transmit=transmit):
            seen.append(name)
            return transmit(data, t_ns, baud)
        wire.transmit = logged
        servers[name] = PtyBus(name, wire, config.buses[name].baud, world.clock).start()
    cfg = config.with_ports({n: s.path for n, s in servers.items()})
    # a loaded machine (two CPU hogs) starves the pty server threads past the shipped 3 ms reply allowance
    # (a servo missed configure's read); 25 ms tolerates that and changes no count these tests assert (the
    # allowance itself: tests/test_one_driver.py on the simulated clock)
    cfg = dataclasses.replace(cfg, buses={n: dataclasses.replace(b, reply_allowance_ms=25.0)
                                          for n, b in cfg.buses.items()})
    robot = Robot(cfg, RealClock())
    robot.configure()
    yield world, servers, robot, seen
    robot.close()
    for s in servers.values():
        s.stop()


def test_robot_reads_both_buses_on_one_thread_with_requests_interleaved(two, config):
    world, _, robot, seen = two
    assert all(b.line.kind == "fd" for b in robot.buses.values())
    for j in config.joints.values():
        world.servos[j.name].actual = j.zero + 41
    threads = {t.name for t in threading.enumerate()}
    seen.clear()
    state = robot.read()
    assert state.responded.all() and not state.bus_errors
    assert (state.counts == [j.zero + 41 for j in config.joints.values()]).all()
    # no worker thread was started for the buses
    assert {t.name for t in threading.enumerate()} == threads
    # each bus starts its first exchange before either has finished: the right bus's first request
    # reaches its wire before the left bus's last one (sequential reads would put all left ones first)
    first_right = seen.index("right")
    last_left = len(seen) - 1 - seen[::-1].index("left")
    assert first_right < last_left, seen
    assert seen.count("left") == seen.count("right") == 4   # 3 SC15 READs + 1 STS SYNC_READ per bus


def test_a_silent_servo_on_one_bus_costs_that_bus_only(two, config):
    world, _, robot, _ = two
    world.servos["FL_coxa"].faults.no_reply = -1
    state = robot.read()
    i = robot.index["FL_coxa"]
    assert not state.responded[i]
    assert state.responded.sum() == len(config.joints) - 1
    left = robot.buses["left"]
    assert left.stats[config.joints["FL_coxa"].id].timeouts == left.retries + 1
    world.servos["FL_coxa"].faults.no_reply = 0
    assert robot.read().responded.all()


def test_a_corrupted_reply_is_retried_and_counted(two, config):
    world, _, robot, _ = two
    j = config.joints["MR_femur"]   # an ST3215 on the right bus: its reply is in the SYNC_READ
    world.servos["MR_femur"].faults.corrupt_reply = 1
    world.servos["MR_femur"].actual = j.zero - 77
    state = robot.read()
    assert state.responded.all()
    assert state.counts[robot.index["MR_femur"]] == j.zero - 77
    stats = robot.buses["right"].stats[j.id]
    assert stats.checksum_errors == 1 and stats.retries == 1


def test_a_port_that_dies_is_named_and_the_other_bus_still_reads(two, config):
    world, servers, robot, _ = two
    assert robot.read().responded.all()
    servers["right"].stop()   # the adapter's other end is gone: reads and writes fail
    state = robot.read()
    right = [robot.index[j.name] for j in config.joints_on("right")]
    left = [robot.index[j.name] for j in config.joints_on("left")]
    assert not state.responded[right].any() and state.responded[left].all()
    assert "right" in state.bus_errors and "left" not in state.bus_errors


def test_meanwhile_runs_once_while_the_servos_answer_and_its_error_comes_after_the_buses(two):
    _, _, robot, _ = two

    def late():
        return {n: (sum(s.timeouts for s in b.stats.values()), b.bus_stats.garbage_bytes)
                for n, b in robot.buses.items()}
    start = late()   # configure's reads (boot wait, round-trip measurement) are not this test's
    calls = []
    robot.read(meanwhile=lambda: calls.append(1))
    assert calls == [1]

    def broken():
        raise ZeroDivisionError("imu")
    with pytest.raises(ZeroDivisionError):
        robot.read(meanwhile=broken)
    # every exchange was finished: nothing is owed on the line, the next read is whole and on time. (A
    # loaded machine can starve the pty server past a reply's allowance: that is a real timeout, whose
    # late bytes are rightly drained as garbage later, so no new garbage is required only on a bus where
    # nothing timed out. tests/test_one_driver.py checks the same on the simulated clock, where load
    # cannot interfere.)
    state = robot.read()
    assert state.responded.all()
    for name, (timeouts, garbage) in late().items():
        if timeouts == start[name][0]:
            assert garbage == start[name][1], name


def test_drive_throws_a_failed_read_into_its_exchange(two, config):
    _, servers, robot, _ = two
    left, right = robot.buses["left"], robot.buses["right"]
    caught = []

    class Guarded(ReadGroup):
        """A caller's own exchange, composed from a public one."""
        __slots__ = ()

        def steps(self, bus):
            try:
                return (yield from super().steps(bus))
            except BusError as e:
                caught.append(str(e))
                return None
    timeouts = sum(s.timeouts for s in left.stats.values())
    # the left adapter goes away after the first requests went out, while its reply is awaited
    results = drive([left, right], [Guarded(POSITION_SPEED), Guarded(POSITION_SPEED)],
                    meanwhile=servers["left"].stop)
    assert results[0] is None and caught and "left" in caught[0]
    # a dead port is a port error at once, not servo timeouts and retries until the write fails too
    assert sum(s.timeouts for s in left.stats.values()) == timeouts
    assert not results[1].missing and len(results[1].values) == len(config.joints_on("right"))


def test_an_interrupt_while_replies_are_on_their_way_cannot_misread_the_next_exchange(two, config,
                                                                                       monkeypatch):
    """Something escapes the poll (a Ctrl-C, a signal handler's exit) after the requests went out: the
    replies still arrive, and the next read must drain them, not take them for its own."""
    import select
    import time
    from spiderbot_rt.feetech import bus as feetech_bus
    world, _, robot, _ = two
    left, right = robot.buses["left"], robot.buses["right"]

    class InterruptedPoll:
        def __init__(self):
            self.p = select.poll()

        def register(self, *a):
            self.p.register(*a)

        def unregister(self, *a):
            self.p.unregister(*a)

        def poll(self, *a):
            time.sleep(0.01)           # both buses' first replies have arrived by now
            raise KeyboardInterrupt

    class Select:
        poll = InterruptedPoll
        POLLIN = select.POLLIN
    monkeypatch.setattr(feetech_bus, "select", Select)
    with pytest.raises(KeyboardInterrupt):
        drive([left, right], [ReadGroup(POSITION_SPEED), ReadGroup(POSITION_SPEED)])
    monkeypatch.undo()
    assert left.stale and right.stale
    for j in config.joints.values():
        world.servos[j.name].actual = j.zero + 123
    state = robot.read()
    assert state.responded.all()
    assert (state.counts == [j.zero + 123 for j in config.joints.values()]).all()


def test_one_job_per_bus(two):
    _, _, robot, _ = two
    left = robot.buses["left"]
    with pytest.raises(ValueError):
        drive([left, left], [ReadGroup(POSITION_SPEED), ReadGroup(POSITION_SPEED)])
