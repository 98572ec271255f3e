"""The operator side: a keyboard teleop that sends at a fixed rate whatever the key events (and at once
for an e-stop or a reset), and a sender for scripts. Both read the robot's status replies.

The keyboard is e-stop first: an ``x`` anywhere in a burst of keys (one read: over SSH or tmux several
keys often arrive together) goes out at once as datagrams of its own (``ESTOP_REPEAT`` of them) before
anything else in the burst is looked at; a reset in the same burst is ignored, with a message (a reset
is its own keypress, after the e-stop is out). Hold-to-drive (``hold_s``, on by default): when no key
arrives for that long the command falls back to zero and stand, so a forgotten terminal stops the robot."""

from __future__ import annotations

import os
import re
import select
import socket
import sys
import time

from ..display import num
from .wire import LIMITS, TO_RE, TeleopCommand, decode_reply, encode, printable

STEP = 0.05
LINK_TIMEOUT_S = 1.0
ESTOP_REPEAT = 3        # datagrams for one e-stop keypress: one lost datagram must not matter
HOLD_S = 1.0            # hold-to-drive: zero after this long without a key (> a terminal's repeat delay)
LEGEND = ("keys: w/s forward/back  a/d left/right  q/e turn  space stand  c sit  "
          "x E-STOP  r reset  Ctrl-C quit")


def default_sender_id() -> str:
    """The host name, cut to what the wire format allows for an ``id``."""
    return (re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname()) or "operator")[:32]


