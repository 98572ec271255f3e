"""Teleop datagrams: JSON, so that ``nc -u`` can drive the robot.

Command (operator -> robot)::

    {"seq": 17, "vx": 0.2, "vy": 0.0, "wz": 0.1, "mode": "walk", "estop": false, "reset": false,
     "id": "laptop"}

``seq`` is required and must increase per sender (``id``, default the source address); everything else
is optional (velocities 0, mode walk). With a shared key the datagram is an envelope whose MAC covers
the exact payload bytes::

    {"payload": "<the command JSON as a string>", "hmac": "<hex HMAC-SHA256(key, payload)>"}

Status (robot -> operator), one per accepted command::

    {"ack": 17, "state": "RUNNING", "battery_v": 7.9, "rate_hz": 50.0, "faults": [], "tick": 1234}
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import stat
from dataclasses import dataclass

MODES = ("walk", "stand", "sit")
LIMITS = {"vx": 0.5, "vy": 0.5, "wz": 0.5}  # the policy's training command ranges


from ..errors import SpiderbotError


class Reject(SpiderbotError):
    """A datagram that is not accepted; ``reason`` is a short counter key."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass
class TeleopCommand:
    seq: int
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    mode: str = "walk"
    estop: bool = False
    reset: bool = False
    sender: str = ""


def sign(key: bytes, payload: bytes) -> str:
    return hmac.new(key, payload, hashlib.sha256).hexdigest()


def encode(cmd: TeleopCommand, key: bytes | None = None) -> bytes:
    body = {"seq": cmd.seq, "vx": cmd.vx, "vy": cmd.vy, "wz": cmd.wz, "mode": cmd.mode}
    if cmd.estop:
        body["estop"] = True
    if cmd.reset:
        body["reset"] = True
    if cmd.sender:
        body["id"] = cmd.sender
    payload = json.dumps(body, separators=(",", ":")).encode()
    if key is None:
        return payload
    return json.dumps({"payload": payload.decode(), "hmac": sign(key, payload)}).encode()


def decode(data: bytes, key: bytes | None, max_bytes: int, default_sender: str) -> TeleopCommand:
    """Parse and validate one datagram; raises Reject(reason) for anything not acceptable."""
    if len(data) > max_bytes:
        raise Reject("too_large")
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise Reject("not_json") from None
    if not isinstance(obj, dict):
        raise Reject("not_object")
    if key is not None:
        payload, mac = obj.get("payload"), obj.get("hmac")
        if not isinstance(payload, str) or not isinstance(mac, str):
            raise Reject("unauthenticated")
        if not hmac.compare_digest(sign(key, payload.encode()), mac.lower()):
            raise Reject("bad_hmac")
        try:
            obj = json.loads(payload)
        except ValueError:
            raise Reject("not_json") from None
        if not isinstance(obj, dict):
            raise Reject("not_object")
    seq = obj.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 2**63:
        raise Reject("bad_seq")
    vals = {}
    for k, lim in LIMITS.items():
        v = obj.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise Reject("bad_value")
        vals[k] = max(-lim, min(lim, float(v)))
    mode = obj.get("mode", "walk")
    if mode not in MODES:
        raise Reject("bad_mode")
    estop, reset = obj.get("estop", False), obj.get("reset", False)
    if not isinstance(estop, bool) or not isinstance(reset, bool):
        raise Reject("bad_value")
    sender = obj.get("id", default_sender)
    if not isinstance(sender, str) or len(sender) > 64:
        raise Reject("bad_id")
    return TeleopCommand(seq, vals["vx"], vals["vy"], vals["wz"], mode, estop, reset, sender)


def load_key(path: str) -> bytes:
    """The shared key; refused when other users can read the file."""
    st = os.stat(path)
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise PermissionError(f"{path}: teleop key is readable by group/others "
                              f"(mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
    with open(path, "rb") as f:
        key = f.read().strip()
    if len(key) < 16:
        raise ValueError(f"{path}: teleop key is shorter than 16 bytes")
    return key
