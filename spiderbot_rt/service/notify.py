"""sd_notify(3) without a library: single datagrams to the AF_UNIX socket in $NOTIFY_SOCKET
('@' = abstract namespace). READY=1 once the robot is up, STATUS= lines, WATCHDOG=1 from an on-time
loop at half of $WATCHDOG_USEC, STOPPING=1 on the way out. Without $NOTIFY_SOCKET every call is a no-op."""

from __future__ import annotations

import os
import socket


class SdNotifier:
    def __init__(self, environ=None):
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self.address = ("\0" + addr[1:]) if addr.startswith("@") else addr
        self.sock = None
        if self.address:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self.sock.setblocking(False)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        enabled = usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid()))
        self.watchdog_interval_ns = int(usec) * 1000 // 2 if enabled else 0
        self._last_ping = None
        self.sent: list[str] = []

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def notify(self, message: str) -> bool:
        if self.sock is None:
            return False
        try:
            self.sock.sendto(message.encode(), self.address)
            return True
        except OSError:  # systemd gone or socket full: never let notification hurt the loop
            return False

    def ready(self, status: str = "running") -> None:
        self.notify(f"READY=1\nSTATUS={status}")

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def watchdog(self, now_ns: int) -> None:
        """Called by the loop after each on-time tick; pings at half the watchdog interval."""
        if not self.watchdog_interval_ns:
            return
        if self._last_ping is None or now_ns - self._last_ping >= self.watchdog_interval_ns:
            self._last_ping = now_ns
            self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