class Sender:
    """``robot``: the robot's name, signed into every datagram as ``to`` (the robot refuses any other);
    None: learnt from the first reply that names one (a status, or the NACK of an unaddressed datagram)."""

    def __init__(self, host: str, port: int, key: bytes | None = None, sender: str = "",
                 robot: str | None = None):
        self.addr = (host, port)
        self.key = key
        self.sender = sender or default_sender_id()
        self.robot = robot
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.seq = 0
        self.last_status: dict | None = None
        self.last_nack: dict | None = None
        self.last_reply_s: float | None = None   # time.monotonic() of the newest valid reply
        self.on_reply = None                      # called with every valid reply, in order

    def send(self, **fields) -> int:
        # the sequence number is this host's clock in microseconds (the robot checks it against its own)
        self.seq = max(time.time_ns() // 1000, self.seq + 1)
        cmd = TeleopCommand(self.seq, sender=self.sender, to=self.robot or "", **fields)
        self.sock.sendto(encode(cmd, self.key), self.addr)
        return self.seq

    def poll_status(self, timeout: float = 0.0) -> dict | None:
        """Read every pending reply (waiting up to ``timeout`` for the first); returns the newest status."""
        r, _, _ = select.select([self.sock], [], [], timeout)
        while r:
            try:
                data, _ = self.sock.recvfrom(4096)
            except OSError:
                break
            reply = decode_reply(data, self.key)
            if reply is not None:
                self.last_reply_s = time.monotonic()
                if self.robot is None and isinstance(reply.get("robot"), str) and TO_RE.match(reply["robot"]):
                    self.robot = reply["robot"]
                if self.on_reply is not None:
                    self.on_reply(reply)
                if reply.get("type") == "nack":
                    self.last_nack = reply
                else:
                    self.last_status = reply
            r, _, _ = select.select([self.sock], [], [], 0)
        return self.last_status

    def link_ok(self, now_s: float | None = None) -> bool:
        now_s = time.monotonic() if now_s is None else now_s
        return self.last_reply_s is not None and now_s - self.last_reply_s <= LINK_TIMEOUT_S


class KeyboardState:
    """What the keys have set. E-stop zeroes the command and ignores motion keys until a reset; a reset
    starts from standing still, never from the speed before the e-stop."""

    MOTION = {"w": ("vx", STEP), "s": ("vx", -STEP), "a": ("vy", STEP), "d": ("vy", -STEP),
              "q": ("wz", STEP), "e": ("wz", -STEP)}

    def __init__(self, hold_s: float = 0.0):
        self.v = {"vx": 0.0, "vy": 0.0, "wz": 0.0}
        self.mode = "stand"
        self.estop = False
        self.reset = False
        self.hold_s = hold_s
        self.last_key_s = time.monotonic()
        self.notes: list[str] = []   # messages for the operator (e.g. an ignored reset)

    def held(self, now_s: float | None = None) -> bool:
        """Hold-to-drive: True (and the command zeroed, stand) when no key came for ``hold_s``."""
        now_s = time.monotonic() if now_s is None else now_s
        if self.hold_s > 0 and now_s - self.last_key_s > self.hold_s and \
                (any(self.v.values()) or self.mode == "walk"):
            self.zero()
            self.mode = "stand"
            return True
        return False

    def zero(self) -> None:
        self.v = {a: 0.0 for a in self.v}

    def keys(self, chunk: str, now_s: float | None = None) -> bool:
        """Apply a burst of keys; e-stop first: an x anywhere supersedes every other key of the burst
        (a reset in it is ignored, with a note). Returns True when the burst holds an e-stop or a reset,
        which are sent at once."""
        chunk = chunk.lower()
        self.last_key_s = time.monotonic() if now_s is None else now_s
        if "x" in chunk:
            self.estop, self.reset, self.mode = True, False, "stand"
            self.zero()
            if "r" in chunk:
                self.notes.append("reset ignored: it came in the same burst as the e-stop; press r again")
            return True
        urgent = False
        for k in chunk:
            if k == "r":
                self.estop, self.reset, self.mode = False, True, "stand"
                self.zero()
                urgent = True
            elif self.estop:
                continue  # latched: only a reset is taken
            elif k in self.MOTION:
                axis, dv = self.MOTION[k]
                self.v[axis] = max(-LIMITS[axis], min(LIMITS[axis], round(self.v[axis] + dv, 3)))
                self.mode = "walk"
            elif k == " ":
                self.zero()
                self.mode = "stand"
            elif k == "c":
                self.zero()
                self.mode = "sit"
        return urgent

    def fields(self) -> dict:
        return dict(self.v, mode=self.mode, estop=self.estop, reset=self.reset)


class RobotMismatch(Exception):
    pass


def keyboard(sender: Sender, rate_hz: float = 25.0, *, expect_robot: str | None = None,
             fd: int | None = None, out=None, hold_s: float = HOLD_S) -> None:
    """Drive from the terminal on ``fd`` (stdin): keys are read raw and unbuffered, each burst handled
    as it arrives (an e-stop sent before anything else). Until a status reply names the expected robot
    only stand (zero) is sent; a reply from another robot ends the session (RobotMismatch); a daemon
    restart zeroes the command. ``hold_s``: hold-to-drive (0: keys are sticky)."""
    import termios
    import tty
    fd = sys.stdin.fileno() if fd is None else fd
    out = out or sys.stdout
    old = termios.tcgetattr(fd)
    ks = KeyboardState(hold_s)
    period = 1.0 / rate_hz
    robot = expect_robot
    if robot is not None:
        sender.robot = robot  # datagrams are addressed to it: another robot refuses them itself
    session = None
    out.write(LEGEND + "\r\n")
    out.flush()
    try:
        tty.setcbreak(fd)
        nxt = time.monotonic()
        while True:
            urgent = False
            wait = max(0.0, nxt - time.monotonic())
            while select.select([fd], [], [], wait)[0]:
                chunk = os.read(fd, 256).decode("latin-1")
                if ks.keys(chunk) and ks.estop and "x" in chunk.lower():
                    # e-stop first: datagrams of its own, before anything else of the burst
                    for _ in range(ESTOP_REPEAT):
                        sender.send(**ks.fields())
                    urgent = True
                elif ks.reset:
                    urgent = True
                if not chunk or "\x03" in chunk:
                    raise KeyboardInterrupt
                if urgent:
                    break  # send the e-stop / reset now, not at the next period
                wait = 0.0 if urgent else max(0.0, nxt - time.monotonic())
            st = sender.poll_status() or {}
            if st.get("robot") is not None:
                if robot is None:
                    robot = st["robot"]
                elif st["robot"] != robot:
                    raise RobotMismatch(f"the daemon at {sender.addr[0]}:{sender.addr[1]} is robot "
                                        f"{printable(st['robot'])!r}, not {printable(robot)!r}: not driving it")
                if session is not None and st.get("session") != session:
                    ks.zero()
                    ks.mode = "stand"
                    out.write("\r\ndaemon restarted: command zeroed\r\n")
                session = st.get("session")
            identified = robot is not None and st.get("robot") == robot
            ks.held()
            for note in ks.notes:
                out.write(f"\r\n{note}\r\n")
            ks.notes.clear()
            fields = ks.fields()
            if not identified and not ks.estop:
                fields.update(vx=0.0, vy=0.0, wz=0.0, mode="stand")  # not driving an unknown daemon
            sender.send(**fields)
            ks.reset = False
            if not urgent:
                nxt += period
                if nxt < time.monotonic() - period:
                    nxt = time.monotonic()
            link = "link ok" if sender.link_ok() else "LINK LOST"
            v = ks.v
            out.write(f"\r vx {v['vx']:+.2f} vy {v['vy']:+.2f} wz {v['wz']:+.2f} {ks.mode:5s}"
                      f"{' E-STOP' if ks.estop else ''} | {printable(robot or '?', 32)} "
                      f"{printable(st.get('state') or '-', 16)} bat {num(st.get('battery_v'), '.2f')} V | {link}   ")
            out.flush()
    except KeyboardInterrupt:
        sender.send(mode="stand")
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)
        out.write("\r\n")
        out.flush()
