"""The teleop server: its own thread, never blocks the loop. The newest valid packet wins; old and
duplicate sequence numbers are rejected per sender; a command older than the timeout (PX4's 0.5 s
default) reads as stale with zero velocity, and the loop stands; e-stop latches until a reset."""

from __future__ import annotations

import collections
import json
import logging
import socket
import threading
import time
from dataclasses import dataclass

from ..control.loop import Command
from .wire import Reject, TeleopCommand, decode, load_key

log = logging.getLogger("spiderbot.teleop")


@dataclass
class _Accepted:
    cmd: TeleopCommand
    t_ns: int


class TeleopServer:
    def __init__(self, config, timeout_s: float = 0.5, *, fallback=None, clock_ns=time.monotonic_ns):
        self.cfg = config
        self.timeout_ns = int(timeout_s * 1e9)
        self.fallback = fallback
        self.clock_ns = clock_ns
        self.key = load_key(config.key_file) if config.key_file else None
        # loopback unless a key is configured; anything else without a key needs an explicit opt-in
        bind = config.bind or ("0.0.0.0" if self.key is not None else "127.0.0.1")
        if self.key is None and bind not in ("127.0.0.1", "::1", "localhost"):
            if not config.allow_unauthenticated:
                raise PermissionError(f"teleop bind {bind} without a key: set teleop.key_file, or "
                                      "allow_unauthenticated: true to accept anyone on the network")
            log.warning("teleop listening on %s WITHOUT authentication", bind)
        self.sock = socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind, config.port))
        self.sock.settimeout(0.1)
        self.address = self.sock.getsockname()
        self.rejects: collections.Counter = collections.Counter()
        self.accepted = 0
        self._last_seq: dict[str, int] = {}
        self._bucket: dict[str, tuple[float, int]] = {}
        self._latest: _Accepted | None = None
        self._estop = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="teleop", daemon=True)
        self._record = None   # the latest TickRecord, for status replies
        self._session = None

    def start(self) -> "TeleopServer":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        self.sock.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            try:
                self.handle(data, addr)
            except Exception:  # a bug in handling must not take teleop down
                self.rejects["internal"] += 1
                log.exception("teleop: unexpected error handling a datagram")

    def handle(self, data: bytes, addr) -> bool:
        now = self.clock_ns()
        sender = f"{addr[0]}:{addr[1]}"
        if not self._rate_ok(addr[0], now):
            self.rejects["rate"] += 1
            return False
        try:
            cmd = decode(data, self.key, self.cfg.max_packet_bytes, sender)
        except Reject as r:
            self.rejects[r.reason] += 1
            return False
        with self._lock:
            last = self._last_seq.get(cmd.sender)
            if last is not None and cmd.seq <= last:
                self.rejects["old_seq" if cmd.seq < last else "duplicate_seq"] += 1
                return False
            self._last_seq[cmd.sender] = cmd.seq
            if cmd.estop:
                self._estop = True
            elif cmd.reset:
                self._estop = False
            self._latest = _Accepted(cmd, now)
            self.accepted += 1
        self._reply(cmd, addr)
        return True

    def _rate_ok(self, host: str, now: int) -> bool:
        """Token bucket per source host: max_rate_hz sustained, a burst of 10."""
        rate = self.cfg.max_rate_hz
        tokens, t = self._bucket.get(host, (10.0, now))
        tokens = min(10.0, tokens + (now - t) / 1e9 * rate)
        if tokens < 1.0:
            self._bucket[host] = (tokens, now)
            return False
        self._bucket[host] = (tokens - 1.0, now)
        if len(self._bucket) > 1024:
            self._bucket.clear()
        return True

    # -- TickObserver: status replies come from the latest tick record ---------------------------------
    def on_start(self, session) -> None:
        self._session = session

    def on_tick(self, record) -> None:
        self._record = record  # a reference: the reply is built on the server's thread

    def on_stop(self, summary) -> None:
        pass

    def _reply(self, cmd: TeleopCommand, addr) -> None:
        r = getattr(self, "_record", None)
        session = getattr(self, "_session", None)
        status = {"ack": cmd.seq, "estop_latched": self._estop, "state": "INIT", "battery_v": None,
                  "rate_hz": session.rate_hz if session else None, "faults": [], "tick": 0}
        if r is not None:
            status.update(state=r.state, battery_v=round(r.battery_v, 2) if r.battery_v == r.battery_v else None,
                          faults=list(r.faults)[-5:], tick=r.tick)
        try:
            self.sock.sendto(json.dumps(status).encode(), addr)
        except OSError:
            pass

    def latest(self, now_ns: int) -> Command:
        """The command the loop uses this tick (read, never waited for)."""
        with self._lock:
            acc, estop = self._latest, self._estop
        if acc is None:
            if self.fallback is not None:
                c = self.fallback.latest(now_ns)
                return Command(c.vx, c.vy, c.wz, c.mode, estop or c.estop, c.reset, c.source, 0, c.fresh)
            return Command(fresh=False, estop=estop, source="none")
        c = acc.cmd
        fresh = now_ns - acc.t_ns <= self.timeout_ns  # clock_ns and the loop's clock are the same clock
        if not fresh:  # stale: zero velocity, the loop stands
            return Command(0.0, 0.0, 0.0, "stand", estop, False, f"udp:{c.sender}", c.seq, False)
        return Command(c.vx, c.vy, c.wz, c.mode, estop, c.reset and not estop, f"udp:{c.sender}", c.seq, True)
