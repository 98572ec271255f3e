"""One bus driver for every kind of port (#22 item 1): the same exchanges through a ``sim://`` port (the
driver waits on the simulated clock for the modelled replies) and through ``sim-bus`` ptys (the driver
polls real file descriptors on the wall clock) put the same bytes on the wire and give the same results;
``run --sim`` spends its bus time in that driver."""

import pytest

from spiderbot_rt.feetech import protocol
from spiderbot_rt.feetech.bus import (BroadcastPing, FeetechBus, Listen, Ping, Read, ReadGroup, ReadRaw, Send,
                                      SyncWrite, Transfer, Write, WriteRaw, drive)
from spiderbot_rt.robot.hardware import HEALTH_SCS, POSITION_SPEED
from spiderbot_rt.sim.port import register_bus, unregister_bus
from spiderbot_rt.sim.pty_server import PtyBus
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import RealClock, SimClock

ALLOWANCE_S = 0.05   # wide: a loaded machine's late pty reply must not turn into a retry (extra bytes)


def _script(config):
    """Scripted exchanges per bus: every kind of operation, a retried corrupt reply, a silent servo."""
    script = {}
    for bus in config.buses:
        joints = config.joints_on(bus)
        scs = [j.id for j in joints if j.model.family.name == "scs"]
        sts = [j.id for j in joints if j.model.family.name == "sts"]
        script[bus] = [
            [Ping(i) for i in (scs[0], sts[0])],
            [ReadGroup(POSITION_SPEED, extra={scs[0]: HEALTH_SCS})],
            [ReadRaw(sts[0], 3, 2), Read(scs[1], "model_number")],
            [SyncWrite("goal_speed", {j.id: 100 + j.id for j in joints})],
            [ReadGroup(["goal_speed"])],
            [Write(sts[1], "max_temperature", 66), Read(sts[1], "max_temperature")],
            [WriteRaw(scs[0], 0x28, b"\x00"), Transfer(protocol.sync_read(56, 2, sts), {i: 2 for i in sts})],
            ["corrupt", ReadGroup(POSITION_SPEED)],       # one SYNC_READ reply corrupted: retried
            [BroadcastPing(0.02)],
            ["silent", ReadGroup(POSITION_SPEED)],        # one SCS servo silent: three timeouts
            [Send(protocol.action()), Ping(scs[0])],
        ]
    return script


def _run(config, world, buses):
    """Drive the script on both buses at once (one ``drive`` per step); every packet each wire
    received, every result, and the buses' counters."""
    wires = {}
    for name, wire in world.wires.items():
        seen = wires[name] = []
        transmit = wire.transmit

        def logged(data, t_ns, baud, seen=seen, transmit=transmit):
            seen.append(bytes(data))
            return transmit(data, t_ns, baud)
        wire.transmit = logged
    script = _script(config)
    results = []
    names = list(buses)
    for k in range(len(script[names[0]])):
        steps = [script[n][k] for n in names]
        depth = max(len(s) for s in steps)
        for d in range(depth):
            todo = []
            for n, s in zip(names, steps):
                x = s[d] if d < len(s) else None
                joints = config.joints_on(n)
                if x == "corrupt":
                    world.servos[[j for j in joints if j.model.family.name == "sts"][0].name].faults.corrupt_reply = 1
                elif x == "silent":
                    world.servos[joints[0].name].faults.no_reply = 3
                elif x is not None:
                    todo.append((buses[n], x))
            if todo:
                results.append(drive([b for b, _ in todo], [x for _, x in todo], return_bus_errors=True))
    counters = {n: (b.bus_stats.bytes_sent, b.bus_stats.bytes_received, b.bus_stats.garbage_bytes,
                    b.bus_stats.echoes, b.bus_stats.waits, {i: s.as_dict() for i, s in b.stats.items()})
                for n, b in buses.items()}
    return wires, [[_plain(r) for r in rs] for rs in results], counters


def _plain(r):
    if hasattr(r, "values") and hasattr(r, "missing"):
        return ("GroupRead", r.values, r.error_bits, r.missing)
    if isinstance(r, tuple) and len(r) == 2 and isinstance(r[0], dict):   # Transfer: frames, corrupt
        return ({i: f.raw for i, f in r[0].items()}, sorted(r[1]))
    if isinstance(r, Exception):
        return (type(r).__name__, str(r))
    return r


def _servos(config, bus):
    return {j.id: j.model for j in config.joints_on(bus)}


@pytest.mark.realtime
def test_the_same_exchanges_put_the_same_bytes_on_the_wire_and_give_the_same_results_on_sim_and_pty_ports(config):
    # sim:// on the simulated clock: the driver waits on the clock for each modelled reply
    clock = SimClock()
    sim_world = SimWorld(config, clock, register=False)
    for name, wire in sim_world.wires.items():
        register_bus(f"parity-{name}", wire, clock)
    sim_buses = {n: FeetechBus.open(f"sim://parity-{n}", config.buses[n].baud, _servos(config, n), name=n,
                                    reply_allowance_s=ALLOWANCE_S) for n in config.buses}
    # the same firmware behind sim-bus ptys, in real time: the driver polls the file descriptors
    pty_world = SimWorld(config, RealClock(), register=False)
    servers = {n: PtyBus(n, w, config.buses[n].baud, pty_world.clock).start() for n, w in pty_world.wires.items()}
    pty_buses = {n: FeetechBus.open(s.path, config.buses[n].baud, _servos(config, n), name=n,
                                    reply_allowance_s=ALLOWANCE_S) for n, s in servers.items()}
    try:
        assert {b.line.kind for b in sim_buses.values()} == {"modelled"}
        assert {b.line.kind for b in pty_buses.values()} == {"fd"}
        sim = _run(config, sim_world, sim_buses)
        pty = _run(config, pty_world, pty_buses)
    finally:
        for b in [*sim_buses.values(), *pty_buses.values()]:
            b.close()
        for s in servers.values():
            s.stop()
        for name in config.buses:
            unregister_bus(f"parity-{name}")
    sim_wires, sim_results, sim_counters = sim
    pty_wires, pty_results, pty_counters = pty
    for name in config.buses:
        # byte for byte (the pty server may read two back-to-back packets in one go: the stream is compared)
        assert b"".join(sim_wires[name]) == b"".join(pty_wires[name]), name
        assert len(sim_wires[name]) > 30
    assert sim_results == pty_results
    assert sim_counters == pty_counters
    # and the script did what it says: a retry after the corrupt reply, three timeouts of the silent one
    left = sim_counters["left"][5]
    first = config.joints_on("left")[0].id
    assert left[first]["timeouts"] == 3
    assert sum(s["checksum_errors"] for s in left.values()) == 1
    assert sorted(sim_results[-4][0]) == sorted(j.id for j in config.joints_on("left")
                                               if j.model.family.name == "sts")   # the broadcast PING


