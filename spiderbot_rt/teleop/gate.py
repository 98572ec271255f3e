"""The teleop gate: reads, authenticates and filters every datagram, in its own process.

The daemon's interpreter never touches a datagram that did not pass: the gate runs as a child process
(``python -m spiderbot_rt.teleop.gate``) sharing the daemon's UDP socket, a Unix datagram socket to the
daemon, and the fleet link's *doors* (one Unix datagram socket per zenoh key the link subscribes to), so
a storm of any size costs the control loop only CPU on other cores, never its interpreter lock.

Order of checks (``Gate.handle``): size -> authenticate (a key table's Ed25519 signature, or a shared
key's HMAC) -> parse (the signed target ``to`` included: another robot's datagram is refused before its
sequence number counts) -> the key's role -> per-identity sequence and clock window -> per-identity
rate -> a total rate -> without a key, the console rule (without a key an identity is its ``id`` and
where it came from: the console's uid, UDP or a door, so one source's seqs never move another's). An authentic **e-stop** skips the sequence,
clock and rate checks (a replayed e-stop can only make the robot safer): it has a budget of its own per
identity, and one past it is *coalesced* (counted, not forwarded: that identity's e-stop went through
less than 20 ms before). Accepted commands go to the daemon; an authenticated sender's rejected datagram
gets a NACK (at most 10 in any second per identity); everything else is counted.

Tables are bounded: at most ``max_senders`` identities are live (rate buckets, lanes); the least recently
accepted one is *retired* when a new one comes, keeping its last sequence number in a table of
``RETIRED`` more. Only an identity dropped from that too raises a floor, per key (``kid``), and by at
most the robot's clock at that moment: a future-dated sequence number cannot lock out anyone else. With
a key the sequence state is saved to ``<state_dir>/teleop_seq.json`` (at most every ``SAVE_INTERVAL_S``
and at exit), so a restart does not re-open old datagrams either.
"""

from __future__ import annotations

import collections
import hmac
import json
import os
import select
import socket
import struct
import sys
import time

from .wire import (MAC_HEX, REASONS, Auth, KeyTable, Reject, SharedKey, TeleopCommand, encode_reply,
                   make_auth, parse, sign)

SAVE_INTERVAL_S = 1.0
STATS_INTERVAL_S = 0.25
BURST = 10            # token bucket depth per sender
NACK_BURST = 5        # NACKs: a burst of 5, then 5 a second: at most 10 in any one second
NACK_RATE_HZ = 5.0
ESTOP_BURST = 10      # e-stops per identity: their own bucket, never the command rate limit
ESTOP_RATE_HZ = 50.0
RETIRED = 4096        # identities remembered (last seq) after leaving the live table
STATE_FILE = "teleop_seq.json"
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: a socket's kernel drop counter per datagram
DOOR_TAG = 8          # a door datagram: 8-byte tag (the link's handle for the answer), then the datagram
PRE_AUTH = frozenset(("too_large", "unsigned", "bad_hmac", "unknown_key", "bad_sig", "malformed"))


class _Sender:
    __slots__ = ("seq", "tokens", "t_ns", "nack_tokens", "nack_t_ns", "estop_tokens", "estop_t_ns")

    def __init__(self, seq: int, now_ns: int):
        self.seq = seq
        self.tokens = float(BURST)
        self.t_ns = now_ns
        self.nack_tokens = float(NACK_BURST)
        self.nack_t_ns = now_ns
        self.estop_tokens = float(ESTOP_BURST)
        self.estop_t_ns = now_ns


def _refill(tokens: float, t_ns: int, now_ns: int, rate: float, depth: float) -> float:
    return min(depth, tokens + (now_ns - t_ns) * 1e-9 * rate)


_synced_cache = [None, 0.0]


