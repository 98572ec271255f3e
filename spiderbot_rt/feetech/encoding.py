"""Value encodings of Feetech registers: byte order per family and sign-magnitude fields.

Feetech does not use two's complement: a negative value is ``(1 << sign_bit) | magnitude``. STS positions
and speeds keep the sign in bit 15, the STS homing offset in bit 11, load and PWM in bit 10.
"""

from __future__ import annotations

from .errors import ProtocolError


def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    magnitude = abs(int(value))
    if magnitude >= (1 << sign_bit):
        raise ProtocolError(f"magnitude {magnitude} does not fit below sign bit {sign_bit}")
    return ((1 << sign_bit) | magnitude) if value < 0 else magnitude


def decode_sign_magnitude(raw: int, sign_bit: int) -> int:
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw & (1 << sign_bit) else magnitude


def to_bytes(value: int, size: int, big_endian: bool) -> bytes:
    """Unsigned ``value`` as ``size`` bytes in the family's byte order."""
    if not 0 <= value < (1 << (8 * size)):
        raise ProtocolError(f"value {value} does not fit in {size} byte(s)")
    return int(value).to_bytes(size, "big" if big_endian else "little")


def from_bytes(data: bytes, big_endian: bool) -> int:
    return int.from_bytes(data, "big" if big_endian else "little")


def encode_register(reg, big_endian: bool, value: int) -> bytes:
    """A register value (signed where the register is sign-magnitude) as bytes in the family's order."""
    raw = encode_sign_magnitude(value, reg.sign_bit) if reg.sign_bit is not None else int(value)
    return to_bytes(raw, reg.size, big_endian)


def decode_register(reg, big_endian: bool, data: bytes) -> int:
    raw = from_bytes(data, big_endian)
    return decode_sign_magnitude(raw, reg.sign_bit) if reg.sign_bit is not None else raw
