"""Feetech packet framing, pure and without I/O.

Instruction: ``FF FF ID LEN INST P1..Pn CHK`` with LEN = n + 2.
Status:      ``FF FF ID LEN ERR D1..Dn CHK``.
Checksum:    ``~(ID + LEN + INST/ERR + sum(P)) & 0xFF``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

from .errors import ProtocolError
from .tables import BROADCAST_ID

HEADER = b"\xff\xff"
MAX_PACKET_LEN = 250  # LEN byte ceiling used by Feetech's SDKs


class Instruction(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06  # restore factory EEPROM, keeps the ID
    REBOOT = 0x08
    RESET = 0x0A  # clears status and the multi-turn count
    OFSCAL = 0x0B  # STS >= 3.10: set the present position to the given value (2048 by default)
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83


def checksum(body: bytes | bytearray | memoryview) -> int:
    """Checksum over ID, LEN, INST/ERR and the parameters (everything between header and checksum)."""
    return (~sum(body)) & 0xFF


def build_packet(servo_id: int, code: int, params: bytes = b"") -> bytes:
    if not 0 <= servo_id <= 0xFE:
        raise ProtocolError(f"servo ID {servo_id} outside 0..254")
    length = len(params) + 2
    if length > MAX_PACKET_LEN:
        raise ProtocolError(f"packet LEN {length} exceeds {MAX_PACKET_LEN}")
    body = bytes((servo_id, length, code)) + params
    return HEADER + body + bytes((checksum(body),))


def ping(servo_id: int) -> bytes:
    return build_packet(servo_id, Instruction.PING)


@functools.lru_cache(maxsize=1024)  # the tick asks the same few reads every time; bytes are immutable
def read(servo_id: int, address: int, length: int) -> bytes:
    return build_packet(servo_id, Instruction.READ, bytes((address, length)))


def write(servo_id: int, address: int, data: bytes) -> bytes:
    return build_packet(servo_id, Instruction.WRITE, bytes((address,)) + data)


def reg_write(servo_id: int, address: int, data: bytes) -> bytes:
    return build_packet(servo_id, Instruction.REG_WRITE, bytes((address,)) + data)


def action(servo_id: int = BROADCAST_ID) -> bytes:
    return build_packet(servo_id, Instruction.ACTION)


def sync_read(address: int, length: int, ids: list[int] | tuple[int, ...]) -> bytes:
    return _sync_read(address, length, tuple(ids))


@functools.lru_cache(maxsize=1024)
def _sync_read(address: int, length: int, ids: tuple[int, ...]) -> bytes:
    return build_packet(BROADCAST_ID, Instruction.SYNC_READ, bytes((address, length, *ids)))


def sync_write(address: int, length: int, items: list[tuple[int, bytes]]) -> bytes:
    """``items`` are (servo ID, data) pairs; each data is already in that servo's byte order."""
    params = bytearray((address, length))
    for servo_id, data in items:
        if len(data) != length:
            raise ProtocolError(f"sync write data for ID {servo_id} is {len(data)} bytes, expected {length}")
        params.append(servo_id)
        params += data
    return build_packet(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(params))


def status_packet(servo_id: int, error: int, data: bytes = b"") -> bytes:
    """A status packet as a servo sends it (used by the simulator and by tests)."""
    return build_packet(servo_id, error, data)


class Frame(NamedTuple):
    """One framed packet: for a status packet ``code`` is the error byte, for an instruction the opcode.
    Immutable (a named tuple: the driver makes several a tick, at a quarter of a frozen dataclass's
    price)."""

    servo_id: int
    code: int
    params: bytes
    raw: bytes


@dataclass
class ParseResult:
    frame: Frame | None
    consumed: int           # bytes of the buffer that are settled (frame or garbage)
    bad_checksum: bool = False
    garbage: int = 0        # bytes skipped while resynchronising


def parse_frame(buf: bytes | bytearray, start: int = 0) -> ParseResult:
    """Find the next complete frame in ``buf[start:]``.

    Resynchronises on ``FF FF``: bytes before a header are skipped (counted as garbage). A frame whose
    checksum fails is consumed up to its header + 1 so that a header hidden inside it is still found.
    Returns ``frame=None`` with ``consumed`` up to where more data is needed.
    """
    i = start
    n = len(buf)
    garbage = 0
    while True:
        j = buf.find(HEADER, i)
        if j < 0:
            # keep a trailing 0xFF: it may be the first header byte
            keep = 1 if n > i and buf[n - 1] == 0xFF else 0
            return ParseResult(None, n - keep - start, garbage=garbage + (n - keep - i))
        garbage += j - i
        # a run of FF: the header is the last two
        k = j + 2
        while k < n and buf[k] == 0xFF:
            k += 1
        header_at = k - 2
        garbage += header_at - j
        if k + 2 > n:
            return ParseResult(None, header_at - start, garbage=garbage)
        servo_id = buf[k]
        length = buf[k + 1]
        if length < 2 or length > MAX_PACKET_LEN:
            i = header_at + 1
            garbage += 1
            continue
        end = k + 2 + length  # index after checksum
        if end > n:
            return ParseResult(None, header_at - start, garbage=garbage)
        body = bytes(buf[k:end - 1])
        if checksum(body) != buf[end - 1]:
            return ParseResult(None, header_at + 1 - start, bad_checksum=True, garbage=garbage + 1)
        frame = Frame(servo_id, body[2], body[3:], bytes(buf[header_at:end]))
        return ParseResult(frame, end - start, garbage=garbage)
