"""The subset of MessagePack that MessagePack-RPC needs (nil, bool, int, float, str, bin, array, map),
and RPC framing as arduino-router speaks it: a plain stream of ``[0, id, method, params]`` requests,
``[1, id, error, result]`` responses and ``[2, method, params]`` notifications, no length prefix.
Small enough to carry here instead of a dependency."""

from __future__ import annotations

import struct


from ..errors import SpiderbotError


class MsgpackError(SpiderbotError, ValueError):
    pass


class NeedMore(Exception):
    pass


def pack(obj) -> bytes:
    out = bytearray()
    _pack(obj, out)
    return bytes(out)


def _pack(o, out: bytearray) -> None:
    if o is None:
        out.append(0xC0)
    elif o is True:
        out.append(0xC3)
    elif o is False:
        out.append(0xC2)
    elif isinstance(o, int):
        if 0 <= o < 0x80:
            out.append(o)
        elif -32 <= o < 0:
            out.append(o & 0xFF)
        elif 0 <= o <= 0xFF:
            out += b"\xcc" + struct.pack(">B", o)
        elif 0 <= o <= 0xFFFF:
            out += b"\xcd" + struct.pack(">H", o)
        elif 0 <= o <= 0xFFFFFFFF:
            out += b"\xce" + struct.pack(">I", o)
        elif o >= 0:
            out += b"\xcf" + struct.pack(">Q", o)
        elif o >= -0x80:
            out += b"\xd0" + struct.pack(">b", o)
        elif o >= -0x8000:
            out += b"\xd1" + struct.pack(">h", o)
        elif o >= -0x80000000:
            out += b"\xd2" + struct.pack(">i", o)
        else:
            out += b"\xd3" + struct.pack(">q", o)
    elif isinstance(o, float):
        out += b"\xcb" + struct.pack(">d", o)
    elif isinstance(o, str):
        b = o.encode()
        n = len(b)
        if n < 32:
            out.append(0xA0 | n)
        elif n <= 0xFF:
            out += b"\xd9" + bytes((n,))
        else:
            out += b"\xda" + struct.pack(">H", n)
        out += b
    elif isinstance(o, (bytes, bytearray)):
        n = len(o)
        out += (b"\xc4" + bytes((n,))) if n <= 0xFF else (b"\xc5" + struct.pack(">H", n))
        out += o
    elif isinstance(o, (list, tuple)):
        n = len(o)
        out += bytes((0x90 | n,)) if n < 16 else (b"\xdc" + struct.pack(">H", n))
        for x in o:
            _pack(x, out)
    elif isinstance(o, dict):
        n = len(o)
        out += bytes((0x80 | n,)) if n < 16 else (b"\xde" + struct.pack(">H", n))
        for k, v in o.items():
            _pack(k, out)
            _pack(v, out)
    else:
        raise MsgpackError(f"cannot pack {type(o).__name__}")


def unpack_one(buf: bytes | bytearray, pos: int = 0):
    """Decode one object at ``pos``; returns (object, new position). Raises NeedMore if incomplete."""
    def need(n):
        if pos_ref[0] + n > len(buf):
            raise NeedMore
        s = bytes(buf[pos_ref[0]:pos_ref[0] + n])
        pos_ref[0] += n
        return s

    def obj():
        b = need(1)[0]
        if b < 0x80:
            return b
        if b >= 0xE0:
            return b - 0x100
        if 0x80 <= b <= 0x8F:
            return {obj(): obj() for _ in range(b & 0x0F)}
        if 0x90 <= b <= 0x9F:
            return [obj() for _ in range(b & 0x0F)]
        if 0xA0 <= b <= 0xBF:
            return need(b & 0x1F).decode()
        simple = {0xC0: None, 0xC2: False, 0xC3: True}
        if b in simple:
            return simple[b]
        fixed = {0xCC: ">B", 0xCD: ">H", 0xCE: ">I", 0xCF: ">Q", 0xD0: ">b", 0xD1: ">h", 0xD2: ">i",
                 0xD3: ">q", 0xCA: ">f", 0xCB: ">d"}
        if b in fixed:
            fmt = fixed[b]
            return struct.unpack(fmt, need(struct.calcsize(fmt)))[0]
        if b in (0xC4, 0xD9):
            n = need(1)[0]
            data = need(n)
            return data if b == 0xC4 else data.decode()
        if b in (0xC5, 0xDA):
            n = struct.unpack(">H", need(2))[0]
            data = need(n)
            return data if b == 0xC5 else data.decode()
        if b == 0xDC:
            return [obj() for _ in range(struct.unpack(">H", need(2))[0])]
        if b == 0xDE:
            n = struct.unpack(">H", need(2))[0]
            return {obj(): obj() for _ in range(n)}
        raise MsgpackError(f"unsupported msgpack type byte 0x{b:02X}")

    pos_ref = [pos]
    value = obj()
    return value, pos_ref[0]