def test_the_driver_waits_on_the_simulated_clock_exactly_the_modelled_time(config, clock, world, robot):
    """A READ on a sim:// port costs the modelled round trip, no more: USB both ways, the request and
    reply on the wire, the servo's turnaround."""
    bus = robot.buses["left"]
    sid = config.joints_on("left")[0].id
    t = world.wires["left"].timing
    t0 = clock.now_ns()
    bus.run(ReadRaw(sid, 56, 2))
    expected = 2 * t.usb_latency_us * 1000 + (8 + 8) * 10_000 + t.turnaround_us * 1000
    assert clock.now_ns() - t0 == expected


def test_both_buses_overlap_in_time_on_the_simulated_clock(config, clock, world, robot):
    """Driven together, a tick's read costs the slower bus, not the sum."""
    alone = {}
    for name, bus in robot.buses.items():
        t0 = clock.now_ns()
        bus.run(ReadGroup(POSITION_SPEED))
        alone[name] = clock.now_ns() - t0
    t0 = clock.now_ns()
    robot.read()
    together = clock.now_ns() - t0
    assert max(alone.values()) <= together < 0.7 * sum(alone.values())


def test_an_error_in_meanwhile_comes_after_every_exchange_has_ended(config, clock, world, robot):
    """The IMU read raising while the servos answer: the buses' exchanges still finish (nothing is left
    on the lines, nothing stale), and the error is raised after them. On the simulated clock, so a
    loaded machine cannot turn a late reply into a timeout here."""
    def broken():
        raise ZeroDivisionError("imu")
    with pytest.raises(ZeroDivisionError):
        robot.read(meanwhile=broken)
    assert not any(b.stale for b in robot.buses.values())
    before = {n: (b.bus_stats.garbage_bytes, sum(s.timeouts for s in b.stats.values())) for n, b in robot.buses.items()}
    assert robot.read().responded.all()
    assert before == {n: (b.bus_stats.garbage_bytes, sum(s.timeouts for s in b.stats.values()))
                      for n, b in robot.buses.items()}


def test_any_other_pyserial_port_is_driven_too():
    """``loop://`` (pyserial's loopback: the host hears itself): the driver's generic line. A PING is
    heard as its own echo, skipped, and times out; a Listen gets bytes written there."""
    bus = FeetechBus.open("loop://", 1_000_000, reply_allowance_s=0.002)
    try:
        assert bus.line.kind == "port"
        assert bus.run(Ping(1)) is None
        assert bus.bus_stats.echoes == 1 and bus.stats[1].timeouts == 1
        bus.port.write(b"\x01\x02\x03")
        assert bus.run(Listen(3, 0.01)) == b"\x01\x02\x03"
    finally:
        bus.close()


def test_drive_refuses_two_exchanges_on_one_bus_and_mixed_kinds(config, robot):
    left = robot.buses["left"]
    with pytest.raises(ValueError):
        drive([left, left], [Ping(1), Ping(2)])
    other = FeetechBus.open("loop://", 1_000_000)
    try:
        with pytest.raises(ValueError):
            drive([left, other], [Ping(1), Ping(2)])
    finally:
        other.close()


def test_run_sim_spends_its_bus_time_in_the_public_driver(config, clock, world):
    """The daemon on sim:// ports: every byte the simulated wires received was sent by ``drive`` (the
    driver's own count equals the wire's), each tick drives both buses twice (the read, the write),
    and the tick's bus_read phase is time spent inside the driver."""
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command, FixedCommand
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3, source="t")))
    try:
        loop, robot = rt.loop, rt.robot
        loop.start()
        loop.run_for(config.safety.standup_s + 1.0)
        drives = {n: b.bus_stats.drives for n, b in robot.buses.items()}
        driven = {n: b.bus_stats.drive_ns for n, b in robot.buses.items()}
        records = []
        loop.run_for(1.0, records.append)
        assert records and all(r.state == "RUNNING" for r in records)
        for name, bus in robot.buses.items():
            assert world.wires[name].bytes_from_host == bus.bus_stats.bytes_sent
            assert world.wires[name].bytes_to_host >= bus.bus_stats.bytes_received > 0
            assert bus.bus_stats.drives - drives[name] == 2 * len(records)
            bus_read = sum(r.phases_ns["bus_read"] for r in records[1:])   # phases_ns: the tick before
            in_driver = bus.bus_stats.drive_ns - driven[name]
            assert 0 < bus_read <= in_driver
    finally:
        rt.close()
