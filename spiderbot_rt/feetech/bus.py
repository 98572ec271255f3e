"""A Feetech servo bus over any pyserial-compatible port (a USB adapter, a pty, or ``sim://``).

What it adds over the official SDK: timeouts derived from baud and packet length (not a fixed 34-50 ms);
bounded retries; a grouped read that uses SYNC_READ for STS servos and single READs for SCS servos, and
that keeps the good replies of a partial SYNC_READ and retries only the missing IDs; a sync write whose
data is encoded per servo (so one packet serves a bus that mixes SC15 and ST3215); EEPROM writes that
unlock and always re-lock; per-servo statistics. Echoes of the host's own request are skipped.

**Exchanges and the driver.** Every operation is written once, as an *exchange*: an object built
without I/O (``Ping(3)``, ``ReadGroup(["present_position"])``, ``SyncWrite("goal_position", {...})``,
...) whose ``steps(bus)`` generator yields ``Step(send, want, timeout_s)`` (put these bytes on the line,
then wait up to ``timeout_s`` for ``want`` bytes) and is sent back what arrived (fewer bytes on a
timeout), or has the port's ``BusError`` thrown into it. Exchanges compose with ``yield from``. One
public driver, ``drive(buses, exchanges, meanwhile=...)``, runs one exchange per bus, all at once, from
the calling thread, for every kind of port (``FeetechBus.line``):

* ``fd``: a port with a file descriptor (a USB adapter, a pty): os.write/os.read and one ``poll`` over
  every port, on the wall clock (no termios change per timeout, no thread per bus);
* ``modelled``: a port that models when each reply byte arrives on its own clock (the simulator's
  ``sim://``): the driver sleeps that clock to the next reply or deadline, whichever is first, so on a
  simulated clock time jumps straight there (and on the real clock it is a real sleep);
* ``port``: any other pyserial port (``socket://``, ``loop://``): non-blocking reads, short sleeps.

The exchange logic, retries, drain of late replies, deadlines and accounting are the same code for all
three; only "wait for bytes or a deadline" differs. The blocking methods (``ping``, ``read``,
``write``, ``read_group``, ``sync_write``, ...) are one-line wrappers: ``bus.run(exchange)``.
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Iterable, NamedTuple, Sequence

import serial

from . import protocol
from .encoding import decode_register, encode_register
from .errors import BusError, ProtocolError, ServoTimeout
from .tables import BAUD_CODES, BROADCAST_ID, EEPROM, FACTORY, Model, Register

STATUS_OVERHEAD = 6  # FF FF ID LEN ERR .. CHK
# Step and Frame are named tuples: made in C on the per-exchange path (no Python-level __new__)
_new_tuple = tuple.__new__
_Frame = protocol.Frame


@dataclass
class ServoStats:
    transactions: int = 0
    timeouts: int = 0
    checksum_errors: int = 0
    retries: int = 0
    last_error_bits: int = 0
    consecutive_failures: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class BusStats:
    """Per bus, counted by the driver (every byte on the line goes through ``drive``): bytes each way,
    bytes drained or skipped as garbage, echoes; ``drives`` (calls of ``drive`` that ran an exchange on
    this bus), ``waits`` (replies awaited) and ``drive_ns`` (time those calls took, on the line's clock:
    the wall clock, or a simulated one)."""
    bytes_sent: int = 0
    bytes_received: int = 0
    garbage_bytes: int = 0
    echoes: int = 0
    drives: int = 0
    waits: int = 0
    drive_ns: int = 0


@dataclass
class GroupRead:
    """Result of a grouped read: decoded register values per responding ID, and who did not answer."""

    values: dict[int, dict[str, int]] = field(default_factory=dict)
    error_bits: dict[int, int] = field(default_factory=dict)
    missing: list[int] = field(default_factory=list)


class Step(NamedTuple):
    """What an exchange asks of the driver next: write ``send`` (may be empty), then wait up to
    ``timeout_s`` for ``want`` bytes (0: wait for nothing). The driver sends back the bytes that came."""
    send: bytes
    want: int = 0
    timeout_s: float = 0.0


# -- lines: how bytes reach one kind of port, and how to wait for them --------------------------------------
def _port_error(bus_name: str, what: str, e: BaseException) -> BusError:
    return BusError(f"bus {bus_name}: {what} failed: {e}")


class FdLine:
    """A port with a file descriptor (pyserial's POSIX serial: a USB adapter or a pty), non-blocking."""

    kind = "fd"
    now_ns = staticmethod(time.monotonic_ns)

    def __init__(self, port, fd: int):
        self.port, self.fd = port, fd

    def send(self, data: bytes) -> None:
        n = os.write(self.fd, data)
        if n < len(data):  # the kernel buffer is full: let pyserial wait for room
            self.port.write(data[n:])

    def take(self, n: int) -> bytes:
        """Up to ``n`` bytes already here, without waiting (a raw tty with VMIN 0 reads b"" when there
        are none: only after poll said readable does b"" mean the port is gone)."""
        try:
            return os.read(self.fd, n)
        except BlockingIOError:
            return b""

    def drain(self) -> int:
        count = 0
        while True:
            try:
                stale = os.read(self.fd, 4096)
            except (BlockingIOError, OSError):  # a failed port: the send after this names it
                return count
            if not stale:
                return count
            count += len(stale)


class ModelledLine:
    """A port that knows when each byte it will deliver arrives, on its own clock (``sim://``): it
    offers ``clock``, ``ready_ns(n)`` (when ``n`` bytes will have arrived, None if never without
    more requests) and ``take(n)`` (what has arrived by now, up to ``n``, without waiting)."""

    kind = "modelled"

    def __init__(self, port):
        self.port = port
        self.clock = port.clock

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def take(self, n: int) -> bytes:
        return self.port.take(n)

    def ready_ns(self, n: int) -> int | None:
        return self.port.ready_ns(n)

    def drain(self) -> int:
        return len(self.port.take(1 << 30))


class PortLine:
    """Any other pyserial port: writes through ``write``, reads what ``in_waiting`` says is there."""

    kind = "port"
    POLL_S = 0.0005

    def __init__(self, port):
        self.port = port

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def take(self, n: int) -> bytes:
        k = min(n, self.port.in_waiting)
        return self.port.read(k) if k > 0 else b""

    def drain(self) -> int:
        k = self.port.in_waiting
        return len(self.port.read(k)) if k else 0


class FencedLine:
    """A line taken from its owner (``FeetechBus.fence``): the owner's thread, whatever it does next on
    it (send, wait, read, drain), waits for ever, so it can put nothing more on the wire. Keeps the
    inner line's kind and fd, so a driver already waiting on it wakes and then parks."""

    def __init__(self, inner):
        self.inner = inner
        self.kind = inner.kind
        self.port = inner.port
        self.fd = getattr(inner, "fd", None)
        self.clock = getattr(inner, "clock", None)

    def now_ns(self) -> int:
        return self.inner.now_ns()

    @staticmethod
    def _park(*_args):
        threading.Event().wait()

    send = take = drain = ready_ns = _park


def line_for(port):
    fd = getattr(port, "fd", None)
    if isinstance(fd, int) and fd >= 0 and type(port).__module__.startswith("serial."):
        return FdLine(port, fd)
    if callable(getattr(port, "ready_ns", None)) and callable(getattr(port, "take", None)):
        return ModelledLine(port)
    return PortLine(port)


class FeetechBus:
    def __init__(self, port, servos: dict[int, Model] | None = None, *, name: str = "",
                 retries: int = 2, reply_allowance_s: float = 0.003):
        """``port`` is an open pyserial-compatible object; ``servos`` maps ID to model.

        ``reply_allowance_s`` is added to the wire time of request and reply: servo turnaround plus the
        USB round trip of the adapter (about 1 ms on CDC-ACM), with margin.
        """
        self.port = port
        self.name = name or str(getattr(port, "port", ""))
        self.servos: dict[int, Model] = dict(servos or {})
        self.retries = retries
        self.reply_allowance_s = reply_allowance_s
        # for an exchange several servos answer (SYNC_READ): measured separately, since each servo adds
        # its turnaround and return delay (None: reply_allowance_s)
        self.sync_reply_allowance_s: float | None = None
        self.stats: dict[int, ServoStats] = {}
        # servos set to status return level 0 answer only PING and READ: don't wait for their writes
        self.silent_writes: set[int] = set()
        self.bus_stats = BusStats()
        self.line = line_for(port)
        # a reply may still arrive (a timeout, a write that waited for nothing, an exchange left
        # half-way): the driver drains the line before this bus's next request
        self.stale = False
        self._baud: int | None = None
        self._decoders: dict = {}
        self._plans: dict = {}
        self._plans_servos: tuple = ()   # the servos the cached plans were made for
        self._timeouts: dict = {}        # (tx, rx, answering, allowances, baud) -> an exchange's wait

    @classmethod
    def open(cls, url: str, baud: int = 1_000_000, servos: dict[int, Model] | None = None, **kw) -> "FeetechBus":
        try:
            # a device path (not a pyserial URL) is locked, so a CLI tool cannot fight the service for it
            extra = {} if "://" in url else {"exclusive": True}
            port = serial.serial_for_url(url, baudrate=baud, timeout=0.01, **extra)
        except (serial.SerialException, ValueError, OSError) as e:
            raise BusError(f"cannot open {url}: {e}") from None
        return cls(port, servos, name=kw.pop("name", url), **kw)

    def close(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass

    def fence(self) -> None:
        """Nothing more from this bus object, ever: its next send or read blocks its caller for good
        (the watchdog takes the port over from a stuck loop thread with bus objects of its own)."""
        if not isinstance(self.line, FencedLine):
            self.line = FencedLine(self.line)

    # -- helpers -------------------------------------------------------------------------------------
    @property
    def baud(self) -> int:
        if self._baud is None:  # pyserial's property is a Python call chain: read it once per change
            self._baud = int(self.port.baudrate)
        return self._baud

    def set_baud(self, baud: int) -> None:
        self.port.baudrate = baud
        self._baud = None

    def stat(self, servo_id: int) -> ServoStats:
        s = self.stats.get(servo_id)
        if s is None:
            s = self.stats[servo_id] = ServoStats()
        return s

    def model(self, servo_id: int) -> Model:
        try:
            return self.servos[servo_id]
        except KeyError:
            raise KeyError(f"bus {self.name}: servo {servo_id} is not configured") from None

    def register(self, servo_id: int, name: str) -> Register:
        return self.model(servo_id).family.register(name)

    def wire_time_s(self, nbytes: int) -> float:
        return nbytes * 10.0 / self.baud

    def timeout_for(self, tx_bytes: int, rx_bytes: int) -> float:
        return self.wire_time_s(tx_bytes + rx_bytes) + self.reply_allowance_s

    def extra_allowance(self, answering: int) -> float:
        """What an exchange that ``answering`` servos reply to waits beyond ``timeout_for``: the measured
        sync-read allowance less the single-read one (0 for one servo, or before it was measured)."""
        a = self.sync_reply_allowance_s
        return max(0.0, a - self.reply_allowance_s) if a is not None and answering > 1 else 0.0

    def account(self, servo_id: int, frame: protocol.Frame | None, corrupt: bool, retry: bool) -> None:
        """One attempt at ``servo_id`` in its statistics: answered (``frame``), corrupted or timed out."""
        s = self.stats.get(servo_id)
        if s is None:
            s = self.stat(servo_id)
        s.transactions += 1
        if retry:
            s.retries += 1
        if frame is not None:
            s.last_error_bits = frame.code
            s.consecutive_failures = 0
        else:
            s.consecutive_failures += 1
            if corrupt:
                s.checksum_errors += 1
            else:
                s.timeouts += 1

    # -- blocking operations: one exchange on this bus alone -----------------------------------------------
    def run(self, exchange: "Exchange"):
        """Drive one exchange on this bus to its end; its result (its error raised)."""
        return drive((self,), (exchange,))[0]

    def send(self, packet: bytes) -> int:
        return self.run(Send(packet))

    def ping(self, servo_id: int) -> int | None:
        return self.run(Ping(servo_id))

    def broadcast_ping(self, window_s: float | None = None) -> dict[int, int]:
        return self.run(BroadcastPing(window_s))

    def read_raw(self, servo_id: int, address: int, length: int) -> bytes:
        return self.run(ReadRaw(servo_id, address, length))

    def write_raw(self, servo_id: int, address: int, data: bytes, *, reply: bool = True) -> None:
        return self.run(WriteRaw(servo_id, address, data, reply=reply))

    def read(self, servo_id: int, name: str) -> int:
        return self.run(Read(servo_id, name))

    def write(self, servo_id: int, name: str, value: int) -> None:
        return self.run(Write(servo_id, name, value))

    def sync_write(self, name: str, values: dict[int, int]) -> int:
        return self.run(SyncWrite(name, values))

    def read_group(self, names: Iterable[str], ids: Iterable[int] | None = None,
                   extra: dict[int, Iterable[str]] | None = None) -> GroupRead:
        return self.run(ReadGroup(names, ids, extra))

    # -- per-bus caches the exchanges use ---------------------------------------------------------------
    def write_plan(self, name: str, ids: tuple) -> list:
        """[(id, register, big_endian)] of a sync write of ``name`` to ``ids``: the same every tick."""
        self._check_plans()
        key = ("w", name, ids)
        plan = self._plans.get(key)
        if plan is None:
            if len(self._plans) > 64:
                self._plans.clear()
            plan = []
            for servo_id in ids:
                model = self.model(servo_id)  # an unconfigured ID raises here, before anything is cached
                plan.append((servo_id, model.family.register(name), model.family.big_endian))
            self._plans[key] = plan
        return plan

    def read_plan(self, names: tuple, ids: tuple | None, extra: tuple) -> list:
        """Which exchanges a grouped read needs, and a decoder per servo: [((sync, start, length),
        [(id, decode)])]. Cached per distinct request: the tick asks the same few things every time.
        The configured servos can change (an ID change moves one): part of the key."""
        self._check_plans()
        key = (names, ids, extra)
        plans = self._plans.get(key)
        if plans is None:
            if len(self._plans) > 64:
                self._plans.clear()
            plans = self._plans[key] = self._plan(names, ids, extra)
        return plans

    def _check_plans(self) -> None:
        """Forget the cached plans when the configured servos changed (an ID change moves one, a
        caller may set ``servos``): a snapshot of the dict's items, compared in C (identity first; a
        model equal to the one it replaces makes the same plans)."""
        snap = tuple(self.servos.items())
        if snap != self._plans_servos:
            self._plans.clear()
            self._plans_servos = snap

    def exchange_timeout_s(self, tx_bytes: int, rx_bytes: int, answering: int) -> float:
        """``timeout_for(tx, rx) + extra_allowance(answering)``, cached: the tick's exchanges ask the
        same few every time. The allowances and the baud are part of the key (callers set them)."""
        baud = self._baud if self._baud is not None else self.baud
        key = (tx_bytes, rx_bytes, answering, self.reply_allowance_s, self.sync_reply_allowance_s, baud)
        t = self._timeouts.get(key)
        if t is None:
            if len(self._timeouts) > 256:
                self._timeouts.clear()
            t = self._timeouts[key] = self.timeout_for(tx_bytes, rx_bytes) + self.extra_allowance(answering)
        return t

    def _plan(self, names: tuple, ids: tuple | None, extra: tuple):
        """Which exchanges a grouped read needs, and a decoder per servo: [((sync, start, length),
        [(id, decode)])]. Cached per distinct request: the tick asks the same few things every time."""
        ids = list(self.servos) if ids is None else list(ids)
        extra = dict(extra)
        plans: dict[tuple[bool, int, int], list] = {}
        for sid in ids:
            model = self.model(sid)
            wanted = list(names) + [n for n in extra.get(sid, ()) if n not in names]
            regs = [model.family.register(n) for n in wanted]
            start = min(r.address for r in regs)
            length = max(r.address + r.size for r in regs) - start
            plans.setdefault((model.family.supports_sync_read, start, length), []).append(
                (sid, self._decoder(regs, model.family.big_endian, start, length)))
        return list(plans.items())

    def _decoder(self, regs: list[Register], big_endian: bool, start: int, length: int):
        """One struct unpack of the reply's data into {register name: value}, sign-magnitude applied."""
        key = (tuple(r.name for r in regs), big_endian, start, length)
        fn = self._decoders.get(key)
        if fn is not None:
            return fn
        codes = {1: "B", 2: "H", 4: "I"}
        order = sorted(regs, key=lambda r: r.address)
        overlap = any(b.address < a.address + a.size for a, b in zip(order, order[1:]))
        if overlap or any(r.size not in codes for r in regs):
            def fn(params, regs=regs, big=big_endian):  # an unusual layout: the general decoder
                return {r.name: decode_register(r, big, params[r.address - start:r.address - start + r.size])
                        for r in regs}
        else:
            fmt, pos = ">" if big_endian else "<", start
            for r in order:
                fmt += "x" * (r.address - pos) + codes[r.size]
                pos = r.address + r.size
            fmt += "x" * (start + length - pos)
            unpack = struct.Struct(fmt).unpack
            names = tuple(r.name for r in order)
            signed = [(i, (1 << r.sign_bit) - 1, 1 << r.sign_bit) for i, r in enumerate(order)
                      if r.sign_bit is not None]

            def fn(params, unpack=unpack, names=names, signed=signed):
                raw = unpack(params)
                if not signed:
                    return dict(zip(names, raw))
                raw = list(raw)
                for i, mag, sign in signed:
                    v = raw[i]
                    raw[i] = -(v & mag) if v & sign else v & mag
                return dict(zip(names, raw))
        self._decoders[key] = fn
        return fn


# -- exchanges: each operation once, as steps -----------------------------------------------------------------
class Exchange:
    """An operation on one bus, built without I/O. ``steps(bus)`` is a generator that yields ``Step``s
    and receives the bytes that arrived; its return value is the exchange's result. Exchanges hold
    only their arguments: one can be driven any number of times, on any bus."""

    __slots__ = ()

    def steps(self, bus: FeetechBus):
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{s}={getattr(self, s)!r}' for s in self.__slots__)})"


def _transfer(bus: FeetechBus, packet: bytes, expected: dict[int, int]):
    """Send ``packet``; collect status frames from the IDs in ``expected`` (ID -> data length).

    Returns (frames by ID, IDs whose frame failed its checksum). One wait covers the whole expected
    reply. Bytes that turn out not to belong to it (an echo of our request, line noise, a corrupted
    frame) are owed: they are read again, briefly, as long as the line keeps delivering."""
    answering = len(expected)
    want = STATUS_OVERHEAD * answering + sum(expected.values())
    chunk = yield _new_tuple(Step, (packet, want, bus.exchange_timeout_s(len(packet), want, answering)))
    return (yield from _received(bus, packet, expected, want, chunk))


def _received(bus: FeetechBus, packet: bytes, expected: dict[int, int], want: int, chunk: bytes):
    """``_transfer`` from its first reply on: (frames by ID, corrupted IDs), topping up as it says."""
    if len(chunk) == want and not chunk.startswith(packet[:want]):  # an echo shares the checksum rule
        frames = _split(chunk, expected)
        if frames is not None:
            return frames, set()
    sizes = {sid: STATUS_OVERHEAD + n for sid, n in expected.items()}
    stats = bus.bus_stats
    buf = bytearray(chunk)
    frames: dict[int, protocol.Frame] = {}
    corrupt: set[int] = set()
    pos = 0
    for _ in range(4):  # bounded: at most a few top-up reads
        while True:
            r = protocol.parse_frame(buf, pos)
            stats.garbage_bytes += r.garbage
            if r.frame is None and not r.bad_checksum:
                pos += r.consumed  # skip garbage; keep a partial frame
                break
            if r.bad_checksum:
                hdr = pos + r.consumed - 1
                if hdr + 2 < len(buf) and buf[hdr + 2] in expected:
                    corrupt.add(buf[hdr + 2])
                pos += r.consumed
                continue
            pos += r.consumed
            f = r.frame
            if f.raw == packet:
                stats.echoes += 1
            elif f.servo_id in expected and f.servo_id not in frames:
                frames[f.servo_id] = f
        short_read = len(chunk) < want
        owed = sum(sizes[sid] for sid in expected if sid not in frames) - (len(buf) - pos)
        if short_read or owed <= 0 or len(frames) == len(expected):
            break
        want = owed
        chunk = yield Step(b"", owed, bus.timeout_for(0, owed) + bus.reply_allowance_s / 2)
        buf += chunk
    return frames, corrupt - set(frames)


def _split(data: bytes, expected: dict[int, int]) -> dict[int, protocol.Frame] | None:
    """The usual reply, cut without searching: exactly the expected frames, in request order, each
    checksum good. None for anything else (an echo, noise, a missing or corrupted frame): the general
    parser then resynchronises."""
    frames = {}
    pos = 0
    for sid, n in expected.items():
        end = pos + STATUS_OVERHEAD + n
        if data[pos] != 0xFF or data[pos + 1] != 0xFF or data[pos + 2] != sid or data[pos + 3] != n + 2 \
                or (~sum(data[pos + 2:end - 1])) & 0xFF != data[end - 1]:
            return None
        frames[sid] = _new_tuple(_Frame, (sid, data[pos + 4], data[pos + 5:end - 1], data[pos:end]))
        pos = end
    return frames


def _transaction(bus: FeetechBus, servo_id: int, packet: bytes, data_len: int):
    """A single-servo request with bounded retries; raises ServoTimeout after the last one.

    ``_transfer`` written out for one servo: the usual whole, good reply is taken here (one generator
    frame less per exchange); anything else goes the general way (``_received``) from the same bytes."""
    expected = {servo_id: data_len}
    want = STATUS_OVERHEAD + data_len
    corrupt: set[int] = set()
    for attempt in range(bus.retries + 1):
        chunk = yield _new_tuple(Step, (packet, want, bus.exchange_timeout_s(len(packet), want, 1)))
        end = want - 1
        if len(chunk) == want and chunk[0] == 0xFF and chunk[1] == 0xFF and chunk[2] == servo_id \
                and chunk[3] == data_len + 2 and (~sum(chunk[2:end])) & 0xFF == chunk[end] \
                and not chunk.startswith(packet[:want]):
            frame = _new_tuple(_Frame, (servo_id, chunk[4], chunk[5:end], chunk))   # what _split makes
        else:
            frames, corrupt = yield from _received(bus, packet, expected, want, chunk)
            frame = frames.get(servo_id)
        bus.account(servo_id, frame, servo_id in corrupt, attempt > 0)
        if frame is not None and len(frame.params) == data_len:
            return frame
    what = "corrupted reply" if corrupt else "no reply"
    raise ServoTimeout(f"{what} after {bus.retries + 1} attempt(s) on bus {bus.name}",
                       servo_id=servo_id, sent=packet)


class Send(Exchange):
    """Put ``packet`` on the line and wait for nothing (broadcasts, ACTION). Returns the bytes sent."""

    __slots__ = ("packet",)

    def __init__(self, packet: bytes):
        self.packet = bytes(packet)

    def steps(self, bus):
        yield Step(self.packet)
        return len(self.packet)


class Listen(Exchange):
    """Wait up to ``timeout_s`` for ``nbytes`` without sending; returns what came (bytes already there
    when the deadline passes count)."""

    __slots__ = ("nbytes", "timeout_s")

    def __init__(self, nbytes: int, timeout_s: float):
        self.nbytes, self.timeout_s = nbytes, timeout_s

    def steps(self, bus):
        return (yield Step(b"", self.nbytes, self.timeout_s))


class Transfer(Exchange):
    """Send ``packet`` once (no retries, no statistics); collect the status frames of the IDs in
    ``expected`` (ID -> data length). Returns (frames by ID, IDs whose reply failed its checksum)."""

    __slots__ = ("packet", "expected")

    def __init__(self, packet: bytes, expected: dict[int, int]):
        self.packet, self.expected = bytes(packet), dict(expected)

    def steps(self, bus):
        return (yield from _transfer(bus, self.packet, self.expected))


class Transaction(Exchange):
    """A single-servo request (any instruction) with the bus's retries; returns the status frame,
    raises ServoTimeout after the last attempt."""

    __slots__ = ("servo_id", "packet", "data_len")

    def __init__(self, servo_id: int, packet: bytes, data_len: int):
        self.servo_id, self.packet, self.data_len = servo_id, bytes(packet), data_len

    def steps(self, bus):
        return (yield from _transaction(bus, self.servo_id, self.packet, self.data_len))


class Ping(Exchange):
    """PING; returns the status error byte, or None when nothing answers (no retries: a scan wants speed)."""

    __slots__ = ("servo_id",)

    def __init__(self, servo_id: int):
        self.servo_id = servo_id

    def steps(self, bus):
        sid = self.servo_id
        frames, corrupt = yield from _transfer(bus, protocol.ping(sid), {sid: 0})
        frame = frames.get(sid)
        bus.account(sid, frame, sid in corrupt, False)
        return None if frame is None else frame.code


class BroadcastPing(Exchange):
    """Broadcast PING (STS firmware answers, SCS does not): {ID: error byte}."""

    __slots__ = ("window_s",)

    def __init__(self, window_s: float | None = None):
        self.window_s = window_s

    def steps(self, bus):
        packet = protocol.ping(BROADCAST_ID)
        window = self.window_s if self.window_s is not None else \
            bus.timeout_for(len(packet), 6) + 254 * 0.00012
        buf = yield Step(packet, 6 * 254, window)
        found: dict[int, int] = {}
        pos = 0
        while True:
            r = protocol.parse_frame(buf, pos)
            if r.frame is None and not r.bad_checksum:
                break
            pos += r.consumed
            if r.frame is not None and r.frame.raw != packet:
                found[r.frame.servo_id] = r.frame.code
        return found


class ReadRaw(Exchange):
    """READ ``length`` bytes from ``address``; returns them (ServoTimeout after the retries)."""

    __slots__ = ("servo_id", "address", "length")

    def __init__(self, servo_id: int, address: int, length: int):
        self.servo_id, self.address, self.length = servo_id, address, length

    def steps(self, bus):
        sid = self.servo_id
        frame = yield from _transaction(bus, sid, protocol.read(sid, self.address, self.length), self.length)
        return frame.params


def _write_raw(bus: FeetechBus, servo_id: int, address: int, data: bytes, reply: bool = True):
    packet = protocol.write(servo_id, address, data)
    if servo_id == BROADCAST_ID or not reply or servo_id in bus.silent_writes:
        yield Step(packet)
        return
    yield from _transaction(bus, servo_id, packet, 0)


class WriteRaw(Exchange):
    """WRITE; ``reply=False`` for broadcast or status-return-level 0 (nothing to wait for)."""

    __slots__ = ("servo_id", "address", "data", "reply")

    def __init__(self, servo_id: int, address: int, data: bytes, *, reply: bool = True):
        self.servo_id, self.address, self.data, self.reply = servo_id, address, bytes(data), reply

    def steps(self, bus):
        yield from _write_raw(bus, self.servo_id, self.address, self.data, self.reply)


class Read(Exchange):
    """One register by name, decoded in the servo's byte order and sign convention."""

    __slots__ = ("servo_id", "name")

    def __init__(self, servo_id: int, name: str):
        self.servo_id, self.name = servo_id, name

    def steps(self, bus):
        sid = self.servo_id
        model = bus.model(sid)
        reg = model.family.register(self.name)
        frame = yield from _transaction(bus, sid, protocol.read(sid, reg.address, reg.size), reg.size)
        return decode_register(reg, model.family.big_endian, frame.params)


class Write(Exchange):
    """Write one register by name. EEPROM registers are unlocked for the write and always re-locked.

    Writing ``id`` re-locks on the new ID (the servo answers from its new ID at once); writing
    ``baud_rate`` moves the port to the new baud; ``status_return_level`` 0 makes later writes to that
    servo wait for nothing."""

    __slots__ = ("servo_id", "name", "value")

    def __init__(self, servo_id: int, name: str, value: int):
        self.servo_id, self.name, self.value = servo_id, name, value

    def steps(self, bus):
        servo_id, name, value = self.servo_id, self.name, self.value
        model = bus.model(servo_id)
        reg = model.family.register(name)
        data = encode_register(reg, model.family.big_endian, value)
        if reg.area not in (EEPROM, FACTORY):
            yield from _write_raw(bus, servo_id, reg.address, data)
            return
        lock = model.family.register("lock")
        yield from _write_raw(bus, servo_id, lock.address, b"\x00")
        new_id = servo_id
        unconfirmed = False
        error = None
        try:
            if name == "id":
                target = int(value)
                # the reply comes from the new ID (or, if the write did not take, from the old one)
                buf = yield Step(protocol.write(servo_id, reg.address, data), STATUS_OVERHEAD,
                                 bus.timeout_for(9, STATUS_OVERHEAD))
                r = protocol.parse_frame(buf)
                answered = r.frame is not None and r.frame.servo_id == target
                # if the reply was lost, the new ID must answer a PING
                if answered or (yield from Ping(target).steps(bus)) is not None:
                    new_id = target
                    if target != servo_id and servo_id in bus.servos:
                        bus.servos[target] = bus.servos.pop(servo_id)
                else:
                    unconfirmed = True  # still the old ID: re-lock it there, then report
            elif name == "baud_rate":
                yield from _write_raw(bus, servo_id, reg.address, data)
                bus.set_baud(BAUD_CODES[int(value)])
            else:
                yield from _write_raw(bus, servo_id, reg.address, data)
                if name == "status_return_level":
                    (bus.silent_writes.add if int(value) == 0 else bus.silent_writes.discard)(servo_id)
        except Exception as e:  # the re-lock goes out whatever happened (an interrupt stops everything)
            error = e
        yield from _write_raw(bus, new_id, lock.address, b"\x01")
        if error is not None:
            raise error
        if unconfirmed:
            raise ServoTimeout(f"ID change to {value} not confirmed; the servo keeps ID {servo_id}",
                               servo_id=servo_id)


class SyncWrite(Exchange):
    """One SYNC_WRITE per register address (one packet for goal_position on a mixed bus). Values are
    encoded per servo: byte order and sign convention of that servo's family. Returns the bytes sent."""

    __slots__ = ("name", "values")

    def __init__(self, name: str, values: dict[int, int]):
        self.name, self.values = name, values

    def steps(self, bus):
        values = self.values
        sent = 0
        for (address, size), members in _write_groups(bus, self.name, tuple(values)):
            params = bytearray((address, size))
            for servo_id, reg, big, order, limit in members:
                v = values[servo_id]
                # a plain in-range int is its own magnitude and fits (the usual goal counts); anything
                # else (negative, numpy, out of range) takes the general encoder and its errors
                data = v.to_bytes(size, order) if type(v) is int and 0 <= v < limit else \
                    encode_register(reg, big, v)
                if len(data) != size:
                    raise ProtocolError(f"sync write data for ID {servo_id} is {len(data)} bytes, expected {size}")
                params.append(servo_id)
                params += data
            packet = protocol.build_packet(BROADCAST_ID, protocol.Instruction.SYNC_WRITE, bytes(params))
            yield Step(packet)
            sent += len(packet)
        return sent


def _write_groups(bus: FeetechBus, name: str, ids: tuple) -> list:
    """``write_plan`` grouped by register address, in first-seen order, with each servo's byte order
    and the bound below which a value needs no sign-magnitude work: [((address, size), [(id, register,
    big_endian, order, limit)])]. Cached with the bus's plans."""
    plan = bus.write_plan(name, ids)
    key = ("wg", name, ids)
    groups = bus._plans.get(key)
    if groups is None:
        by_address: dict[tuple[int, int], list] = {}
        for servo_id, reg, big in plan:
            limit = 1 << (reg.sign_bit if reg.sign_bit is not None else 8 * reg.size)
            by_address.setdefault((reg.address, reg.size), []).append(
                (servo_id, reg, big, "big" if big else "little", limit))
        groups = bus._plans[key] = list(by_address.items())
    return groups


class ReadGroup(Exchange):
    """Contiguous registers ``names`` from every servo in ``ids`` (default: all configured); a GroupRead.

    STS servos share one SYNC_READ; SCS servos get one READ each. Missing replies are retried
    individually (bounded), the good replies kept. ``extra`` widens the read of given IDs by more
    registers (for a servo read on its own this costs only the extra bytes, no extra round trip)."""

    __slots__ = ("names", "ids", "extra")

    def __init__(self, names: Iterable[str], ids: Iterable[int] | None = None,
                 extra: dict[int, Iterable[str]] | None = None):
        self.names = tuple(names)
        self.ids = None if ids is None else tuple(ids)
        self.extra = tuple((k, tuple(v)) for k, v in extra.items()) if extra else ()

    def steps(self, bus):
        result = GroupRead()
        values, error_bits, missing = result.values, result.error_bits, result.missing
        for (sync, start, length), group in bus.read_plan(self.names, self.ids, self.extra):
            if sync:
                got = yield from _sync_read(bus, start, length, [sid for sid, _ in group])
            else:
                got = {}
                for sid, _ in group:
                    try:
                        got[sid] = yield from _transaction(bus, sid, protocol.read(sid, start, length), length)
                    except ServoTimeout:
                        pass
            for sid, decode in group:
                frame = got.get(sid)
                if frame is None:
                    missing.append(sid)
                    continue
                values[sid] = decode(frame.params)
                error_bits[sid] = frame.code
        return result


def _sync_read(bus: FeetechBus, start: int, length: int, ids: list[int]):
    got: dict[int, protocol.Frame] = {}
    pending = list(ids)
    for attempt in range(bus.retries + 1):
        packet = protocol.sync_read(start, length, pending)
        frames, corrupt = yield from _transfer(bus, packet, {sid: length for sid in pending})
        for sid in pending:
            f = frames.get(sid)
            ok = f is not None and len(f.params) == length
            bus.account(sid, f if ok else None, sid in corrupt, attempt > 0)
            if ok:
                got[sid] = f
        pending = [sid for sid in pending if sid not in got]
        if not pending:
            break
    return got


# -- the driver ----------------------------------------------------------------------------------------------
class _Job:
    __slots__ = ("i", "bus", "steps", "want", "buf", "deadline", "failed")

    def __init__(self, i, bus, steps):
        self.i, self.bus, self.steps = i, bus, steps
        self.want, self.buf, self.deadline, self.failed = 0, b"", 0, None

    @property
    def line(self):
        """The bus's line now, never the one the exchange started on: a fence (the watchdog's, from its
        thread) stops the exchange in flight at its next send, wait or read."""
        return self.bus.line


class _FdWait:
    """Every waiting job's file descriptor in one ``poll``, on the wall clock."""

    now_ns = staticmethod(time.monotonic_ns)

    def __init__(self, jobs):
        self.poll = None
        self.fds: dict[int, _Job] = {}   # the registered fds and their jobs

    def wait(self, waiting: list[_Job]) -> None:
        poll = self.poll
        if poll is None:
            poll = self.poll = select.poll()
        fds = self.fds
        deadline = None
        changed = len(fds) != len(waiting)
        for j in waiting:
            if not changed and fds.get(j.line.fd) is not j:
                changed = True
            if deadline is None or j.deadline < deadline:
                deadline = j.deadline
        if changed:
            new = {j.line.fd: j for j in waiting}
            for fd in fds.keys() - new.keys():  # a finished job's port: late bytes must not wake us
                poll.unregister(fd)
            for fd in new.keys() - fds.keys():
                poll.register(fd, select.POLLIN)
            fds = self.fds = new
        left = deadline - time.monotonic_ns()
        ready = poll.poll(left // 1_000_000 + 1) if left > 0 else poll.poll(0)  # ms, rounded up
        for fd, _ in ready:
            j = fds[fd]
            if j.line.__class__ is FencedLine:   # fenced during the poll: the fd's bytes are the shadow's
                j.line.take(0)                   # parks for good
            try:
                chunk = os.read(fd, j.want - len(j.buf))
            except BlockingIOError:
                continue
            except OSError as e:
                j.failed = _port_error(j.bus.name, "read", e)
                continue
            if not chunk:
                j.failed = _port_error(j.bus.name, "read", "port closed")
                continue
            j.buf += chunk


class _ModelledWait:
    """Ports that model their replies' arrival on one clock: sleep that clock to the first moment a
    waiting job is complete or due, then take what has arrived."""

    def __init__(self, jobs):
        clocks = {id(j.line.clock): j.line.clock for j in jobs}
        if len(clocks) != 1:
            raise ValueError("drive: modelled ports on different clocks")
        self.clock = next(iter(clocks.values()))

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def wait(self, waiting: list[_Job]) -> None:
        t = None
        for j in waiting:
            due = j.deadline
            ready = j.line.ready_ns(j.want - len(j.buf))
            if ready is not None and ready < due:
                due = ready
            t = due if t is None or due < t else t
        self.clock.sleep_until_ns(t)
        for j in waiting:
            try:
                j.buf += j.line.take(j.want - len(j.buf))
            except (serial.SerialException, OSError) as e:
                j.failed = _port_error(j.bus.name, "read", e)


class _PortWait:
    """Other pyserial ports: look at what has arrived, sleep a little, until a job is complete or due."""

    def __init__(self, jobs):
        pass

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()

    def wait(self, waiting: list[_Job]) -> None:
        while True:
            progress = False
            for j in waiting:
                try:
                    chunk = j.line.take(j.want - len(j.buf))
                except (serial.SerialException, OSError) as e:
                    j.failed = _port_error(j.bus.name, "read", e)
                    return
                if chunk:
                    j.buf += chunk
                    progress = progress or len(j.buf) >= j.want
            left = min(j.deadline for j in waiting) - time.monotonic_ns()
            if progress or left <= 0:
                return
            time.sleep(min(left / 1e9, PortLine.POLL_S))


_WAITS = {"fd": _FdWait, "modelled": _ModelledWait, "port": _PortWait}


def _skip_empty_drains(buses: Sequence[FeetechBus]) -> None:
    """The stale lines of fd ports, all looked at with one ``poll(0)``: a line with nothing on it needs
    no drain (its drain would read nothing), so the usual tick (a SYNC_WRITE left each bus stale) costs
    one syscall here instead of one read per bus. A line that has bytes, an error or a hang-up is
    drained as before, before its next request."""
    stale = [b for b in buses if b.stale and isinstance(b.line, FdLine)]
    if not stale:
        return
    p = select.poll()
    for b in stale:
        p.register(b.line.fd, select.POLLIN)
    try:
        ready = {fd for fd, _ in p.poll(0)}
    except OSError:
        return   # the drains run as before and name the failure
    for b in stale:
        if b.line.fd not in ready:
            b.stale = False


def drive(buses: Sequence[FeetechBus], exchanges: Sequence[Exchange], meanwhile=None, *,
          return_bus_errors: bool = False) -> list:
    """Run ``exchanges[i]`` on ``buses[i]``, all at once, from this thread; their results, in order.

    Each exchange sends its first request at once; then ``meanwhile()`` runs (if given: other I/O of
    the tick, e.g. the IMU, done while the servos answer); then the driver waits for whichever reply
    comes first (one ``poll`` over every port on the wall clock; the next modelled arrival on a
    simulated one), hands it to its exchange, and that one sends its next request. The thread wakes
    once per reply, never per bus. At most one exchange per bus; every bus's port of one kind.

    Before a bus's next request, whatever a timeout, an unanswered write or an interrupted exchange left
    on its line is drained (counted in ``garbage_bytes``). A port that fails gets a BusError thrown into
    its exchange; a BusError that leaves an exchange is its result with ``return_bus_errors``, else
    raised. Any other exception of an exchange (or of ``meanwhile``) is raised once every other exchange
    has ended, so no bus is left in the middle of one."""
    n = len(buses)
    if n != len(exchanges):
        raise ValueError("drive: one exchange per bus")
    if len({id(b) for b in buses}) != n:
        raise ValueError("drive: at most one exchange per bus")
    kinds = {b.line.kind for b in buses}
    if len(kinds) > 1:
        raise ValueError(f"drive: ports of one kind at a time, not {sorted(kinds)}")
    kind = kinds.pop() if kinds else None
    if kind == "fd":
        _skip_empty_drains(buses)
    results: list = [None] * n
    errors: list[BaseException] = []
    waiting: list[_Job] = []
    jobs = [_Job(i, bus, ex.steps(bus)) for i, (bus, ex) in enumerate(zip(buses, exchanges))]
    waiter = _WAITS[kind](jobs) if jobs else None
    t0 = waiter.now_ns() if waiter else 0

    def resume(job: _Job, data: bytes | None = None, error: BaseException | None = None) -> None:
        steps, bus = job.steps, job.bus
        while True:
            try:
                if error is not None:
                    step = steps.throw(error)
                    error = None
                elif data is None:
                    step = next(steps)
                else:
                    step = steps.send(data)
            except StopIteration as done:
                results[job.i] = done.value
                return
            except BusError as e:
                if return_bus_errors:
                    results[job.i] = e
                else:
                    errors.append(e)
                return
            except BaseException as e:
                errors.append(e)
                return
            send, want, timeout = step
            if send:
                try:   # bus.line at each use: a fence from another thread takes effect at once
                    if bus.stale:
                        bus.bus_stats.garbage_bytes += bus.line.drain()
                        bus.stale = False
                    bus.line.send(send)
                except (serial.SerialException, OSError) as e:
                    bus.stale = True
                    error = BusError(f"bus {bus.name}: write failed: {e}", sent=send)
                    continue
                bus.bus_stats.bytes_sent += len(send)
            if want <= 0:
                if send:
                    bus.stale = True  # nothing awaited: an echo or a stray reply is drained before the next
                data = b""
                continue
            bus.bus_stats.waits += 1
            job.want, job.buf, job.failed = want, b"", None
            job.deadline = bus.line.now_ns() + int(timeout * 1e9)
            waiting.append(job)
            return

    try:
        for job in jobs:
            resume(job)
        if meanwhile is not None:
            try:
                meanwhile()
            except BaseException as e:  # raised once the buses' exchanges have ended
                errors.append(e)
        while waiting:
            waiter.wait(waiting)
            now = waiter.now_ns()
            for job in list(waiting):
                if job.failed is None and len(job.buf) < job.want:
                    if now < job.deadline:
                        continue
                    try:  # the deadline passed: what is already here still counts
                        job.buf += job.line.take(job.want - len(job.buf))
                    except (serial.SerialException, OSError) as e:
                        job.failed = _port_error(job.bus.name, "read", e)
                waiting.remove(job)
                bus = job.bus
                if job.failed is not None:
                    bus.stale = True  # whatever the line still delivers is not the next exchange's
                    resume(job, error=job.failed)
                    continue
                bus.bus_stats.bytes_received += len(job.buf)
                if len(job.buf) < job.want:
                    bus.stale = True
                resume(job, data=job.buf)
    finally:
        # anything that escaped (KeyboardInterrupt, SystemExit from a signal handler) leaves requests
        # answered on the line: the next exchange on those buses drains them first
        for job in waiting:
            job.bus.stale = True
            job.steps.close()
        if waiter is not None:
            dt = waiter.now_ns() - t0
            for bus in buses:
                bus.bus_stats.drives += 1
                bus.bus_stats.drive_ns += dt
    if errors:
        raise errors[0]
    return results
