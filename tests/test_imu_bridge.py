"""The UNO Q bridge transport against a stand-in for arduino-router + the MCU sketch: a unix-socket
server speaking the same MessagePack-RPC stream, backed by the register-level simulated MPU-6050."""

import errno
import os
import socket
import threading

import numpy as np
import pytest

from spiderbot_rt.imu.msgpack_rpc import NeedMore, pack, unpack_one
from spiderbot_rt.imu.mpu6050 import MPU6050
from spiderbot_rt.imu.transports import BridgeI2C


class StandInRouter:
    """Serves mpu_read(addr, reg, n) -> bin and mpu_write(addr, reg, bin) -> true, like the sketch."""

    def __init__(self, path, device):
        self.path, self.device = path, device
        self.fail_next = 0
        self.srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.srv.bind(path)
        self.srv.listen(1)
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        conn, _ = self.srv.accept()
        buf = bytearray()
        with conn:
            while True:
                data = conn.recv(4096)
                if not data:
                    return
                buf += data
                while True:
                    try:
                        msg, used = unpack_one(buf)
                    except NeedMore:
                        break
                    del buf[:used]
                    _, msgid, method, params = msg
                    conn.sendall(pack([2, "heartbeat", []]))  # notifications interleave on the stream
                    if self.fail_next:
                        self.fail_next -= 1
                        conn.sendall(pack([1, msgid, [errno.EIO, "Wire error 4"], None]))
                        continue
                    addr, reg = params[0], params[1]
                    try:
                        if method == "mpu_read":
                            result = bytes(self.device.read_i2c_block_data(addr, reg, params[2]) if params[2] <= 32
                                           else _big_read(self.device, addr, reg, params[2]))
                        else:
                            for i, b in enumerate(params[2]):
                                self.device.write_byte_data(addr, reg + i, b)
                            result = True
                        conn.sendall(pack([1, msgid, None, result]))
                    except OSError as e:
                        conn.sendall(pack([1, msgid, [e.errno, e.strerror], None]))

    def close(self):
        self.srv.close()


def _big_read(dev, addr, reg, n):
    from smbus2 import i2c_msg
    w, r = i2c_msg.write(addr, [reg]), i2c_msg.read(addr, n)
    dev.i2c_rdwr(w, r)
    return bytes(r)


@pytest.fixture
def bridge(world, tmp_path):
    path = os.path.join(str(tmp_path), "router.sock")
    router = StandInRouter(path, world.imu)
    client = BridgeI2C(path, timeout_s=2.0)
    yield router, client
    client.close()
    router.close()


def test_msgpack_round_trip():
    for obj in [None, True, 0, -1, 127, 128, 65535, -40000, 2**40, 1.5, "mpu_read", b"\x00\xff" * 200,
                [1, [2, 3]], {"a": 1}, list(range(20))]:
        assert unpack_one(pack(obj))[0] == obj


def test_driver_runs_unchanged_over_the_bridge(world, config, clock, bridge):
    _, client = bridge
    dev = MPU6050(client, config.imu, clock)
    dev.start()
    assert dev.part == "MPU-6050"
    for _ in range(50):
        clock.advance_ns(20_000_000)
        r = dev.read()
    assert r.healthy and r.samples == 4
    assert np.allclose(r.projected_gravity, [0, 0, -1], atol=0.02)


def test_bridge_errors_become_oserror_with_errno(world, config, clock, bridge):
    router, client = bridge
    dev = MPU6050(client, config.imu, clock)
    dev.start()
    router.fail_next = 1
    clock.advance_ns(20_000_000)
    r = dev.read()
    assert not r.healthy and "EIO" in r.reason
    clock.advance_ns(20_000_000)
    assert dev.read().healthy


def test_absent_router_is_a_clear_error(tmp_path):
    client = BridgeI2C(str(tmp_path / "nothing.sock"))
    with pytest.raises(OSError, match="arduino-router at"):
        client.read_byte_data(0x68, 0x75)
