"""The bus's file-descriptor path (a USB adapter or a pty): os.read/os.write and one poll object, no
termios change per timeout, late replies drained. Driven against the emulated firmware on a real pty."""

import pytest

from spiderbot_rt.feetech import protocol
from spiderbot_rt.feetech.bus import FeetechBus, Listen
from spiderbot_rt.robot.hardware import POSITION_SPEED
from spiderbot_rt.sim.pty_server import PtyBus
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import RealClock

pytestmark = pytest.mark.realtime   # a pty served by a thread, on the real clock


@pytest.fixture
def left(config):
    world = SimWorld(config, RealClock(), register=False)
    server = PtyBus("left", world.wires["left"], 1_000_000, world.clock).start()
    servos = {j.id: j.model for j in config.joints_on("left")}
    bus = FeetechBus.open(server.path, 1_000_000, servos, name="left")
    yield world, server, bus
    bus.close()
    server.stop()


def test_fd_path_reads_both_families_and_never_touches_the_port_timeout(left, config):
    world, _, bus = left
    assert bus.line.kind == "fd"
    for j in config.joints_on("left"):
        world.servos[j.name].actual = j.zero + 37
    for _ in range(3):
        got = bus.read_group(POSITION_SPEED, extra={1: ("present_voltage",)})
        assert not got.missing
        assert {sid: v["present_position"] for sid, v in got.values.items()} == \
            {j.id: j.zero + 37 for j in config.joints_on("left")}
        assert got.values[1]["present_voltage"] == world.servos["FL_coxa"].get("present_voltage")
    assert bus.port.timeout == 0.01  # as opened: no termios reconfiguration per exchange


def test_struct_decoder_agrees_with_the_register_codec(left):
    import random
    from spiderbot_rt.feetech.encoding import decode_register
    from spiderbot_rt.feetech.tables import MODELS_BY_NUMBER
    _, _, bus = left
    rng = random.Random(1)
    names = ("present_position", "present_speed", "present_load", "present_voltage", "present_temperature")
    for model in {m.model_number: m for m in MODELS_BY_NUMBER.values()}.values():
        fam = model.family
        regs = [fam.register(n) for n in names]
        start = min(r.address for r in regs)
        length = max(r.address + r.size for r in regs) - start
        decode = bus._decoder(regs, fam.big_endian, start, length)
        for _ in range(200):
            data = bytes(rng.randrange(256) for _ in range(length))
            assert decode(data) == {r.name: decode_register(r, fam.big_endian,
                                                            data[r.address - start:r.address - start + r.size])
                                    for r in regs}


def test_late_reply_after_a_timeout_is_drained_not_misread(left):
    _, server, bus = left
    bus.servos[40] = bus.servos[1]  # configured, but nothing answers as 40
    got = bus.read_group(POSITION_SPEED, [40])
    assert got.missing == [40] and bus.stats[40].timeouts == bus.retries + 1
    # a reply that arrives late, after the timeout: it must not be taken for the next answer
    import os
    os.write(server.master, protocol.status_packet(1, 0, bytes(4)))
    import time
    time.sleep(0.01)
    before = bus.bus_stats.garbage_bytes
    got = bus.read_group(POSITION_SPEED, [1])
    assert not got.missing and got.values[1]["present_position"] != 0
    assert bus.bus_stats.garbage_bytes > before


def test_the_pty_hop_is_taken_out_of_the_modelled_usb_latency_never_more(left):
    """The pty stands in for the USB hop the model charges: replies go out earlier by the measured
    hop per direction, by at most one modelled USB latency in all."""
    world, server, bus = left
    assert server.hop_ns > 0   # measured at start
    usb_ns = int(world.wires["left"].timing.usb_latency_us * 1000)
    server.hop_ns = 50_000
    assert server._compensation_ns() == 100_000
    server.hop_ns = 10 * usb_ns   # a loaded start measures slow hops: at most one modelled USB latency
    assert server._compensation_ns() == usb_ns
    assert not bus.read_group(POSITION_SPEED).missing


def test_bytes_already_there_when_the_deadline_passes_still_count(left):
    """A reply that is in the port's buffer when the wait's deadline has passed (the thread was late to
    look) is the reply, not a timeout."""
    import os
    import time
    _, server, bus = left
    reply = protocol.status_packet(1, 0, bytes(4))
    os.write(server.master, reply)
    time.sleep(0.01)
    assert bus.run(Listen(len(reply), 0.0)) == reply
