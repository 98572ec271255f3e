"""Serve simulated buses on pseudo-terminals, so any Feetech client (the official SDK, rustypot, a
terminal) can talk to the emulated firmware in real time. One thread per bus."""

from __future__ import annotations

import os
import select
import threading
import tty

from ..timebase import RealClock
from .wire import SimWire

BURST_GAP_NS = 50_000


class PtyBus:
    def __init__(self, name: str, wire: SimWire, baud: int, clock: RealClock | None = None):
        self.name, self.wire, self.baud = name, wire, baud
        self.clock = clock or RealClock()
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # keep the slave open and raw: no EIO before a client connects
        self.path = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"pty-{name}", daemon=True)

    def start(self) -> "PtyBus":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def _serve(self) -> None:
        pending: list[tuple[int, int]] = []
        while not self._stop.is_set():
            # The adapter forwards a reply as one USB transfer once the line goes quiet, not byte by
            # byte: deliver each burst (bytes closer than BURST_GAP_NS) when its last byte is due.
            burst = 0
            while burst + 1 < len(pending) and pending[burst + 1][0] - pending[burst][0] <= BURST_GAP_NS:
                burst += 1
            now = self.clock.now_ns()
            if pending and pending[burst][0] <= now:
                chunk = bytes(b for _, b in pending[:burst + 1])
                del pending[:burst + 1]
                try:
                    os.write(self.master, chunk)
                except OSError:
                    pass
                continue
            wait = 0.05 if not pending else max(0.0, (pending[burst][0] - now) / 1e9)
            try:
                ready, _, _ = select.select([self.master], [], [], wait)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    continue
                if data:
                    replies, _ = self.wire.transmit(data, self.clock.now_ns(), self.baud)
                    pending.extend(replies)
                    pending.sort()
