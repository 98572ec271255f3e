"""The operator's side of the fleet: a live view of every robot seen (liveliness + status) and a
commander that publishes signed teleop datagrams to some robots or to all of them."""

from __future__ import annotations

import collections
import json
import os
import re
import socket
import threading
import time

from . import FLEET_CMD, PREFIX, key, name_of

_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")   # a robot's name (fleet.name); not a wildcard chunk


class FleetView:
    """Subscribes to every robot's liveliness token, status, events and acks."""

    def __init__(self, session):
        self.session = session
        self._lock = threading.Lock()
        self.alive: dict[str, float] = {}        # name -> monotonic time the token appeared
        self.gone: dict[str, float] = {}         # name -> monotonic time the token went away
        self.status: dict[str, tuple[dict, float]] = {}   # name -> (status, monotonic receive time)
        self.events: collections.deque = collections.deque(maxlen=4096)  # (recv_ns wall, event)
        self.acks: collections.deque = collections.deque(maxlen=4096)
        self.forged = 0   # events/acks whose payload named another robot than their key: dropped
        self._changed = threading.Condition(self._lock)
        self._subs = [
            session.liveliness().declare_subscriber(f"{PREFIX}/*/alive", self._on_alive, history=True),
            session.declare_subscriber(f"{PREFIX}/*/status", self._on_status),
            session.declare_subscriber(f"{PREFIX}/*/event", self._on_event),
            session.declare_subscriber(f"{PREFIX}/*/ack", self._on_ack),
        ]

    def _on_alive(self, sample) -> None:
        import zenoh
        name, now = name_of(sample.key_expr), time.monotonic()
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive[name] = now
                self.gone.pop(name, None)
            else:
                self.alive.pop(name, None)
                self.gone[name] = now
            self._changed.notify_all()

    @staticmethod
    def _json(sample):
        try:
            return json.loads(sample.payload.to_bytes())
        except ValueError:
            return None

    def _on_status(self, sample) -> None:
        st = self._json(sample)
        if isinstance(st, dict):
            with self._changed:
                self.status[name_of(sample.key_expr)] = (st, time.monotonic())
                self._changed.notify_all()

    def _from_key(self, sample) -> dict | None:
        """An event or ack, its ``robot`` the name in the key it came on (``spiderbot/<name>/...``): the
        router's ACL decides who may publish on that key, nobody checks the payload. A payload naming
        another robot is dropped and counted (``forged``); so is a key that names no robot (``*``)."""
        obj = self._json(sample)
        name = name_of(sample.key_expr)
        if not isinstance(obj, dict) or not _NAME.fullmatch(name) or name == "fleet":  # a wildcard key too
            return None
        if obj.get("robot", name) != name:
            with self._lock:
                self.forged += 1
            return None
        obj["robot"] = name
        return obj

    def _on_event(self, sample) -> None:
        ev = self._from_key(sample)
        if ev is not None:
            with self._changed:
                self.events.append((time.time_ns(), ev))
                self._changed.notify_all()

    def _on_ack(self, sample) -> None:
        ack = self._from_key(sample)
        if ack is not None:
            with self._changed:
                self.acks.append((time.time_ns(), ack))
                self._changed.notify_all()

    def wait(self, predicate, timeout: float) -> bool:
        """Wait until ``predicate(view)`` is true (re-checked on every update)."""
        end = time.monotonic() + timeout
        with self._changed:
            while not predicate(self):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.1))
            return True

    def rows(self) -> list[dict]:
        """One row per robot seen: alive ones first, then those whose token went away."""
        now = time.monotonic()
        with self._lock:
            names = sorted(set(self.alive) | set(self.gone) | set(self.status))
            out = []
            for n in names:
                st, t = self.status.get(n, ({}, None))
                out.append({"robot": n, "alive": n in self.alive, "state": st.get("state"),
                            "battery_v": st.get("battery_v"), "rate_hz": st.get("rate_hz"),
                            "faults": st.get("faults", []), "command": (st.get("command") or {}).get("source"),
                            "software_version": st.get("software_version"),
                            "last_seen_s": None if t is None else round(now - t, 2)})
        out.sort(key=lambda r: (not r["alive"], r["robot"]))
        return out

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass


class Commander:
    """Signed teleop datagrams over zenoh: to ``spiderbot/<name>/cmd`` or ``spiderbot/fleet/cmd``. Each
    datagram names its robot inside what is signed (``"to": "<name>"``, or ``"*"`` for the fleet key), so
    one signed for robot a is refused by robot b."""

    def __init__(self, session, key_bytes: bytes | None, sender: str = ""):
        self.session = session
        self.key = key_bytes
        self.sender = sender or f"{socket.gethostname()}-fleet-{os.getpid()}"
        self.seq = time.time_ns() // 1000  # increases across restarts, like the UDP client

    def payload(self, to: str, **fields) -> bytes:
        from ..teleop.wire import TeleopCommand, encode
        self.seq += 1
        return encode(TeleopCommand(self.seq, sender=self.sender, to=to, **fields), self.key)

    def send(self, robots: list[str] | None, **fields) -> list[str]:
        """To each named robot, or (``robots`` None) once to the whole fleet; returns the keys used."""
        import zenoh
        from ..teleop.wire import ALL_ROBOTS
        targets = [(FLEET_CMD, ALL_ROBOTS)] if robots is None else [(key(r, "cmd"), r) for r in robots]
        keys = [k for k, _ in targets]
        urgent = fields.get("estop", False)
        for k, to in targets:
            self.session.put(k, self.payload(to, **fields),
                             priority=zenoh.Priority.REAL_TIME if urgent else zenoh.Priority.INTERACTIVE_HIGH,
                             congestion_control=zenoh.CongestionControl.BLOCK if urgent else None,
                             express=True)
        return keys
