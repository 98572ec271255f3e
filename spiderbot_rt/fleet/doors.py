"""The one door from the fleet to the control loop: the teleop gate's own checks, through a door.

A fleet command is a teleop datagram, byte for byte. The link hands it, unchanged, to the teleop gate
process through the *door* of the zenoh key it came on (a Unix datagram socket per key: ``own`` for
``spiderbot/<name>/cmd``, ``fleet`` for ``spiderbot/fleet/cmd``), so it meets exactly what a datagram
from the network meets: size, signature, parse, role, per-identity sequence and clock window, rate
limits, the e-stop and reset edges, the deadman timeout of ``TeleopServer.latest``.

Before anything is queued this side checks what costs no cryptography: the length, the signature's
shape, and with a key table that the ``kid`` is one of the robot's keys (with a shared key, the HMAC
itself: the daemon holds that key anyway). Each door is a bounded kernel queue; a full one drops (and
the link counts it, per key), and the gate serves the doors round-robin, so junk on the fleet key never
delays the robot's own. Nothing here waits for an answer: each datagram carries a tag, and the gate's
NACK or the server's status comes back through ``server.fleet_reply(tag, reply)``, asynchronously.
Ed25519 verification itself runs in the gate process, off the daemon's interpreter.
"""

from __future__ import annotations

import dataclasses
import hmac
import itertools

from ..teleop.wire import MAC_HEX, KeyTable, sign

DOOR_OF = {"cmd": "own", "fleet": "fleet"}


class TeleopGate:
    def __init__(self, server):
        self.server = server
        self.max_bytes = server.cfg.max_packet_bytes
        self._tags = itertools.count(1)

    def door_for(self, key_expr: str) -> str:
        return "fleet" if str(key_expr).split("/")[1:2] == ["fleet"] else "own"

    def precheck(self, data: bytes) -> str | None:
        """Why ``data`` cannot be an authentic command (a drop reason), or None: no cryptography but a
        shared key's HMAC."""
        if len(data) > self.max_bytes:
            return "too_large"
        key = self.server.key
        if key is None:
            return None
        if isinstance(key, KeyTable):
            if not key.shape_ok(data):
                return "unsigned"
            return None if key.known(data) else "unknown_key"
        if len(data) < MAC_HEX + 2 or data[-MAC_HEX - 1] != 0x0A:
            return "unsigned"
        return None if hmac.compare_digest(sign(key, data[:-MAC_HEX - 1]), data[-MAC_HEX:]) else "bad_hmac"

    def submit(self, data: bytes, door: str, expect=None) -> tuple[int | None, str | None]:
        """``(tag, None)`` once in the door (its answer comes to ``server.fleet_reply``), or ``(None,
        reason)``: refused here ('too_large', 'unsigned', 'unknown_key', 'bad_hmac') or 'queue_full'.
        ``expect(tag)`` is called before the datagram goes in (the answer can come before this returns)
        and ``expect(tag, False)`` when it did not go in."""
        why = self.precheck(data)
        if why is not None:
            return None, why
        tag = next(self._tags)
        if expect is not None:
            expect(tag)
        if not self.server.door_send(door, tag, data):
            if expect is not None:
                expect(tag, False)
            return None, "queue_full"
        return tag, None

    def close(self) -> None:
        pass


def validation_only_server(teleop_cfg, timeout_s: float, *, fallback, clock_ns, robot: str = "spiderbot"):
    """A teleop server for a robot whose UDP teleop is off but whose fleet commands are on: the same
    validation and latch, its socket bound to an ephemeral loopback port (it is the gate's; fleet
    commands come through the doors)."""
    from ..teleop.server import TeleopServer
    cfg = dataclasses.replace(teleop_cfg, bind="127.0.0.1", port=0)
    return TeleopServer(cfg, timeout_s, fallback=fallback, clock_ns=clock_ns, robot=robot, fleet=True)
