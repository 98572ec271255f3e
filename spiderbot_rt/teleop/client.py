"""The operator side: a keyboard teleop that sends at a fixed rate whatever the key events, and a
one-shot sender for scripts. Both show the robot's status replies."""

from __future__ import annotations

import json
import os
import select
import socket
import sys
import time

from .wire import LIMITS, TeleopCommand, encode

STEP = 0.05


class Sender:
    def __init__(self, host: str, port: int, key: bytes | None = None, sender: str = ""):
        self.addr = (host, port)
        self.key = key
        self.sender = sender or f"{socket.gethostname()}-{os.getpid()}"
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.seq = time.time_ns() // 1000  # increases across client restarts
        self.last_status: dict | None = None

    def send(self, **fields) -> None:
        self.seq += 1
        self.sock.sendto(encode(TeleopCommand(self.seq, sender=self.sender, **fields), self.key), self.addr)

    def poll_status(self, timeout: float = 0.0) -> dict | None:
        r, _, _ = select.select([self.sock], [], [], timeout)
        while r:
            try:
                data, _ = self.sock.recvfrom(4096)
                self.last_status = json.loads(data)
            except (OSError, ValueError):
                break
            r, _, _ = select.select([self.sock], [], [], 0)
        return self.last_status


def keyboard(sender: Sender, rate_hz: float = 25.0) -> None:
    """WASD vx/vy, Q/E wz, space stand, x e-stop, r reset, Ctrl-C quit."""
    import termios
    import tty
    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    v = {"vx": 0.0, "vy": 0.0, "wz": 0.0}
    mode, estop, reset = "walk", False, False
    period = 1.0 / rate_hz
    try:
        tty.setcbreak(fd)
        nxt = time.monotonic()
        while True:
            while select.select([sys.stdin], [], [], 0)[0]:
                k = sys.stdin.read(1).lower()
                keys = {"w": ("vx", STEP), "s": ("vx", -STEP), "a": ("vy", STEP), "d": ("vy", -STEP),
                        "q": ("wz", STEP), "e": ("wz", -STEP)}
                if k in keys:
                    axis, dv = keys[k]
                    v[axis] = max(-LIMITS[axis], min(LIMITS[axis], round(v[axis] + dv, 3)))
                    mode = "walk"
                elif k == " ":
                    v = {a: 0.0 for a in v}
                    mode = "stand"
                elif k == "x":
                    estop = True
                elif k == "r":
                    estop, reset = False, True
            sender.send(**v, mode=mode, estop=estop, reset=reset)
            reset = False
            st = sender.poll_status() or {}
            sys.stdout.write(f"\r vx {v['vx']:+.2f} vy {v['vy']:+.2f} wz {v['wz']:+.2f} {mode:5s}"
                             f"{' ESTOP' if estop else ''} | robot {st.get('state', '?')} "
                             f"bat {st.get('battery_v', '?')} V ack {st.get('ack', '-')}      ")
            sys.stdout.flush()
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))
    except KeyboardInterrupt:
        sender.send(mode="stand")
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)
        print()
