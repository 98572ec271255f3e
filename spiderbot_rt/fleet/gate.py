"""The one door from the fleet to the control loop: the teleop server's own socket.

A fleet command is a teleop datagram, byte for byte. The link forwards it, unchanged, as a UDP datagram
to the robot's own teleop socket on loopback, so it meets exactly what a datagram from the network meets:
the gate process (size, signature, parse, per-sender sequence and clock window, rate limits), the e-stop
and reset edges, the deadman timeout of ``TeleopServer.latest``. Nothing here validates anything itself,
so the fleet link cannot be a weaker path. The status or NACK the server sends back tells whether the
command was accepted (a NACK's reason goes into the fleet ack). The forwarder's socket is registered
with the server as a fleet source, so the command's source reads ``fleet:<id>`` (a label only).
"""

from __future__ import annotations

import dataclasses
import select
import socket

from ..teleop.wire import decode_reply

REPLY_WAIT_S = 0.05  # the gate and the server answer within a millisecond or two on an idle robot


class TeleopGate:
    def __init__(self, server):
        self.server = server
        host, port = server.address[:2]
        self.target = ("127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host, port)
        family = socket.AF_INET6 if ":" in self.target[0] else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.bind((self.target[0], 0))
        self.sock.setblocking(False)
        self.last_reason: str | None = None   # the newest NACK's reason (None: accepted or no reply)
        server.fleet_sources.add(tuple(self.sock.getsockname()[:2]))

    def submit(self, payload: bytes, key_expr: str) -> bool:
        """Forward ``payload``; True when the server's reply says it was accepted (a status with our
        sequence), False on a NACK (its reason in ``last_reason``) or no reply (an unsigned datagram gets
        none)."""
        self.last_reason = None
        while True:  # drop replies that came too late for an earlier command
            try:
                self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
        try:
            self.sock.sendto(payload, self.target)
        except OSError:
            return False
        ready, _, _ = select.select([self.sock], [], [], REPLY_WAIT_S)
        if not ready:
            return False
        try:
            reply = decode_reply(self.sock.recv(65536), self.server.key)
        except OSError:
            return False
        if reply and reply.get("type") == "nack":
            self.last_reason = str(reply.get("reason"))[:32]
        return bool(reply) and reply.get("type") == "status"

    def close(self) -> None:
        self.server.fleet_sources.discard(tuple(self.sock.getsockname()[:2]))
        self.sock.close()


def validation_only_server(teleop_cfg, timeout_s: float, *, fallback, clock_ns, robot: str = "spiderbot"):
    """A teleop server for a robot whose UDP teleop is off but whose fleet commands are on: the same
    validation and latch, its socket bound to an ephemeral loopback port that only the fleet link uses."""
    from ..teleop.server import TeleopServer
    cfg = dataclasses.replace(teleop_cfg, bind="127.0.0.1", port=0)
    return TeleopServer(cfg, timeout_s, fallback=fallback, clock_ns=clock_ns, robot=robot, fleet=True)