def robot_clock_synced() -> bool | None:
    """Whether the kernel says this machine's clock is synchronised (NTP), via adjtimex(2) (a read-only
    query); None where that cannot be asked."""
    now = time.monotonic()
    if now - _synced_cache[1] < 10.0:
        return _synced_cache[0]
    value = None
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        buf = ctypes.create_string_buffer(1024)  # struct timex, modes = 0: only read
        state = libc.adjtimex(buf)
        value = None if state < 0 else state != 5  # TIME_ERROR: the clock is not synchronised
    except (OSError, AttributeError):
        value = None
    _synced_cache[:] = [value, now]
    return value


class Gate:
    """The checks, without I/O: ``handle(data, addr)`` -> an accepted TeleopCommand, or None (and a
    NACK to send, in ``self.nacks``). ``key``: an ``Auth`` (a key table), a shared key (bytes) or None.
    ``console_uids``: without a key, the users whose datagrams on the console socket may drive and reset
    (the kernel's SCM_CREDENTIALS of each, ``uid`` in ``handle``); unkeyed UDP takes only e-stops (None:
    no such rule, anyone's may: ``allow_unauthenticated``)."""

    def __init__(self, key, *, max_packet_bytes: int = 512, max_rate_hz: float = 200.0,
                 max_senders: int = 64, clock_window_s: float = 60.0, state_path: str = "",
                 robot: str = "spiderbot", fleet: bool = False, console_uids=None, nack_unkeyed: bool = False,
                 clock_ns=time.monotonic_ns, wall_us=lambda: time.time_ns() // 1000):
        self.auth: Auth = key if isinstance(key, Auth) else make_auth(key)
        self.keyed = self.auth.keyed
        self.reply_key = self.auth.key if isinstance(self.auth, SharedKey) else None
        self.robot = robot    # the name a datagram's "to" must carry ("*" too when in a fleet)
        self.fleet = fleet
        self.max_bytes = max_packet_bytes
        self.rate = max_rate_hz
        self.total_rate = 4 * max_rate_hz
        self.max_senders = max_senders
        self.window_us = int(clock_window_s * 1e6)
        self.state_path = state_path if self.keyed else ""
        self.console_uids = None if console_uids is None else set(console_uids)
        self.nack_unkeyed = nack_unkeyed  # loopback only: an unkeyed NACK cannot reflect to the network
        self.clock_ns = clock_ns
        self.wall_us = wall_us
        self.senders: collections.OrderedDict[str, _Sender] = collections.OrderedDict()
        self.retired: collections.OrderedDict[str, int] = collections.OrderedDict()
        self.floors: dict[str, int] = {}   # per kid ("" for a shared key): raised only past RETIRED
        self.rejects = collections.Counter()
        self.reject_count = 0
        self.accepted = 0
        self.received = 0
        self.coalesced = 0
        self.last_reason: str | None = None
        self.nacks: list[tuple[dict, tuple]] = []
        self._total = (float(BURST), clock_ns())
        self._strangers = _Sender(-1, clock_ns())
        self._dirty = False
        if self.state_path:
            self._load()

    # -- persistence ------------------------------------------------------------------------------
    def _load(self) -> None:
        try:
            with open(self.state_path, encoding="utf-8") as f:
                saved = json.load(f)
            senders = dict(saved.get("senders", {}))
            floors = saved.get("floors", {})
            if not isinstance(floors, dict):
                floors = {}
            if isinstance(saved.get("floor"), int):  # a file from before per-key floors
                floors.setdefault("", saved["floor"])
        except FileNotFoundError:
            return
        except (OSError, ValueError, AttributeError, TypeError):
            senders, floors = {}, {}  # unreadable: the clock window alone still refuses older datagrams
        pad = int(SAVE_INTERVAL_S * 1e6) + 1  # seqs accepted after the last save are below this
        known = sorted(((seq, ident) for ident, seq in senders.items()
                        if isinstance(ident, str) and isinstance(seq, int)))
        for seq, ident in known:  # oldest first: the newest are retired last, so kept longest
            self._retire(ident, seq + pad)
        for kid, floor in floors.items():
            if isinstance(kid, str) and isinstance(floor, int) and floor >= 0:
                self.floors[kid] = max(self.floors.get(kid, -1), floor + pad)

    def save(self) -> None:
        if not self.state_path or not self._dirty:
            return
        table = dict(self.retired)
        table.update({k: s.seq for k, s in self.senders.items()})
        tmp = self.state_path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump({"v": 2, "saved_us": self.wall_us(), "floors": self.floors, "senders": table}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.state_path)
        self._dirty = False

    def _retire(self, ident: str, seq: int) -> None:
        self.retired[ident] = seq
        self.retired.move_to_end(ident)
        while len(self.retired) > RETIRED:
            old, q = self.retired.popitem(last=False)
            if self.keyed:  # unsigned seqs are anyone's: no floor from them
                kid = old.split("/", 1)[0] if "/" in old else ""
                # clamped: a future-dated seq raises the floor at most to the robot's clock
                self.floors[kid] = max(self.floors.get(kid, -1), min(q, self.wall_us()))

    def last_seq(self, ident: str, kid: str = "") -> int:
        s = self.senders.get(ident)
        if s is not None:
            return s.seq
        return self.retired.get(ident, self.floors.get(kid, -1))

    # -- the checks -------------------------------------------------------------------------------
    def _count(self, reason: str) -> None:
        self.rejects[reason] += 1
        self.reject_count += 1
        self.last_reason = reason

    def handle(self, data: bytes, addr, door: bool = False, uid: int | None = None) -> TeleopCommand | None:
        """``door``: it came through the fleet link's door (not a UDP address); ``uid``: the sender's user
        as the kernel attached it to a console datagram (None: not from the console)."""
        self.received += 1
        self.last_reason = None
        auth = self.auth
        if self.keyed:  # the storm's path: size and shape first, without raising anything
            n = len(data)
            if n > self.max_bytes:
                self._count("too_large")
                return None
            if not auth.shape_ok(data):
                self._count("unsigned")
                return None
            if isinstance(auth, SharedKey) and \
                    not hmac.compare_digest(sign(auth.key, data[:-MAC_HEX - 1]), data[-MAC_HEX:]):
                self._count("bad_hmac")
                return None
        default = "fleet" if door else f"{addr[0]}:{addr[1]}"
        try:
            cmd = parse(data, auth, self.max_bytes, default, self.robot, self.fleet)
            if not self._admit(cmd, addr, door, uid):
                return None
        except Reject as r:
            self._count(r.reason)
            nack_to = r.sender
            if nack_to is None and not self.keyed and (self.nack_unkeyed or uid is not None) and \
                    r.reason not in PRE_AUTH:
                nack_to = default
            if nack_to is not None:
                self._nack(r, nack_to, addr)
            return None
        except Exception:  # noqa: BLE001  a bug here must cost one datagram, not the gate
            self._count("internal")
            return None
        self.accepted += 1
        return cmd

    def _admit(self, cmd: TeleopCommand, addr, door: bool, uid: int | None = None) -> bool:
        ident = who = cmd.ident
        if not self.keyed:
            # unkeyed, an id is anyone's claim: the console's senders (the kernel names their uid) and
            # UDP's are kept apart, so a UDP e-stop (open to every local user) with the console operator's
            # id and a huge seq cannot move that operator's sequence floor, nor spend its rate
            if door:
                ident = f"fleet/{ident}"
            elif addr and addr[0] == "console":
                ident = f"console:{uid}/{ident}"
            else:
                ident = f"udp/{ident}"
        now = self.clock_ns()
        s = self.senders.get(ident)
        last = s.seq if s is not None else self.retired.get(ident, self.floors.get(cmd.kid, -1))
        if s is None:
            s = _Sender(last, now)  # never below what is known of it: a new entry re-opens nothing
        if cmd.estop:
            # e-stop first: no sequence floor, clock window or command rate limit refuses it
            s.estop_tokens = _refill(s.estop_tokens, s.estop_t_ns, now, ESTOP_RATE_HZ, ESTOP_BURST)
            s.estop_t_ns = now
            if s.estop_tokens < 1.0:
                self.coalesced += 1  # that identity's e-stop went through moments ago: nothing to add
                self.last_reason = "coalesced"
                return False
            s.estop_tokens -= 1.0
            in_window = not self.keyed or abs(cmd.seq - self.wall_us()) <= self.window_us
            if in_window and cmd.seq > s.seq:
                s.seq = cmd.seq  # only a fresh one moves the sequence state
            self._keep(ident, s)
            return True
        if self.keyed:
            wall = self.wall_us()
            if abs(cmd.seq - wall) > self.window_us:
                raise Reject("clock_window", who, cmd.seq, _skew(cmd.seq, wall))
        if cmd.seq <= last:
            raise Reject("duplicate_seq" if cmd.seq == last else "old_seq", who, cmd.seq)
        s.tokens = _refill(s.tokens, s.t_ns, now, self.rate, BURST)
        s.t_ns = now
        if s.tokens < 1.0:
            raise Reject("rate", who, cmd.seq)
        if not self.keyed and not door and self.console_uids is not None:
            # the console's credentials were attached by the kernel when the datagram was sent; a UDP
            # source port's owner is a guess taken later (and SO_REUSEADDR lets users share a port).
            # Refused before the shared budget: a UDP flood spends only its own ids' tokens, never the
            # total rate the console's commands need (nor a place in the sender table)
            if uid is None or uid not in self.console_uids:
                s.tokens -= 1.0
                raise Reject("not_console", who, cmd.seq)
        tokens, t = self._total
        tokens = _refill(tokens, t, now, self.total_rate, 4.0 * BURST)
        if tokens < 1.0:
            self._total = (tokens, now)
            raise Reject("rate_total", who, cmd.seq)
        self._total = (tokens - 1.0, now)
        s.tokens -= 1.0
        s.seq = cmd.seq
        self._keep(ident, s)
        return True

    def _keep(self, ident: str, s: _Sender) -> None:
        if ident not in self.senders:
            self.retired.pop(ident, None)
            while len(self.senders) >= self.max_senders:
                old_id, old = self.senders.popitem(last=False)
                self._retire(old_id, old.seq)
            self.senders[ident] = s
        else:
            self.senders.move_to_end(ident)
        self._dirty = True

    def _nack(self, r: Reject, ident: str, addr) -> None:
        # an identity not yet accepted shares one small budget with all others like it
        s = self.senders.get(ident) or self._strangers
        now = self.clock_ns()
        s.nack_tokens = _refill(s.nack_tokens, s.nack_t_ns, now, NACK_RATE_HZ, NACK_BURST)
        s.nack_t_ns = now
        if s.nack_tokens < 1.0:
            return
        s.nack_tokens -= 1.0
        reply = {"v": 2, "type": "nack", "nack": r.seq, "id": ident, "reason": r.reason}
        if r.detail:
            reply.update(r.detail)
        self.nacks.append((reply, addr))

    def stats(self) -> dict:
        return {"t": "stats", "received": self.received, "accepted": self.accepted,
                "coalesced": self.coalesced,
                "rejects": {k: self.rejects[k] for k in REASONS if self.rejects[k]}}


def _skew(seq_us: int, wall_us: int) -> dict:
    """Which clock looks wrong, for a clock_window NACK: the robot's when the kernel says it is not
    synchronised, else the sender's."""
    skew = (seq_us - wall_us) / 1e6
    synced = robot_clock_synced()
    return {"skew_s": round(skew, 3), "clock": "robot" if synced is False else "sender",
            "robot_clock_synced": synced}


class Lanes:
    """A socket of its own for each authenticated sender: bound to the teleop port too (SO_REUSEPORT)
    and connected to the sender's address, so the kernel queues that sender's datagrams apart from the
    shared socket's (Linux prefers a connected socket's exact match). A storm from other addresses can
    fill the shared queue and be dropped there, never this one. One lane per identity in the gate's
    table (bounded by ``max_senders``), made only after an authenticated datagram was accepted. Each
    lane counts what it refused (junk spoofed from the sender's own address) and what the kernel dropped
    when it was full (SO_RXQ_OVFL)."""

    def __init__(self, udp: socket.socket, poller):
        self.local = udp.getsockname()
        self.family = udp.family
        self.poller = poller
        self.by_id: dict[str, tuple[socket.socket, tuple]] = {}
        self.by_fd: dict[int, tuple[str, socket.socket]] = {}
        self.counts: dict[str, list[int]] = {}   # ident -> [rejected, dropped by the kernel]

    def open(self, ident: str, addr, known) -> None:
        lane = self.by_id.get(ident)
        if lane is not None and lane[1] == tuple(addr[:2]):
            return
        if lane is not None:
            self._close(ident)
        for other in [i for i in self.by_id if i not in known]:  # evicted from the gate's table
            self._close(other)
            self.counts.pop(other, None)
        s = socket.socket(self.family, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            except OSError:
                pass
            s.bind(self.local)
            s.connect(tuple(addr[:2]))
            s.setblocking(False)
        except OSError:
            s.close()
            return  # no lane: this sender stays on the shared socket
        self.by_id[ident] = (s, tuple(addr[:2]))
        self.by_fd[s.fileno()] = (ident, s)
        self.counts.setdefault(ident, [0, 0])
        self.poller.register(s.fileno(), select.POLLIN)

    def _close(self, ident: str) -> None:
        s, _ = self.by_id.pop(ident)
        self.by_fd.pop(s.fileno(), None)
        self.poller.unregister(s.fileno())
        s.close()

    def stats(self) -> dict:
        return {i: {"rejected": c[0], "dropped": c[1]} for i, c in self.counts.items() if c[0] or c[1]}


def _recv(sock, bufsize: int):
    """One datagram with the socket's kernel drop counter (None where the kernel gives none)."""
    data, anc, _, addr = sock.recvmsg(bufsize, socket.CMSG_SPACE(4))
    drops = None
    for level, kind, value in anc:
        if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
            drops = int.from_bytes(value[:4], sys.byteorder)
    return data, addr, drops


def _recv_console(sock, bufsize: int):
    """One console datagram, its sender's address (for the reply; None when unbound) and the sender's
    (pid, uid) from SCM_CREDENTIALS (None if the kernel attached none)."""
    data, anc, _, addr = sock.recvmsg(bufsize, socket.CMSG_SPACE(12))
    cred = None
    for level, kind, value in anc:
        if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS and len(value) >= 12:
            pid, uid, _gid = struct.unpack("3i", value[:12])
            cred = (pid, uid)
    return data, addr, cred


def serve(gate: Gate, udp: socket.socket, pipe: socket.socket, control, session: dict,
          doors: list[tuple[str, socket.socket]] = (), console: socket.socket | None = None) -> None:
    """The gate's main loop: after each poll, one datagram from each ready lane, fleet door, the console
    and the shared socket in turn (true round-robin: a flood in one costs every other one check per
    round; the next poll adds what became ready meanwhile), then housekeeping; ends when ``control`` (the daemon's end
    of a pipe) closes, i.e. when the daemon stops or dies."""
    udp.setblocking(False)
    try:
        udp.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    except OSError:
        pass
    last_stats = last_save = 0.0
    sent_stats = None
    sent_rejects = -1
    poller = select.poll()
    poller.register(udp.fileno(), select.POLLIN)
    poller.register(control.fileno(), select.POLLIN | select.POLLHUP)
    for _, d in doors:
        d.setblocking(False)
        poller.register(d.fileno(), select.POLLIN)
    if console is not None:
        console.setblocking(False)
        poller.register(console.fileno(), select.POLLIN)
    lanes = Lanes(udp, poller) if gate.keyed else None
    bufsize = max(2048, gate.max_bytes + 1)  # a larger datagram is cut to this, and still too large
    door_counts = {name: [0, 0] for name, _ in doors}   # name -> [received, rejected]
    shared_dropped = [0]

    def send(msg: dict) -> None:
        try:
            pipe.send(json.dumps(msg).encode())
        except OSError:
            pass

    def full_stats() -> dict:
        st = gate.stats()
        if lanes is not None:
            st["lanes"] = lanes.stats()
        if doors:
            st["doors"] = {n: {"received": c[0], "rejected": c[1]} for n, c in door_counts.items()}
        st["shared_dropped"] = shared_dropped[0]
        return st

    def sync_stats() -> None:
        # counters current at each reply: the daemon gets them before the command or NACK they precede
        nonlocal sent_rejects, sent_stats
        if gate.reject_count != sent_rejects:
            sent_rejects = gate.reject_count
            sent_stats = full_stats()
            send(sent_stats)

    def one(data, addr, shared: bool, door: tuple | None = None,
            cons: tuple | None = None) -> TeleopCommand | None:
        """``cons``: a console datagram's (reply address, uid)."""
        cmd = gate.handle(data, addr, door=door is not None, uid=cons[1] if cons else None)
        if cmd is not None or gate.nacks:
            sync_stats()
        if cmd is not None:
            msg = {"t": "cmd", "seq": cmd.seq, "id": cmd.sender, "kid": cmd.kid, "role": cmd.role,
                   "vx": cmd.vx, "vy": cmd.vy, "wz": cmd.wz, "mode": cmd.mode, "estop": cmd.estop,
                   "reset": cmd.reset, "to": cmd.to}
            if door is not None:
                msg["door"], msg["via"] = door[1], door[0]
            elif cons is not None:
                msg["console"], msg["uid"] = _enc_addr(cons[0]), cons[1]
            else:
                msg["addr"] = list(addr[:2])
            send(msg)
            if shared and lanes is not None:
                lanes.open(cmd.ident, addr, gate.senders)
        for reply, to in gate.nacks:
            reply.update(session)
            if door is not None:
                send({"t": "nack", "door": door[1], "via": door[0], "reply": reply})
            elif cons is not None:
                if cons[0] is not None:
                    try:
                        console.sendto(encode_reply(reply, None), cons[0])
                    except OSError:
                        pass
            else:
                try:
                    udp.sendto(encode_reply(reply, gate.reply_key), to)
                except OSError:
                    pass
        gate.nacks.clear()
        return cmd

    def take(kind, entry) -> bool:
        """One datagram from a lane, a door or the shared socket; False when it had none."""
        if kind == "lane":
            ident, lane = entry
            try:
                data, addr, drops = _recv(lane, bufsize)
            except OSError:
                return False
            if one(data, addr, False) is None and gate.last_reason in PRE_AUTH:
                c = lanes.counts.get(ident)
                if c is not None:
                    c[0] += 1
            if drops is not None and ident in lanes.counts:
                lanes.counts[ident][1] = drops
        elif kind == "console":
            try:
                data, addr, cred = _recv_console(console, bufsize)
            except OSError:
                return False
            pid, uid = cred if cred is not None else (0, None)
            one(data, ("console", pid), False, cons=(addr or None, uid))
        elif kind == "door":
            name, d = entry
            try:
                m = d.recv(bufsize + DOOR_TAG)
            except OSError:
                return False
            door_counts[name][0] += 1
            tag = int.from_bytes(m[:DOOR_TAG], "big")
            if one(m[DOOR_TAG:], ("fleet", 0), False, (name, tag)) is None and gate.last_reason != "coalesced":
                door_counts[name][1] += 1
        else:
            try:
                data, addr, drops = _recv(udp, bufsize)
            except OSError:  # BlockingIOError included: the queue is empty
                return False
            if drops is not None:
                shared_dropped[0] = drops
            one(data, addr, True)
        return True

    sources = {udp.fileno(): ("shared", None)}
    sources.update({d.fileno(): ("door", (name, d)) for name, d in doors})
    if console is not None:
        sources[console.fileno()] = ("console", None)
    send({"t": "ready", "pid": os.getpid()})
    busy = False
    while True:
        events = dict(poller.poll(0 if busy else 100))
        if control.fileno() in events:
            if not os.read(control.fileno(), 4096):
                break
        # true round-robin: one datagram from each ready lane, door, the console and the shared socket in
        # turn, then poll again, so junk in one (an Ed25519 check each) costs every other one check per
        # round, never a batch, and a source that becomes ready meanwhile waits at most one round
        busy = False
        for fd in events:
            entry = sources.get(fd)
            if entry is None and lanes is not None and fd in lanes.by_fd:
                entry = ("lane", lanes.by_fd[fd])
            if entry is not None and take(*entry):
                busy = True  # more may be waiting: poll again without waiting
        now = time.monotonic()
        if now - last_stats >= STATS_INTERVAL_S:
            last_stats = now
            st = full_stats()
            if st != sent_stats:
                sent_stats = st
                sent_rejects = gate.reject_count
                send(st)
        if now - last_save >= SAVE_INTERVAL_S:
            last_save = now
            _save(gate, pipe)
    _save(gate, pipe)
    send(full_stats())


def _enc_addr(addr):
    """A console sender's address for the JSON pipe (see ``server.console_addr``)."""
    if isinstance(addr, bytes):
        return ["b", addr.hex()]
    return ["s", addr] if addr else None


def _save(gate: Gate, pipe) -> None:
    try:
        gate.save()
    except OSError as e:
        try:
            pipe.send(json.dumps({"t": "error", "message": f"cannot save teleop state: {e}"}).encode())
        except OSError:
            pass


def main() -> None:
    """The child process: ``python -m spiderbot_rt.teleop.gate UDP_FD PIPE_FD [NAME=DOOR_FD ...]
    [console=FD]``; its settings (key included, never in argv) arrive as one JSON line on stdin, which
    then stays open until the end."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon decides when the gate ends
    udp_fd, pipe_fd = int(sys.argv[1]), int(sys.argv[2])
    doors = [(a.split("=")[0], socket.socket(fileno=int(a.split("=")[1]))) for a in sys.argv[3:]]
    console = next((d for name, d in doors if name == "console"), None)
    doors = [(name, d) for name, d in doors if name != "console"]
    line = sys.stdin.buffer.readline()
    setup = json.loads(line)
    try:
        # never real-time, whatever the daemon runs as: a storm must not take a core from the loop
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        os.nice(setup.get("nice", 0))
        # the daemon may be pinned to a core (the systemd unit's CPUAffinity): the gate belongs elsewhere
        others = set(range(os.cpu_count() or 1)) - set(setup.get("daemon_cpus", ()))
        if others:
            os.sched_setaffinity(0, others)
    except (OSError, AttributeError, ValueError):
        pass
    if setup.get("keys") is not None:
        key = KeyTable({kid: (role, bytes.fromhex(pub)) for kid, role, pub in setup["keys"]})
    else:
        key = bytes.fromhex(setup["key"]) if setup.get("key") is not None else None
    udp = socket.socket(fileno=udp_fd)
    pipe = socket.socket(fileno=pipe_fd)
    gate = Gate(key, max_packet_bytes=setup["max_packet_bytes"], max_rate_hz=setup["max_rate_hz"],
                max_senders=setup["max_senders"], clock_window_s=setup["clock_window_s"],
                state_path=setup.get("state_path", ""), robot=setup.get("robot", "spiderbot"),
                fleet=bool(setup.get("fleet", False)), console_uids=setup.get("console_uids"),
                nack_unkeyed=bool(setup.get("nack_unkeyed", False)))
    serve(gate, udp, pipe, sys.stdin, setup.get("session", {}), doors, console)


if __name__ == "__main__":
    main()
