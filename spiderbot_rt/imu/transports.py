"""Register-access transports for the MPU-6050 driver, all shaped like ``smbus2.SMBus``:

* ``open_smbus(n)``: a Linux ``/dev/i2c-N`` through smbus2 (a USB-I2C adapter on the UNO Q).
* ``BridgeI2C``: the UNO Q's STM32 owns the sensor (firmware_notes/uno-q-imu-bridge.md). It drains the
  MPU-6050 FIFO itself every 20 ms and pushes each batch to Linux with ``Bridge.notify("imu", ...)``;
  this transport reads the pushed batches without waiting and serves the driver's FIFO, INT_STATUS,
  PWR_MGMT_1, WHO_AM_I and burst reads from them, so a tick costs no exchange on the 115200-baud MCU
  link. Configuration writes (and reads the stream does not cover) are RPC calls ``imu_write`` /
  ``imu_read`` answering ``[ok, errno, data]`` in-band.
* the simulator (``spiderbot_rt.sim.mpu6050.SimMPU6050``, or ``spiderbot_rt.sim.bridge`` for this
  transport over a simulated router and link), chosen by the CLI and tests only.

Every failure leaves ``BridgeI2C`` as ``OSError`` with an errno (router and RPClite error codes are
mapped in ``msgpack_rpc``), never as anything else; after an arduino-router restart (its unit has
``Restart=always``) the next call reconnects and registers the stream again.

**The rule: never send, or provoke, a request the MCU has not bound.** RPClite 0.2.1 consumes a request
only when its method is bound (server.h ``get_rpc``: ``dispatcher.hasTag``); any other request or
notification stays at the head of its buffer for good and every later call waits behind it until the
MCU is reset. So this transport calls only ``MCU_METHODS`` (what the sketch binds with ``provide_safe``)
and the router's own ``$/register``; never sends ``$/cancelRequest`` (the router forwards a cancel for a
call it routed to the MCU), never reuses a message ID on a connection (arduino-router cancels the
earlier request with the same ID, msgpackrpc/connection.go, which again sends ``$/cancelRequest``), and
never sends a request over ``MAX_REQUEST_BYTES`` (RPClite copies a request into a 256-byte buffer and
leaves a bigger one where it is). A call that times out is never retried with its ID: a late answer
is dropped here.

The stream's ``seq`` restarts at 0 whenever the sketch restarts (an MCU reset); arduino-router forwards
each notification in its own goroutine, so two can arrive swapped. Batches taken in together are
applied in ``seq`` order; a forward gap of at most ``MAX_SEQ_GAP`` counts as lost batches, a batch that
fills a gap counted before is late (dropped, not lost), and any other jump is a restart of the sketch
(``seq_restarts``), never a count of four billion.
"""

from __future__ import annotations

import errno
import os
import socket
import time

from . import registers as R
from .msgpack_rpc import NOTIFY, RESPONSE, errno_for, request, unpacker

STREAM_METHOD = "imu"             # notify pushed by the sketch: [seq, errno, int_status, pwr, who, fifo, burst]
BATCH_PERIOD_NS = 20_000_000      # the sketch's push period
MCU_METHODS = {"imu_read": (int, int, int), "imu_write": (int, int, bytes)}   # what the sketch binds
MAX_REQUEST_BYTES = 256           # RPClite 0.2.1: DEFAULT_RPC_BUFFER_SIZE = DECODER_BUFFER_SIZE / 4
MAX_SEQ_GAP = 250                 # 5 s of batches: a longer forward jump is a restart, not a loss
_SEQ_MOD = 1 << 32
_DISCONNECTED = (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN, errno.ECONNREFUSED, errno.ENOENT,
                 errno.ECONNABORTED, errno.EBADF)


