"""Pure protocol: framing, checksums, encodings, tables."""

import pytest

from spiderbot_rt.feetech import protocol
from spiderbot_rt.feetech.encoding import (decode_sign_magnitude, encode_register, encode_sign_magnitude)
from spiderbot_rt.feetech.errors import ProtocolError
from spiderbot_rt.feetech.tables import (BAUD_CODES, SC15, SCS, ST3215, STS, decode_error_bits)


def test_documented_ping_and_read_packets():
    assert protocol.ping(1) == bytes.fromhex("FF FF 01 02 01 FB")
    assert protocol.read(1, 0x38, 2) == bytes.fromhex("FF FF 01 04 02 38 02 BE")
    assert protocol.status_packet(1, 0) == bytes.fromhex("FF FF 01 02 00 FC")
    assert protocol.status_packet(1, 0, bytes((0x18, 0x05))) == bytes.fromhex("FF FF 01 04 00 18 05 DD")


def test_sync_packets_layout():
    sw = protocol.sync_write(42, 2, [(1, b"\x00\x08"), (2, b"\x02\x00")])
    assert sw == bytes.fromhex("FF FF FE 0A 83 2A 02 01 00 08 02 02 00") + bytes((sw[-1],))
    assert protocol.checksum(sw[2:-1]) == sw[-1]
    sr = protocol.sync_read(56, 4, [2, 4, 6])
    assert sr[:7] == bytes.fromhex("FF FF FE 07 82 38 04") and sr[7:10] == b"\x02\x04\x06"
    with pytest.raises(ProtocolError):
        protocol.sync_write(42, 2, [(1, b"\x00")])


def test_parser_resyncs_on_garbage_and_skips_bad_checksum():
    good = protocol.status_packet(3, 0, b"\x01\x02")
    bad = bytearray(protocol.status_packet(4, 0, b"\x01\x02"))
    bad[-1] ^= 0xFF
    stream = b"\x00\x13\xff" + bytes(bad) + b"\xff\xff\xff" + good
    r = protocol.parse_frame(stream)
    assert r.frame is None and r.bad_checksum
    r2 = protocol.parse_frame(stream, r.consumed)
    assert r2.frame is not None and r2.frame.servo_id == 3 and r2.frame.params == b"\x01\x02"


def test_parser_waits_for_incomplete_frame():
    pkt = protocol.status_packet(1, 0, b"\x10\x20")
    r = protocol.parse_frame(pkt[:5])
    assert r.frame is None and not r.bad_checksum and r.consumed == 0


@pytest.mark.parametrize("value,bit,raw", [(5, 15, 5), (-5, 15, 0x8005), (-2047, 11, 0x0FFF),
                                           (-1, 10, 0x401), (1000, 10, 1000)])
def test_sign_magnitude(value, bit, raw):
    assert encode_sign_magnitude(value, bit) == raw
    assert decode_sign_magnitude(raw, bit) == value


def test_sign_magnitude_overflow_is_an_error():
    with pytest.raises(ProtocolError):
        encode_sign_magnitude(2048, 11)  # the LeRobot "Magnitude 2114 exceeds 2047" case


def test_byte_order_per_family():
    goal_sts = STS.register("goal_position")
    goal_scs = SCS.register("goal_position")
    assert encode_register(goal_sts, STS.big_endian, 513) == b"\x01\x02"
    assert encode_register(goal_scs, SCS.big_endian, 513) == b"\x02\x01"  # rustypot observed 02 01
    assert encode_register(goal_sts, STS.big_endian, -5) == b"\x05\x80"   # 0x8005 little-endian


def test_tables_match_the_notes():
    assert STS.register("homing_offset").address == 31 and STS.register("homing_offset").sign_bit == 11
    assert STS.register("lock").address == 55 and SCS.register("lock").address == 48
    assert SCS.register("protective_torque").address == 37
    assert "homing_offset" not in SCS.table and "operating_mode" not in SCS.table
    assert STS.register("present_load").sign_bit == 10
    assert not SCS.supports_sync_read and STS.supports_sync_read
    assert ST3215.model_number == 777 and SC15.model_number == 1295
    assert BAUD_CODES[5] == 76_800 and BAUD_CODES[7] == 38_400  # Feetech's table, not LeRobot's


def test_error_bits_decode():
    assert decode_error_bits(0x25) == ["voltage", "overheat", "overload"]
    assert decode_error_bits(0x40) == ["reserved(0x40)"]


def test_parser_never_raises_and_always_progresses_on_garbage():
    import random
    rng = random.Random(5)
    frames = 0
    for _ in range(3000):
        buf = bytes(rng.choice([0xFF, 0xFE, 0x00, rng.randrange(256)]) for _ in range(rng.randrange(0, 40)))
        if rng.random() < 0.3:
            buf += protocol.status_packet(rng.randrange(0, 253), 0, bytes(rng.randrange(256) for _ in range(4)))
        pos = 0
        while pos < len(buf):
            r = protocol.parse_frame(buf, pos)
            if r.frame is None and not r.bad_checksum:
                break
            assert r.consumed > 0
            pos += r.consumed
            frames += r.frame is not None
    assert frames > 500  # the embedded valid packets are found


def test_bus_survives_random_line_noise(clock):
    import random
    from spiderbot_rt.feetech.bus import FeetechBus
    from spiderbot_rt.feetech.errors import ServoTimeout
    from spiderbot_rt.sim.port import register_bus, unregister_bus
    from spiderbot_rt.sim.servo import SimServo
    from spiderbot_rt.sim.wire import SimWire
    wire = SimWire([SimServo(ST3215, 2), SimServo(SC15, 3)])
    register_bus("noisy", wire, clock)
    bus = FeetechBus.open("sim://noisy", servos={2: ST3215, 3: SC15})
    rng = random.Random(9)
    ok = 0
    try:
        for _ in range(300):
            wire.faults.noise_bytes = rng.randrange(0, 12)
            wire.servo(2).inject(corrupt=rng.random() < 0.2)
            try:
                g = bus.read_group(["present_position"])
                ok += len(g.values)
                for sid, v in g.values.items():
                    assert v["present_position"] == (2048 if sid == 2 else 512)  # never a wrong value
            except ServoTimeout:
                pass
    finally:
        unregister_bus("noisy")
    assert ok > 400
