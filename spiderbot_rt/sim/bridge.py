"""The UNO Q's Linux<->MCU path, simulated: arduino-router, the 115200-baud UART to the STM32, and the
sketch of firmware_notes/uno-q-imu-bridge.md running against the register-level ``SimMPU6050``.

``SimRouter.connect()`` returns a socket-shaped object (``sendall``/``recv``/``settimeout``/``close``)
for ``BridgeI2C(connect=...)``. Time is the world's clock:

* every message to or from the MCU occupies its direction of the UART for 10 bits per byte at the link
  baud (the two directions are independent; responses and pushed batches share the MCU->Linux one);
* the unix socket between router and client costs ``socket_latency_us`` each way;
* the sketch pushes one ``imu`` notification every ``period_ms``: it drains the FIFO (whole 12-byte
  frames), and adds INT_STATUS, PWR_MGMT_1, WHO_AM_I and a 14-byte burst. Its contents are sampled when
  the batch is delivered (so the simulator is optimistic about sample age by one link transit).

Error semantics follow the real parts: arduino-router answers ``[2, "method X not available"]`` for a
method nobody registered and ``[5, "route already exists: X"]`` for a second ``$/register``; RPClite
answers ``[0xFE, name]`` for a function the sketch does not bind and ``[0xFD, ...]`` for a wrong
parameter count; a parameter of the wrong type makes RPClite drop the call (the caller times out).
The sketch itself answers ``[ok, errno, data]``. ``restart()`` models ``systemctl restart
arduino-router``: every connection is closed, the routes are gone, the socket refuses connections while
the router is down, and the sketch registers its methods again at its next registration tick.
"""

from __future__ import annotations

import errno
import os
import socket
from collections import deque

from ..imu import registers as R
from ..imu.msgpack_rpc import NOTIFY, REQUEST, RESPONSE, pack, unpacker
from ..timebase import Clock

NS = 1_000_000_000
SKETCH_METHODS = {"imu_read": 3, "imu_write": 3}   # name -> parameter count (RPClite checks it)
REGISTER_EVERY_NS = 1_000_000_000                 # the sketch re-registers its methods every second