def open_smbus(bus_number: int):
    from smbus2 import SMBus
    path = f"/dev/i2c-{bus_number}"
    if not os.path.exists(path):
        raise OSError(errno.ENOENT, f"{path} does not exist (on the UNO Q the header I2C belongs to the "
                                    "MCU: use imu.transport: bridge, or a USB-I2C adapter)", path)
    return SMBus(bus_number)


class _MonotonicClock:
    def now_ns(self) -> int:
        return time.monotonic_ns()


def unix_connector(path: str):
    def connect():
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(path)
        except OSError as e:
            s.close()
            raise OSError(e.errno or errno.ECONNREFUSED,
                          f"arduino-router at {path}: {e.strerror or e} (is arduino-router.service running?)")
        return s
    return connect


RECV_BYTES = 65536          # one recv takes a tick's batches (about 80 bytes each)
DRAIN_GAP_NS = 200_000      # reads closer together than this share one drain of the socket


class BridgeI2C:
    """smbus2-shaped register access to the MPU-6050 behind the UNO Q MCU (see the module docstring)."""

    def __init__(self, socket_path: str = "/var/run/arduino-router.sock", timeout_s: float = 0.05, *,
                 connect=None, clock=None, stale_ms: float = 100.0, first_batch_ms: float = 200.0):
        self.path = socket_path
        self.timeout_s = timeout_s
        self._connect_fn = connect or unix_connector(socket_path)
        self.clock = clock or _MonotonicClock()
        self.stale_ns = int(stale_ms * 1e6)
        self.first_batch_ns = int(first_batch_ms * 1e6)
        self._sock = None
        self._sock_timeout: float | None = None   # what the socket was last set to (settimeout is an ioctl)
        self._drained_ns: int | None = None       # when the socket was last drained
        self._unpacker = unpacker()
        self._msgid = 0
        self._responses: dict[int, tuple] = {}
        # what the stream carries
        self._fifo = bytearray()
        self._int_status = 0
        self._pwr: int | None = None
        self._who: int | None = None
        self._burst: bytes | None = None
        self._status_fresh = False   # False after a write until the next batch (sampled after it)
        self._batch_errno = 0
        self._last_batch_ns: int | None = None
        self._next_seq: int | None = None
        self._missing: list[int] = []   # seqs counted lost (recent): one arriving late is not lost
        self._pending: set[int] = set()  # message IDs of calls still waiting for their response
        # statistics
        self.batches = 0
        self.lost_batches = 0
        self.late_batches = 0
        self.seq_restarts = 0
        self.late_responses = 0
        self.reconnects = 0
        self.calls = 0

    # -- connection -----------------------------------------------------------------------------------
    def _drop(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock = None
        self._sock_timeout = self._drained_ns = None
        self._unpacker = unpacker()
        self._responses.clear()
        self._pending.clear()
        self._last_batch_ns = None
        self._status_fresh = False

    def _ensure(self):
        if self._sock is None:
            try:
                self._sock = self._connect_fn()
            except OSError:
                raise
            except Exception as e:  # a connector must not leak anything but OSError
                raise OSError(errno.EIO, f"arduino-router at {self.path}: {e}") from None
            self.reconnects += 1
            try:
                self._register_stream()
            except OSError:
                self._drop()
                raise
            self._connected_ns = self.clock.now_ns()
        return self._sock

    def _register_stream(self) -> None:
        try:
            result = self._call_once("$/register", [STREAM_METHOD])
        except OSError as e:
            if e.errno == errno.EEXIST:
                raise OSError(errno.EBUSY, "another process holds the IMU stream on arduino-router "
                                           "(a second spiderbot-rt?)") from None
            raise
        if result is not True:
            raise OSError(errno.EPROTO, f"arduino-router $/register answered {result!r}")

    # -- the stream -----------------------------------------------------------------------------------
    def _feed(self, data: bytes) -> None:
        self._unpacker.feed(data)
        batches = []
        for msg in self._unpacker:
            if not isinstance(msg, list) or not msg:
                continue
            if msg[0] == RESPONSE and len(msg) == 4:
                if msg[1] in self._pending:
                    self._pending.discard(msg[1])
                    self._responses[msg[1]] = (msg[2], msg[3])
                else:
                    self.late_responses += 1   # an answer after its call timed out: dropped
            elif msg[0] == NOTIFY and len(msg) == 3 and msg[1] == STREAM_METHOD:
                batches.append(msg[2])
        if len(batches) > 1 and self._next_seq is not None:
            base = self._next_seq
            batches.sort(key=lambda p: (p[0] - base) % _SEQ_MOD if isinstance(p, list) and p and
                         isinstance(p[0], int) else 0)
        for params in batches:
            self._on_batch(params)

    def _seq(self, seq: int) -> bool:
        """Account for ``seq``; False for a late batch (its data is dropped)."""
        if self._next_seq is not None:
            d = (seq - self._next_seq) % _SEQ_MOD
            if d and seq in self._missing:
                self._missing.remove(seq)
                self.lost_batches -= 1
                self.late_batches += 1
                return False
            if 0 < d <= MAX_SEQ_GAP:
                self.lost_batches += d
                self._missing = (self._missing + [(self._next_seq + i) % _SEQ_MOD
                                                  for i in range(min(d, 16))])[-16:]
            elif d:
                self.seq_restarts += 1   # the sketch started again (seq from 0), or a jump no loss explains
                self._missing = []
        self._next_seq = (seq + 1) % _SEQ_MOD
        return True

    def _on_batch(self, params) -> None:
        try:
            seq, err, int_status, pwr, who, frames, burst = params
            frames, burst = bytes(frames), bytes(burst)
            seq = int(seq)
        except (TypeError, ValueError):
            self._batch_errno = errno.EPROTO
            return
        if not self._seq(seq):
            return
        self.batches += 1
        self._last_batch_ns = self.clock.now_ns()
        if err:
            self._batch_errno = int(err)
            return
        self._int_status |= int(int_status)
        self._pwr, self._who = int(pwr), int(who)
        if len(burst) == 14:
            self._burst = burst
        self._fifo += frames
        if len(self._fifo) > R.FIFO_SIZE:  # the driver fell behind: keep the newest, flag the loss
            del self._fifo[:len(self._fifo) - R.FIFO_SIZE]
            self._int_status |= R.INT_FIFO_OFLOW
        self._status_fresh = True

    def _set_timeout(self, sock, t: float) -> None:
        if self._sock_timeout != t:
            sock.settimeout(t)
            self._sock_timeout = t

    def _recv_available(self) -> None:
        """Everything already on the socket, without waiting (until EAGAIN, so a closed connection is
        seen at once)."""
        sock = self._sock
        self._set_timeout(sock, 0.0)
        while True:
            try:
                data = sock.recv(RECV_BYTES)
            except (BlockingIOError, socket.timeout):
                return
            if not data:
                raise OSError(errno.ECONNRESET, "arduino-router closed the connection")
            self._feed(data)

    def poll(self) -> None:
        """Take in pushed batches. Raises OSError (ETIMEDOUT) when the stream has gone quiet."""
        self._guard(self._poll)

    def _poll(self) -> None:
        self._ensure()
        now = self.clock.now_ns()
        # the driver reads INT_STATUS, FIFO_COUNT and the FIFO back to back: one drain serves them all (a
        # batch arriving in between is taken at the next tick, as if it had come a few us later)
        if self._drained_ns is None or now - self._drained_ns >= DRAIN_GAP_NS:
            self._recv_available()
            self._drained_ns = now = self.clock.now_ns()
        if self._last_batch_ns is None:
            if now - self._connected_ns < self.first_batch_ns:
                self._wait_for(lambda: self._last_batch_ns is not None, self.first_batch_ns)
            if self._last_batch_ns is None:
                raise OSError(errno.ETIMEDOUT, "no IMU batch from the MCU since connecting (sketch not "
                                               "running? see firmware_notes/uno-q-imu-bridge.md)")
        elif now - self._last_batch_ns > self.stale_ns:
            raise OSError(errno.ETIMEDOUT, f"no IMU batch from the MCU for "
                                           f"{(now - self._last_batch_ns) / 1e6:.0f} ms")
        if self._batch_errno:
            e, self._batch_errno = self._batch_errno, 0
            raise OSError(e, f"MCU I2C error in IMU batch: {os.strerror(e)}")

    def _wait_for(self, done, budget_ns: int) -> None:
        deadline = self.clock.now_ns() + budget_ns
        sock = self._sock
        while not done():
            left = deadline - self.clock.now_ns()
            if left <= 0:
                return
            self._set_timeout(sock, left / 1e9)
            try:
                data = sock.recv(4096)
            except socket.timeout:
                return
            if not data:
                raise OSError(errno.ECONNRESET, "arduino-router closed the connection")
            self._feed(data)

    # -- calls ----------------------------------------------------------------------------------------
    def _call_once(self, method: str, params: list):
        sock = self._sock
        data = self._request_bytes(method, params)
        self.calls += 1
        msgid = self._msgid
        self._pending.add(msgid)
        sock.sendall(data)
        self._wait_for(lambda: msgid in self._responses, int(self.timeout_s * 1e9))
        if msgid not in self._responses:
            # left pending in the router for good (it has no timeout); its ID is never used again here
            raise OSError(errno.ETIMEDOUT, f"MCU bridge {method}: no response in {self.timeout_s * 1e3:.0f} ms")
        err, result = self._responses.pop(msgid)
        if err is not None:
            code, text = errno_for(err)
            raise OSError(code, f"MCU bridge {method}: {text}")
        return result

    def _request_bytes(self, method: str, params: list) -> bytes:
        """The request, checked against the rule in the module docstring; a fresh message ID."""
        if method != "$/register":
            types = MCU_METHODS.get(method)
            if types is None:
                raise OSError(errno.ENOSYS, f"MCU bridge: {method} is not a method the sketch binds "
                                            "(a request for it would wedge RPClite)")
            if len(params) != len(types) or not all(
                    isinstance(p, bytes) if t is bytes else type(p) is int for p, t in zip(params, types)):
                raise OSError(errno.EINVAL, f"MCU bridge {method}: parameters {params!r} are not "
                                            f"{[t.__name__ for t in types]}")
        self._msgid = (self._msgid + 1) & 0xFFFFFFFF
        data = request(self._msgid, method, params)
        if len(data) > MAX_REQUEST_BYTES:
            raise OSError(errno.EMSGSIZE, f"MCU bridge {method}: a {len(data)}-byte request is over RPClite's "
                                          f"{MAX_REQUEST_BYTES}-byte buffer (it would wedge the MCU)")
        return data

    def _guard(self, fn, *args):
        """Run ``fn``; reconnect once if the router went away; only OSError ever leaves."""
        for attempt in (0, 1):
            try:
                return fn(*args)
            except OSError as e:
                if e.errno in _DISCONNECTED or isinstance(e, (BrokenPipeError, ConnectionError)):
                    self._drop()
                    if attempt == 0:
                        continue
                raise OSError(e.errno or errno.EIO, e.strerror or str(e)) from None
            except Exception as e:  # malformed stream content: never let it escape as something else
                self._drop()
                raise OSError(errno.EPROTO, f"MCU bridge: malformed message ({e.__class__.__name__}: {e})") from None
        raise AssertionError("unreachable")

    def call(self, method: str, *params):
        """An RPC whose result is the sketch's ``[ok, errno, data]``; returns ``data`` or raises OSError."""
        def go():
            self._ensure()
            result = self._call_once(method, list(params))
            if not (isinstance(result, (list, tuple)) and len(result) == 3):
                raise OSError(errno.EPROTO, f"MCU bridge {method}: expected [ok, errno, data], got {result!r}")
            ok, code, data = result
            if not ok:
                code = int(code) if isinstance(code, int) and code > 0 else errno.EIO
                raise OSError(code, f"MCU bridge {method}: {os.strerror(code)}")
            return bytes(data) if isinstance(data, (bytes, bytearray)) else b""
        return self._guard(go)

    # -- the smbus2-shaped surface --------------------------------------------------------------------
    def _served(self, reg: int, n: int) -> bytes | None:
        """The bytes the stream answers for this read, or None when it has to be an RPC."""
        if reg == R.FIFO_R_W:
            out = bytes(self._fifo[:n])
            del self._fifo[:n]
            return out + b"\xff" * (n - len(out))  # an empty FIFO reads 0xFF, as on the chip
        if reg == R.FIFO_COUNTH and n == 2:
            c = len(self._fifo)
            return bytes((c >> 8, c & 0xFF))
        if reg == R.INT_STATUS and n == 1:
            v, self._int_status = self._int_status, 0
            return bytes((v,))
        if not self._status_fresh:
            return None
        if reg == R.PWR_MGMT_1 and n == 1 and self._pwr is not None:
            return bytes((self._pwr,))
        if reg == R.WHO_AM_I and n == 1 and self._who is not None:
            return bytes((self._who,))
        if reg == R.ACCEL_XOUT_H and n <= 14 and self._burst is not None:
            return self._burst[:n]
        return None

    def _read(self, addr: int, reg: int, n: int) -> bytes:
        self.poll()
        data = self._served(reg, n)
        if data is None:
            data = self.call("imu_read", addr, reg, n)
            if len(data) != n:
                raise OSError(errno.EIO, f"MCU bridge imu_read: {len(data)} of {n} bytes")
        return data

    def _write(self, addr: int, reg: int, data: bytes) -> None:
        self.call("imu_write", addr, reg, bytes(data))
        self._status_fresh = False
        if reg == R.USER_CTRL and data and data[0] & R.USER_FIFO_RESET:
            self._fifo.clear()
        if reg == R.PWR_MGMT_1 and data and data[0] & R.PWR_RESET:
            self._fifo.clear()
            self._int_status = 0

    def read_byte_data(self, addr: int, reg: int) -> int:
        return self._read(addr, reg, 1)[0]

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        self._write(addr, reg, bytes((value & 0xFF,)))

    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> list[int]:
        return list(self._read(addr, reg, length))

    def write_i2c_block_data(self, addr: int, reg: int, data) -> None:
        self._write(addr, reg, bytes(data))

    def i2c_rdwr(self, *msgs) -> None:
        reg = 0
        for m in msgs:
            if m.flags & 0x0001:  # I2C_M_RD
                data = self._read(m.addr, reg, m.len)
                for i, b in enumerate(data[:m.len]):
                    m.buf[i] = bytes((b,))
            else:
                data = bytes(m)
                reg = data[0] if data else 0
                if len(data) > 1:
                    self._write(m.addr, reg, data[1:])

    def close(self) -> None:
        self._drop()


def bridge_limits(imu_config) -> dict:
    """The transport's staleness limits for the sketch's push period: 5 periods without a batch is
    stale, 10 for the first one (100 and 200 ms at the default 20 ms)."""
    period = float(getattr(imu_config, "bridge_period_ms", 20.0))
    return {"stale_ms": 5 * period, "first_batch_ms": 10 * period}


def open_transport(imu_config):
    if imu_config.transport == "smbus":
        return open_smbus(imu_config.i2c_bus)
    if imu_config.transport == "bridge":
        return BridgeI2C(imu_config.bridge_socket, **bridge_limits(imu_config))
    raise ValueError(f"imu.transport {imu_config.transport!r}: the simulated IMU comes with --sim")
