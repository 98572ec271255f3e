"""Serve simulated buses on pseudo-terminals, so any Feetech client (the official SDK, rustypot, a
terminal) can talk to the emulated firmware in real time. One thread per bus.

The pty hop itself takes time (a write, the kernel's flush to the other side, a wake-up: 100-200 us
each way on a VM), and it stands in for the USB hop the wire model already charges (``usb_latency_us``
each way). So that a client sees the modelled round trip and not the model plus the pty twice, the
server measures the hop when it starts (``hop_ns``: the lower quartile of a thread woken through a pty)
and sends each reply that much earlier per direction, by at most one modelled USB latency in all.
"""

from __future__ import annotations

import os
import select
import threading
import time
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
        self.hop_ns = 0   # measured in start()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"pty-{name}", daemon=True)

    def start(self) -> "PtyBus":
        self.hop_ns = measure_hop_ns()
        self._thread.start()
        return self

    def _compensation_ns(self) -> int:
        """How much earlier than the model to send a reply: both pty hops, at most one modelled USB
        latency (a start on a loaded machine measures slow hops: the simulator then stays pessimistic)."""
        usb = int(self.wire.timing.usb_latency_us * 1000)
        return min(2 * self.hop_ns, usb)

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
                    early = self._compensation_ns()
                    pending.extend((t - early, b) for t, b in replies)
                    pending.sort()


def measure_hop_ns(samples: int = 21) -> int:
    """One pty hop as this machine performs it: a byte written on one side until a thread waiting on
    the other side has it (the lower quartile over ``samples``: a busy moment only makes hops slower)."""
    import statistics
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        times: list[int] = []
        sent = [0]

        def waiter():
            for _ in range(samples):
                select.select([master], [], [], 1.0)
                times.append(time.monotonic_ns() - sent[0])
                os.read(master, 64)
        t = threading.Thread(target=waiter, daemon=True)
        t.start()
        for i in range(samples):
            time.sleep(0.002)           # the waiter is asleep in select, as a server between requests
            sent[0] = time.monotonic_ns()
            os.write(slave, b"\x00")
            while len(times) <= i and t.is_alive():
                time.sleep(0.0005)
        t.join(timeout=2)
        return int(statistics.quantiles(times, n=4)[0]) if len(times) >= 4 else 0
    finally:
        os.close(master)
        os.close(slave)
