"""Teleop wire format, version 2 (the README's "Teleop wire format" section is the specification).

A command is one UDP datagram holding a JSON object, the *payload*::

    {"v": 2, "id": "laptop", "kid": "alice", "to": "r1", "seq": 1765630000000000, "vx": 0.2, "mode": "walk"}

Three ways a robot can take datagrams (``Auth``):

* a **key table** (``teleop.keys_file``, the hardware default): each operator has an Ed25519 key of its own;
  the payload names it (``kid``) and the datagram is the payload's exact bytes, a newline and the 128
  lowercase hex digits of the Ed25519 signature of the payload. The robot holds only public keys, each
  with a role (``observer``: e-stop only; ``operator``: drive, e-stop, reset its own e-stop;
  ``supervisor``: also reset anyone's e-stop), so neither a robot nor the fleet link that forwards to it
  can forge an operator, and a compromised robot cannot command its peers.
* a **shared key** (``teleop.key_file``, legacy): HMAC-SHA256 with 64 hex digits instead; every holder is
  an operator and can forge every other.
* **no key**: loopback only, unsigned; anything but an e-stop only from the robot's console (an AF_UNIX
  socket whose datagrams carry the sender's uid, SCM_CREDENTIALS: the daemon's own user or root; see
  ``teleop.server.open_console``).

With a key the sender's identity (``id``, and ``kid``) is inside what is signed, and ``seq`` is the
sender's clock in microseconds since the Unix epoch (MAVLink 2 signing's timestamp idea): it must
increase per identity and lie within ``teleop.clock_window_s`` of the robot's clock. The target (``to``:
one robot's name, or ``"*"`` for the whole fleet) is signed too, so a datagram signed for one robot
cannot be replayed to another: with a key it is required, and ``"*"`` is taken only by a robot in a fleet.

``parse`` never raises anything but ``Reject``: every other exception a datagram could provoke is
turned into a counted reject, since anything before authentication is attacker-controlled.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import re
import stat
from dataclasses import dataclass

from ..errors import SpiderbotError

VERSION = 2
MODES = ("walk", "stand", "sit")
LIMITS = {"vx": 0.5, "vy": 0.5, "wz": 0.5}  # the keyboard and gamepad clients' full scale (operator side)
# what a datagram may carry: the daemon clamps to the running policy's trained ranges (its contract's command
# map, control/contract.py), which differ per policy (the paper's: yaw +-0.7)
BOUNDS = {"vx": 1.0, "vy": 1.0, "wz": 1.0}
MAC_HEX = 64
SIG_HEX = 128   # an Ed25519 signature, hex
SEQ_MAX = 2**63 - 1
ID_RE = re.compile(r"[A-Za-z0-9._-]{1,32}\Z")
TO_RE = re.compile(r"[A-Za-z0-9_-]{1,64}\Z")  # a robot name (fleet.name's rule: one zenoh key chunk)
ALL_ROBOTS = "*"
FIELDS = frozenset(("v", "id", "kid", "to", "seq", "vx", "vy", "wz", "mode", "estop", "reset"))
MIN_KEY_BYTES = 16
ROLES = ("observer", "operator", "supervisor")   # each may do what the ones before it may, and more
KEY_HEADER = "# spiderbot teleop operator key"

# every reason a datagram can be refused, in the order the checks run (counter keys in status);
# role/not_console in the gate, not_owner/not_latched in the server (a reset's authority)
REASONS = ("too_large", "unsigned", "bad_hmac", "unknown_key", "bad_sig", "malformed", "bad_version",
           "unknown_field", "bad_id", "bad_seq", "bad_value", "bad_mode", "bad_to", "no_to", "wrong_robot",
           "not_in_fleet", "role", "clock_window", "old_seq", "duplicate_seq", "rate", "rate_total",
           "not_console", "not_owner", "internal")


class TeleopError(SpiderbotError):
    """A teleop set-up problem (key file, bind address, state directory)."""


class Reject(Exception):
    """A datagram that is not accepted: ``reason`` is a counter key (one of REASONS); ``sender`` is the
    authenticated identity when the datagram passed authentication (it then gets a NACK); ``detail``
    goes into the NACK (e.g. which clock looks wrong)."""

    def __init__(self, reason: str, sender: str | None = None, seq: int | None = None,
                 detail: dict | None = None):
        super().__init__(reason)
        self.reason = reason
        self.sender = sender
        self.seq = seq
        self.detail = detail


@dataclass(frozen=True)
class TeleopCommand:
    seq: int
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    mode: str = "walk"
    estop: bool = False
    reset: bool = False
    sender: str = ""
    to: str = ""   # the robot it is for ("*": every robot of the fleet); "" = not addressed
    kid: str = ""  # the key that signed it (key table); "" otherwise
    role: str = ""  # that key's role; "operator" for a shared key; "" without a key

    @property
    def ident(self) -> str:
        """Whose sequence numbers these are: ``kid/id`` with a key table (a key's holder cannot use
        another key's sequence state), else ``id``."""
        return f"{self.kid}/{self.sender}" if self.kid else self.sender


# -- signing -----------------------------------------------------------------------------------------
def sign(key: bytes, payload: bytes) -> bytes:
    return hmac.digest(key, payload, hashlib.sha256).hex().encode("ascii")


class Signer:
    """An operator's Ed25519 signing key and its id (``kid``): what ``encode`` signs with."""

    def __init__(self, kid: str, private_key):
        self.kid = kid
        self._key = private_key

    def sign(self, payload: bytes) -> bytes:
        return self._key.sign(payload).hex().encode("ascii")

    def public_hex(self) -> str:
        from cryptography.hazmat.primitives import serialization
        return self._key.public_key().public_bytes(serialization.Encoding.Raw,
                                                   serialization.PublicFormat.Raw).hex()


def seal(payload: bytes, key) -> bytes:
    """A payload as a datagram: unchanged without a key, else ``payload \\n hex-mac-or-signature``."""
    if key is None:
        return payload
    if isinstance(key, Signer):
        return payload + b"\n" + key.sign(payload)
    return payload + b"\n" + sign(key, payload)


def unseal(data: bytes, key) -> bytes | None:
    """The payload of a datagram whose MAC checks out (or any datagram without a shared key; replies
    are not signed for a key-table operator, see README); None if not."""
    if key is None or isinstance(key, Signer):
        return data
    if len(data) < MAC_HEX + 2 or data[-MAC_HEX - 1] != 0x0A:
        return None
    payload = data[:-MAC_HEX - 1]
    return payload if hmac.compare_digest(sign(key, payload), data[-MAC_HEX:]) else None


def encode(cmd: TeleopCommand, key=None) -> bytes:
    """``key``: None, a shared key (bytes) or a ``Signer`` (its ``kid`` goes into the payload)."""
    body = {"v": VERSION, "seq": cmd.seq, "vx": cmd.vx, "vy": cmd.vy, "wz": cmd.wz, "mode": cmd.mode}
    if cmd.estop:
        body["estop"] = True
    if cmd.reset:
        body["reset"] = True
    if cmd.sender:
        body["id"] = cmd.sender
    kid = key.kid if isinstance(key, Signer) else cmd.kid
    if kid:
        body["kid"] = kid
    if cmd.to:
        body["to"] = cmd.to
    return seal(json.dumps(body, separators=(",", ":")).encode("ascii"), key)


# -- authentication on the robot -------------------------------------------------------------------------
class Auth:
    """No key: every datagram is taken as it is (on loopback; the gate applies the console rule)."""

    keyed = False
    trailer = 0

    def shape_ok(self, data: bytes) -> bool:
        """The cheap check (no cryptography): could this be a signed datagram at all?"""
        return True

    def open(self, data: bytes) -> tuple[dict, str, str]:
        """``(payload object, kid, role)`` of an authentic datagram; raises Reject before any
        authentication ('unsigned', 'bad_hmac', 'unknown_key', 'bad_sig', 'malformed')."""
        return _object(data), "", ""


class SharedKey(Auth):
    keyed = True
    trailer = MAC_HEX

    def __init__(self, key: bytes):
        self.key = key

    def shape_ok(self, data: bytes) -> bool:
        return len(data) >= MAC_HEX + 2 and data[-MAC_HEX - 1] == 0x0A

    def open(self, data: bytes) -> tuple[dict, str, str]:
        if not self.shape_ok(data):
            raise Reject("unsigned")
        payload = data[:-MAC_HEX - 1]
        if not hmac.compare_digest(sign(self.key, payload), data[-MAC_HEX:]):
            raise Reject("bad_hmac")
        return _object(payload), "", "operator"


class KeyTable(Auth):
    """Operators' Ed25519 public keys by id, each with a role (``teleop.keys_file``)."""

    keyed = True
    trailer = SIG_HEX

    def __init__(self, keys: dict[str, tuple[str, bytes]], path: str = ""):
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
        self.path = path
        self.roles = {kid: role for kid, (role, _) in keys.items()}
        self.public = {kid: pub for kid, (_, pub) in keys.items()}
        self._verifiers = {kid: Ed25519PublicKey.from_public_bytes(pub) for kid, (_, pub) in keys.items()}

    def shape_ok(self, data: bytes) -> bool:
        return len(data) >= SIG_HEX + 2 and data[-SIG_HEX - 1] == 0x0A

    def known(self, data: bytes) -> bool:
        """Shape and a known ``kid`` (a JSON parse, no cryptography): the fleet link's pre-filter."""
        if not self.shape_ok(data):
            return False
        try:
            kid = json.loads(data[:-SIG_HEX - 1]).get("kid")
        except Exception:  # noqa: BLE001  anything unparsable is junk
            return False
        return isinstance(kid, str) and kid in self.roles

    def open(self, data: bytes) -> tuple[dict, str, str]:
        from cryptography.exceptions import InvalidSignature
        if not self.shape_ok(data):
            raise Reject("unsigned")
        payload = data[:-SIG_HEX - 1]
        obj = _object(payload)  # bounded (max_packet_bytes) and C-speed: before the signature check
        kid = obj.get("kid")
        verifier = self._verifiers.get(kid) if isinstance(kid, str) else None
        if verifier is None:
            raise Reject("unknown_key")
        try:
            verifier.verify(bytes.fromhex(data[-SIG_HEX:].decode("ascii")), payload)
        except (InvalidSignature, ValueError, UnicodeDecodeError):
            raise Reject("bad_sig") from None
        return obj, kid, self.roles[kid]

    @classmethod
    def load(cls, path: str) -> "KeyTable":
        """``kid role public-key-hex`` per line (``#`` comments). Public keys are not secret, but the
        table says who may drive: it must not be writable by group or others."""
        try:
            st = os.stat(path)
            with open(path, encoding="utf-8") as f:
                lines = f.read().splitlines()
        except (OSError, UnicodeDecodeError) as e:
            raise TeleopError(f"{path}: cannot read the teleop key table: {getattr(e, 'strerror', None) or e} "
                              f"(make one: spiderbot-rt teleop keygen --table {path} ...)") from None
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            raise TeleopError(f"{path}: teleop key table is writable by group/others "
                              f"(mode {stat.S_IMODE(st.st_mode):o}); chmod 644 it")
        keys: dict[str, tuple[str, bytes]] = {}
        for n, line in enumerate(lines, 1):
            words = line.split("#", 1)[0].split()
            if not words:
                continue
            if len(words) != 3 or not ID_RE.match(words[0]) or words[1] not in ROLES \
                    or not re.fullmatch(r"[0-9a-f]{64}", words[2]):
                raise TeleopError(f"{path}:{n}: expected 'KID ROLE PUBLIC-KEY-HEX' (KID 1-32 of A-Z a-z 0-9 . _ -, "
                                  f"ROLE one of {', '.join(ROLES)}, 64 hex digits)")
            if words[0] in keys:
                raise TeleopError(f"{path}:{n}: key id {words[0]!r} appears twice")
            keys[words[0]] = (words[1], bytes.fromhex(words[2]))
        if not keys:
            raise TeleopError(f"{path}: the teleop key table has no key "
                              f"(add one: spiderbot-rt teleop keygen --table {path} ...)")
        return cls(keys, path)


def _object(payload: bytes) -> dict:
    try:
        obj = json.loads(payload.decode("utf-8"))
    except Exception:  # noqa: BLE001  attacker-controlled bytes: every failure is one reject
        raise Reject("malformed") from None
    if not isinstance(obj, dict):
        raise Reject("malformed")
    return obj


def make_auth(key: bytes | None = None, table: KeyTable | None = None) -> Auth:
    return table if table is not None else SharedKey(key) if key is not None else Auth()


def parse(data: bytes, key, max_bytes: int, default_sender: str, robot: str | None = None,
          fleet: bool = False) -> TeleopCommand:
    """Size -> authenticate -> parse -> validate one datagram. Raises only ``Reject``. ``key``: an
    ``Auth``, a shared key (bytes) or None. ``robot``: this robot's name (None: any target is taken, for
    tools that only decode); ``fleet``: it is in a fleet, so ``"to": "*"`` is for it too."""
    auth = key if isinstance(key, Auth) else make_auth(key)
    try:
        if len(data) > max_bytes:
            raise Reject("too_large")
        obj, kid, role = auth.open(data)
        return _validate(obj, kid, role, auth.keyed, default_sender, robot, fleet)
    except Reject:
        raise
    except Exception:  # noqa: BLE001  anything else a hostile datagram provokes is a counted reject
        raise Reject("malformed") from None


def _validate(obj: dict, kid: str, role: str, keyed: bool, default_sender: str, robot: str | None,
              fleet: bool) -> TeleopCommand:
    # from here on a keyed datagram is authentic: rejects name the sender (who gets a NACK)
    sender = obj.get("id")
    if keyed and not (isinstance(sender, str) and ID_RE.match(sender)):
        raise Reject("bad_id")  # no NACK: without a valid id there is nobody to answer
    who = (f"{kid}/{sender}" if kid else sender) if keyed else None
    seq = obj.get("seq")
    seq_ok = isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= SEQ_MAX
    nack_seq = seq if seq_ok else None
    if obj.get("v") != VERSION or isinstance(obj.get("v"), bool):
        raise Reject("bad_version", who, nack_seq)
    if not FIELDS.issuperset(obj):
        raise Reject("unknown_field", who, nack_seq)
    if sender is None:
        sender = default_sender
    elif not (isinstance(sender, str) and ID_RE.match(sender)):
        raise Reject("bad_id")
    if not kid and "kid" in obj and not (isinstance(obj["kid"], str) and ID_RE.match(obj["kid"])):
        raise Reject("bad_id", who, nack_seq)
    if not seq_ok:
        raise Reject("bad_seq", who)
    vals = {}
    for k, lim in BOUNDS.items():
        v = obj.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise Reject("bad_value", who, seq)
        if isinstance(v, int) and abs(v) > 10**6:  # float() of a huge int overflows
            raise Reject("bad_value", who, seq)
        v = float(v)
        if not math.isfinite(v):
            raise Reject("bad_value", who, seq)
        vals[k] = max(-lim, min(lim, v))
    mode = obj.get("mode", "walk")
    if not isinstance(mode, str) or mode not in MODES:
        raise Reject("bad_mode", who, seq)
    estop, reset = obj.get("estop", False), obj.get("reset", False)
    if not isinstance(estop, bool) or not isinstance(reset, bool):
        raise Reject("bad_value", who, seq)
    to = obj.get("to")
    if to is None:
        if keyed and robot is not None:
            raise Reject("no_to", who, seq)  # with a key every datagram names its robot
        to = ""
    elif not isinstance(to, str) or not (to == ALL_ROBOTS or TO_RE.match(to)):
        raise Reject("bad_to", who, seq)
    elif robot is not None and to == ALL_ROBOTS and not fleet:
        raise Reject("not_in_fleet", who, seq)
    elif robot is not None and to != ALL_ROBOTS and to != robot:
        raise Reject("wrong_robot", who, seq)
    if role == "observer" and not estop:
        raise Reject("role", who, seq)  # an observer's key may only stop robots
    return TeleopCommand(seq, vals["vx"], vals["vy"], vals["wz"], mode, estop, reset, sender, to, kid, role)


def printable(text: object, limit: int = 64) -> str:
    """A string safe for a log line or a terminal: no control characters, escapes or surrogates."""
    s = str(text)[:limit]
    return "".join(c if c.isprintable() and c.isascii() else "?" for c in s)


def encode_reply(obj: dict, key) -> bytes:
    return seal(json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("ascii"),
                key if isinstance(key, (bytes, type(None))) else None)


def decode_reply(data: bytes, key) -> dict | None:
    """A status or NACK from the robot (signed with a shared key when there is one); None if not valid."""
    payload = unseal(data, key)
    if payload is None:
        return None
    try:
        obj = json.loads(payload.decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    return obj if isinstance(obj, dict) and obj.get("v") == VERSION else None


def _check_private(path: str, what: str) -> bytes:
    try:
        st = os.stat(path)
        if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise TeleopError(f"{path}: {what} is readable by group/others "
                              f"(mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise TeleopError(f"{path}: cannot read the {what}: {e.strerror or e}") from None


def load_key(path: str):
    """A client's credential: an operator key file (``teleop keygen``: a ``Signer``), else the shared
    key, the file's raw bytes (nothing stripped), at least 16 of them. Either must be mode 600."""
    raw = _check_private(path, "teleop key")
    if raw.startswith(KEY_HEADER.encode()):
        return _signer(path, raw)
    if len(raw) < MIN_KEY_BYTES:
        raise TeleopError(f"{path}: teleop key is {len(raw)} bytes, at least {MIN_KEY_BYTES} needed "
                          f"(make one: head -c 32 /dev/urandom > {path}; chmod 600 {path}; or an operator "
                          f"key: spiderbot-rt teleop keygen)")
    return raw


def load_shared_key(path: str) -> bytes:
    """The robot's shared key (``teleop.key_file``): an operator's private key file is refused there."""
    key = load_key(path)
    if isinstance(key, Signer):
        raise TeleopError(f"{path}: is an operator's private key; a robot takes operators' public keys "
                          "in teleop.keys_file (a key table), never a private key")
    return key


def _signer(path: str, raw: bytes) -> Signer:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    text = raw.decode("ascii", "replace")
    m = re.search(r"^# kid: (\S+)$", text, re.M)
    if not m or not ID_RE.match(m.group(1)):
        raise TeleopError(f"{path}: operator key without a valid '# kid: NAME' line")
    try:
        key = serialization.load_pem_private_key(raw, None)
    except (ValueError, TypeError) as e:
        raise TeleopError(f"{path}: not a readable operator key ({e})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise TeleopError(f"{path}: the operator key must be Ed25519")
    return Signer(m.group(1), key)


def new_operator_key(kid: str) -> tuple[bytes, str]:
    """``(private key file bytes, public key hex)`` for a new operator key ``kid``."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    if not ID_RE.match(kid):
        raise TeleopError(f"key id {kid!r}: 1-32 of A-Z a-z 0-9 . _ -")
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    header = f"{KEY_HEADER} (Ed25519, PKCS#8; keep it secret, mode 600)\n# kid: {kid}\n".encode()
    return header + pem, Signer(kid, key).public_hex()
