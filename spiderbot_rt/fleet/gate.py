"""The one door from the fleet to the control loop: the teleop server's own datagram validation.

A fleet command is a teleop datagram, byte for byte. It is handed, with a pseudo source address naming
the zenoh key it came on, to ``TeleopServer.handle(data, addr)`` -- the function the UDP socket feeds --
so signature, sequence check, rate limit, e-stop latch and the deadman timeout (``TeleopServer.latest``)
are exactly UDP teleop's. This module is kept tiny on purpose: if teleop's entry point changes, only
``submit`` changes.
"""

from __future__ import annotations

import dataclasses


class TeleopGate:
    def __init__(self, server):
        self.server = server

    def submit(self, payload: bytes, key_expr: str) -> bool:
        """True when the command was accepted. The server's status reply to this pseudo address fails
        quietly inside ``handle`` (``zenoh:...`` does not resolve, no lookup leaves the host); the fleet
        link answers on ``spiderbot/<name>/ack`` instead."""
        return self.server.handle(payload, (f"zenoh:{key_expr}", 0))


def validation_only_server(teleop_cfg, timeout_s: float, *, fallback, clock_ns):
    """A teleop server for a robot whose UDP teleop is off but whose fleet commands are on: the same
    validation and latch, its socket bound to an ephemeral loopback port that nothing serves (teleop has
    no socket-less mode today)."""
    from ..teleop.server import TeleopServer
    cfg = dataclasses.replace(teleop_cfg, bind="127.0.0.1", port=0)
    return TeleopServer(cfg, timeout_s, fallback=fallback, clock_ns=clock_ns)