class SimRouter:
    def __init__(self, clock: Clock, mpu, *, baud: int = 115_200, period_ms: float = 20.0,
                 socket_latency_us: float = 50.0):
        self.clock = clock
        self.mpu = mpu
        self.baud = baud
        self.period_ns = int(period_ms * 1e6)
        self.socket_ns = int(socket_latency_us * 1000)
        self.routes: dict[str, object] = {}       # method -> "mcu" or the client connection
        self.conns: list[SimRouterSocket] = []
        self.down_until_ns = -1
        self._down_free = 0   # Linux->MCU direction of the UART free again at
        self._up_free = 0     # MCU->Linux direction
        self._next_batch_ns = clock.now_ns() + self.period_ns
        self._next_register_ns = clock.now_ns()
        self._seq = 0
        self.bytes_up = 0
        self.bytes_down = 0
        self.batches_sent = 0
        self.mcu_alive = True   # False: the sketch is not running (not flashed, crashed)

    # -- link timing ----------------------------------------------------------------------------------
    def wire_ns(self, nbytes: int) -> int:
        return nbytes * 10 * NS // self.baud

    def _to_mcu(self, t_ns: int, nbytes: int) -> int:
        start = max(t_ns, self._down_free)
        self._down_free = start + self.wire_ns(nbytes)
        self.bytes_down += nbytes
        return self._down_free

    def _from_mcu(self, t_ns: int, nbytes: int) -> int:
        start = max(t_ns, self._up_free)
        self._up_free = start + self.wire_ns(nbytes)
        self.bytes_up += nbytes
        return self._up_free

    # -- router ---------------------------------------------------------------------------------------
    def connect(self) -> "SimRouterSocket":
        if self.clock.now_ns() < self.down_until_ns:
            raise ConnectionRefusedError(errno.ECONNREFUSED, "arduino-router is restarting (simulated)")
        conn = SimRouterSocket(self)
        self.conns.append(conn)
        return conn

    def restart(self, downtime_s: float = 1.0) -> None:
        now = self.clock.now_ns()
        for c in self.conns:
            c._closed_by_router = True
        self.conns.clear()
        self.routes.clear()
        self.down_until_ns = now + int(downtime_s * NS)
        self._next_register_ns = self.down_until_ns  # the sketch's next $/register tick after the restart

    def _disconnect(self, conn) -> None:
        for m in [m for m, c in self.routes.items() if c is conn]:
            del self.routes[m]
        if conn in self.conns:
            self.conns.remove(conn)

    def _mcu_register(self, now: int) -> None:
        """The sketch's periodic Bridge.call("$/register", name) for each provided method."""
        while self.mcu_alive and now >= self._next_register_ns and now >= self.down_until_ns:
            for m in SKETCH_METHODS:
                self.routes.setdefault(m, "mcu")
            self._next_register_ns += REGISTER_EVERY_NS

    def _handle(self, conn: "SimRouterSocket", msg, t_ns: int) -> None:
        if not isinstance(msg, list) or not msg or msg[0] != REQUEST or len(msg) != 4:
            return  # the router ignores what it cannot decode as a request (notifications from clients too)
        _, msgid, method, params = msg
        self._mcu_register(t_ns)
        if method == "$/register":
            if len(params) != 1 or not isinstance(params[0], str):
                return conn._respond(msgid, [1, "invalid params: only one param is expected"], None, t_ns)
            if params[0] in self.routes:
                return conn._respond(msgid, [5, f"route already exists: {params[0]}"], None, t_ns)
            self.routes[params[0]] = conn
            return conn._respond(msgid, None, True, t_ns)
        if method == "$/reset":
            self._disconnect(conn)
            self.conns.append(conn)
            return conn._respond(msgid, None, True, t_ns)
        route = self.routes.get(method)
        if route is None:
            return conn._respond(msgid, [2, f"method {method} not available"], None, t_ns)
        if route != "mcu":
            return conn._respond(msgid, [3, "failed to send request: client-to-client calls are not "
                                            "simulated"], None, t_ns)
        request_bytes = len(pack([REQUEST, msgid, method, params]))
        at_mcu = self._to_mcu(t_ns, request_bytes)
        err, result = self._sketch_call(method, params)
        if err == "drop":
            return  # RPClite could not deserialize the arguments: no usable response
        reply = [RESPONSE, msgid, err, result]
        back = self._from_mcu(at_mcu + 20_000, len(pack(reply)))  # ~20 us of MCU work
        conn._deliver(back + self.socket_ns, pack(reply))

    # -- the sketch -----------------------------------------------------------------------------------
    def _sketch_call(self, method: str, params):
        n = SKETCH_METHODS.get(method)
        if n is None:
            return [0xFE, method], None
        if not isinstance(params, list) or len(params) < n:
            return [0xFD, "Missing call parameters (WARNING: Default param resolution is not implemented)"], None
        if len(params) > n:
            return [0xFD, "Too many parameters"], None
        addr, reg, third = params
        if not isinstance(addr, int) or not isinstance(reg, int):
            return "drop", None
        if method == "imu_read":
            if not isinstance(third, int):
                return "drop", None
            code = self._i2c(addr)
            if code:
                return None, [False, code, b""]
            return None, [True, 0, self.mpu._read_regs(reg, min(third, 240))]
        if not isinstance(third, (bytes, bytearray)):
            return "drop", None
        code = self._i2c(addr)
        if code:
            return None, [False, code, b""]
        self.mpu._update()
        for i, v in enumerate(third):
            self.mpu._write_reg(reg + i, v)
        return None, [True, 0, b""]

    def _i2c(self, addr: int) -> int:
        """The errno of one I2C transaction on the MCU's Wire (the simulated chip's injected faults)."""
        self.mpu.transfers += 1
        f = self.mpu.faults
        if f.count:
            f.count -= 1
            return f.errno
        if addr != self.mpu.address:
            return errno.ENXIO
        return 0

    def _batch(self) -> list:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        code = self._i2c(self.mpu.address)
        if code:
            return [self._seq, code, 0, 0, 0, b"", b""]
        regs = self.mpu._read_regs
        status = regs(R.INT_STATUS, 1)[0]
        count = int.from_bytes(regs(R.FIFO_COUNTH, 2), "big")
        frames = regs(R.FIFO_R_W, (count // R.FRAME_BYTES) * R.FRAME_BYTES) if count >= R.FRAME_BYTES else b""
        pwr, who = regs(R.PWR_MGMT_1, 1)[0], regs(R.WHO_AM_I, 1)[0]
        burst = regs(R.ACCEL_XOUT_H, 14)
        return [self._seq, 0, status, pwr, who, frames, burst]

    def _push_due(self, now: int) -> None:
        """Every batch the sketch has sent whose last byte has reached Linux by ``now``."""
        while now >= self._next_batch_ns:
            t = self._next_batch_ns
            self._next_batch_ns += self.period_ns
            if not self.mcu_alive:
                continue
            if now < self.down_until_ns or t < self.down_until_ns:
                continue  # the router is not reading the UART: the batch is lost
            msg = pack([NOTIFY, "imu", self._batch()])
            arrival = self._from_mcu(t, len(msg)) + self.socket_ns
            self.batches_sent += 1
            target = self.routes.get("imu")
            if target is not None and target != "mcu":
                target._deliver(arrival, msg)

    def next_batch_arrival_ns(self) -> int:
        """When the next pushed batch would reach Linux (for blocking reads that wait on it)."""
        return self._next_batch_ns + self.wire_ns(90) + self.socket_ns

    def advance(self) -> None:
        now = self.clock.now_ns()
        self._mcu_register(now)
        self._push_due(now)


class SimRouterSocket:
    """One client connection to the simulated arduino-router (the unix socket)."""

    def __init__(self, router: SimRouter):
        self.router = router
        self._timeout: float | None = None
        self._rx: deque[tuple[int, bytes]] = deque()   # (arrival time, bytes)
        self._unpacker = unpacker()
        self._closed = False
        self._closed_by_router = False

    def settimeout(self, t: float | None) -> None:
        self._timeout = t

    def setblocking(self, flag: bool) -> None:
        self._timeout = None if flag else 0.0

    def _deliver(self, t_ns: int, data: bytes) -> None:
        self._rx.append((t_ns, data))

    def _respond(self, msgid: int, err, result, t_ns: int) -> None:
        self._deliver(t_ns + 2 * self.router.socket_ns, pack([RESPONSE, msgid, err, result]))

    def sendall(self, data: bytes) -> None:
        if self._closed:
            raise OSError(errno.EBADF, "socket closed")
        if self._closed_by_router:
            raise BrokenPipeError(errno.EPIPE, os.strerror(errno.EPIPE))
        self.router.advance()
        self._unpacker.feed(bytes(data))
        t = self.router.clock.now_ns() + self.router.socket_ns
        for msg in self._unpacker:
            self.router._handle(self, msg, t)

    def _ready(self, now: int) -> bytes:
        out = bytearray()
        pending = sorted(self._rx)
        self._rx = deque()
        for t, data in pending:
            if t <= now:
                out += data
            else:
                self._rx.append((t, data))
        return bytes(out)

    def next_arrival_ns(self) -> int | None:
        """When the earliest byte still on its way reaches this connection (None: nothing queued)."""
        return min((t for t, _ in self._rx), default=None)

    def recv(self, bufsize: int = 4096) -> bytes:
        if self._closed:
            raise OSError(errno.EBADF, "socket closed")
        clock = self.router.clock
        deadline = None if self._timeout is None else clock.now_ns() + int(self._timeout * NS)
        while True:
            self.router.advance()
            if self._closed_by_router and not self._rx:
                return b""
            data = self._ready(clock.now_ns())
            if data:
                return data
            if self._timeout == 0.0:
                raise BlockingIOError(errno.EAGAIN, "no data")
            now = clock.now_ns()
            nxt = min([t for t, _ in self._rx] + [self.router.next_batch_arrival_ns()])
            if deadline is not None and nxt > deadline:
                clock.sleep_until_ns(deadline)
                self.router.advance()
                data = self._ready(clock.now_ns())
                if data:
                    return data
                raise socket.timeout("timed out")
            clock.sleep_until_ns(max(nxt, now + 1))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.router._disconnect(self)
