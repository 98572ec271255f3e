"""A tick record as one compact bytes blob, for the MCAP writer process (``logs.writer_process``).

``pack(item)`` runs on the control loop's thread: it reads the record's fields into a tuple of plain
values (arrays as ``dtype, shape, tobytes()``) and ``marshal``s it, C-fast and exact (ints stay ints,
floats keep every bit, strings and bools their type). ``unpack`` (in the writer process) rebuilds the
same dataclasses (TickRecord, ImuReading, RobotState, JointHealth, Command, TransitionRecord) so the
recorder's encoder sees what it would have seen in the daemon: the messages are the same, byte for byte.

Anything the fast path does not know (another class in a field, a numpy scalar, an object array) goes
as a ``pickle`` instead: slower, just as exact. ``pack`` says which path it took.
"""

from __future__ import annotations

import dataclasses
import marshal
import operator
import pickle

import numpy as np

from ..control.loop import Command
from ..control.record import TickRecord, TransitionRecord
from ..imu.mpu6050 import ImuReading
from ..robot.hardware import JointHealth, RobotState

FAST, PICKLED = b"M", b"P"
_ND, _OBJ, _HEALTH = "\0nd", "\0obj", "\0jh"
_CLASSES = {c.__name__: c for c in (ImuReading, RobotState, Command, TransitionRecord)}
_FIELDS = {c: tuple(f.name for f in dataclasses.fields(c)) for c in (*_CLASSES.values(), TickRecord, JointHealth)}
_GET = {c: operator.attrgetter(*names) for c, names in _FIELDS.items()}
_PLAIN = frozenset((int, float, str, bool, type(None)))


class _Unknown(Exception):
    pass


def _value(v):
    t = type(v)
    if t is np.ndarray:
        if v.dtype.kind == "O":
            raise _Unknown
        return (_ND, v.dtype.str, v.shape, v.tobytes())
    if t in _PLAIN:
        return v
    if t is tuple:
        return tuple(_value(x) for x in v)
    if t is dict:
        if v and type(next(iter(v.values()))) is JointHealth:
            get = _GET[JointHealth]
            if not all(type(h) is JointHealth for h in v.values()):
                raise _Unknown
            return (_HEALTH, tuple(v.keys()), tuple(map(get, v.values())))
        return {k: _value(x) for k, x in v.items()}
    name = t.__name__
    if _CLASSES.get(name) is t:
        return (_OBJ, name, tuple(map(_value, _GET[t](v))))
    raise _Unknown


def pack(item) -> tuple[bytes, bool]:
    """(blob, fast): ``item`` is a recorder queue item (a tuple with a TickRecord, a log line or the
    final transitions)."""
    try:
        return FAST + marshal.dumps(tuple(_value(x) if type(x) is not TickRecord else
                                          ("\0tick", tuple(map(_value, _GET[TickRecord](x))))
                                          for x in item)), True
    except (_Unknown, ValueError):
        return PICKLED + pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL), False


def _rebuild(v):
    if type(v) is tuple and v:
        tag = v[0]
        if tag == _ND:
            a = np.frombuffer(v[3], dtype=np.dtype(v[1])).reshape(v[2])
            return a  # read-only, as the loop's arrays are
        if tag == _OBJ:
            return _CLASSES[v[1]](*(_rebuild(x) for x in v[2]))
        if tag == _HEALTH:
            return {k: JointHealth(*h) for k, h in zip(v[1], v[2])}
        if tag == "\0tick":
            return TickRecord(*(_rebuild(x) for x in v[1]))
        return tuple(_rebuild(x) for x in v)
    if type(v) is dict:
        return {k: _rebuild(x) for k, x in v.items()}
    return v


def unpack(blob: bytes):
    if blob[:1] == PICKLED:
        return pickle.loads(blob[1:])
    return tuple(_rebuild(x) for x in marshal.loads(blob[1:]))
