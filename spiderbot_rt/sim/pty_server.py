"""Serve simulated buses on pseudo-terminals, so any Feetech client (the official SDK, rustypot, a
terminal) can talk to the emulated firmware in real time. One thread per bus."""

from __future__ import annotations

import os
import select
import threading
import tty

from ..timebase import RealClock
from .wire import SimWire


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
            now = self.clock.now_ns()
            due = [b for t, b in pending if t <= now]
            if due:
                pending = [(t, b) for t, b in pending if t > now]
                try:
                    os.write(self.master, bytes(due))
                except OSError:
                    pass
            wait = 0.05 if not pending else max(0.0, (pending[0][0] - self.clock.now_ns()) / 1e9)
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
