"""Register-access transports for the MPU-6050 driver, all shaped like ``smbus2.SMBus``:

* ``open_smbus(n)``: a Linux ``/dev/i2c-N`` through smbus2 (a USB-I2C adapter on the UNO Q).
* ``BridgeI2C``: the UNO Q's STM32 reads the sensor on its own I2C and serves ``mpu_read`` /
  ``mpu_write`` over the Bridge (MessagePack-RPC through arduino-router's unix socket). The sketch is
  in firmware_notes/uno-q-imu-bridge.md.
* the simulator (``spiderbot_rt.sim.mpu6050.SimMPU6050``), chosen by the CLI and tests only.
"""

from __future__ import annotations

import errno
import itertools
import os
import socket

from .msgpack_rpc import NeedMore, pack, unpack_one


def open_smbus(bus_number: int):
    from smbus2 import SMBus
    path = f"/dev/i2c-{bus_number}"
    if not os.path.exists(path):
        raise OSError(errno.ENOENT, f"{path} does not exist (on the UNO Q the header I2C belongs to the "
                                    "MCU: use imu.transport: bridge, or a USB-I2C adapter)", path)
    return SMBus(bus_number)


class BridgeI2C:
    """smbus2-shaped register access through the UNO Q MCU. Errors come back as OSError with the
    errno the MCU reports (its Wire endTransmission code mapped to ENXIO/EIO/ETIMEDOUT)."""

    def __init__(self, socket_path: str = "/var/run/arduino-router.sock", timeout_s: float = 0.05):
        self.path = socket_path
        self.timeout_s = timeout_s
        self._ids = itertools.count(1)
        self._buf = bytearray()
        self._sock: socket.socket | None = None

    def _connect(self) -> socket.socket:
        if self._sock is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(self.timeout_s)
            try:
                s.connect(self.path)
            except OSError as e:
                s.close()
                raise OSError(e.errno or errno.ECONNREFUSED, f"arduino-router at {self.path}: {e.strerror}")
            self._sock = s
        return self._sock

    def call(self, method: str, *params):
        sock = self._connect()
        msgid = next(self._ids) & 0xFFFFFFFF
        try:
            sock.sendall(pack([0, msgid, method, list(params)]))
            while True:
                try:
                    msg, used = unpack_one(self._buf)
                except NeedMore:
                    chunk = sock.recv(4096)
                    if not chunk:
                        raise OSError(errno.ECONNRESET, "arduino-router closed the connection")
                    self._buf += chunk
                    continue
                del self._buf[:used]
                if isinstance(msg, list) and len(msg) == 4 and msg[0] == 1 and msg[1] == msgid:
                    _, _, err, result = msg
                    if err:
                        code = err[0] if isinstance(err, list) and err and isinstance(err[0], int) else errno.EIO
                        raise OSError(code, f"MCU bridge {method}: {err}")
                    return result
                # notifications and stale responses are skipped
        except socket.timeout:
            self.close()
            raise OSError(errno.ETIMEDOUT, f"MCU bridge {method}: no response in {self.timeout_s * 1e3:.0f} ms")

    def read_byte_data(self, addr: int, reg: int) -> int:
        return bytes(self.call("mpu_read", addr, reg, 1))[0]

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        self.call("mpu_write", addr, reg, bytes((value & 0xFF,)))

    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> list[int]:
        return list(bytes(self.call("mpu_read", addr, reg, length)))

    def write_i2c_block_data(self, addr: int, reg: int, data) -> None:
        self.call("mpu_write", addr, reg, bytes(data))

    def i2c_rdwr(self, *msgs) -> None:
        reg = 0
        for m in msgs:
            if m.flags & 0x0001:
                data = bytes(self.call("mpu_read", m.addr, reg, m.len))
                for i, b in enumerate(data[:m.len]):
                    m.buf[i] = bytes((b,))
            else:
                data = bytes(m)
                reg = data[0] if data else 0
                if len(data) > 1:
                    self.call("mpu_write", m.addr, reg, data[1:])

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def open_transport(imu_config):
    if imu_config.transport == "smbus":
        return open_smbus(imu_config.i2c_bus)
    if imu_config.transport == "bridge":
        return BridgeI2C(imu_config.bridge_socket)
    raise ValueError(f"imu.transport {imu_config.transport!r}: the simulated IMU comes with --sim")
