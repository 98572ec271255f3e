"""Typed errors that carry the servo ID and the packet that was sent (python-can style)."""

from __future__ import annotations


from ..errors import SpiderbotError


class FeetechError(SpiderbotError):
    """Base class for every servo-bus error."""

    def __init__(self, message: str, servo_id: int | None = None, sent: bytes | None = None):
        super().__init__(message)
        self.servo_id = servo_id
        self.sent = sent

    def __str__(self) -> str:
        msg = super().__str__()
        if self.servo_id is not None:
            msg = f"servo {self.servo_id}: {msg}"
        return msg


class ProtocolError(FeetechError):
    """A malformed packet, or a request that the protocol cannot express."""


class ServoTimeout(FeetechError, TimeoutError):
    """No (complete) status packet arrived before the deadline derived from baud and packet length."""


class BusError(FeetechError):
    """The port itself failed (unplugged adapter, I/O error)."""
