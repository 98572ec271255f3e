"""The teleop gate: reads, authenticates and filters every datagram, in its own process.

The daemon's interpreter never touches a datagram that did not pass: the gate runs as a child process
(``python -m spiderbot_rt.teleop.gate``) sharing the daemon's UDP socket and a Unix datagram socket to
it, so a storm of any size costs the control loop only CPU on other cores, never its interpreter lock.
Order of checks (``Gate.handle``): size -> authenticate -> parse (the signed target ``to`` included:
another robot's datagram is refused before its sequence number counts) -> per-sender sequence (and, with
a key, the clock window) -> per-sender rate -> a total rate. Accepted commands go to the daemon; an
authenticated sender's rejected datagram gets a NACK (itself rate-limited); everything else is counted.

Tables are bounded: at most ``max_senders`` identities, the least recently accepted one evicted when a
new one comes (its last sequence number raises a floor that every new identity must pass, so an
eviction never re-opens a replay). With a key the per-identity sequence numbers are saved to
``<state_dir>/teleop_seq.json`` (at most every ``SAVE_INTERVAL_S`` and at exit), so a restart does not
re-open old datagrams either.
"""

from __future__ import annotations

import collections
import hmac
import json
import os
import select
import socket
import sys
import time

from .wire import MAC_HEX, REASONS, Reject, TeleopCommand, encode_reply, parse, sign

SAVE_INTERVAL_S = 1.0
STATS_INTERVAL_S = 0.25
BATCH = 256          # datagrams handled between housekeeping checks
BURST = 10           # token bucket depth per sender
NACK_RATE_HZ = 10.0  # NACKs per sender and second at most (a NACK must not be a reflector)
STATE_FILE = "teleop_seq.json"


class _Sender:
    __slots__ = ("seq", "tokens", "t_ns", "nack_tokens", "nack_t_ns")

    def __init__(self, seq: int, now_ns: int):
        self.seq = seq
        self.tokens = float(BURST)
        self.t_ns = now_ns
        self.nack_tokens = 5.0
        self.nack_t_ns = now_ns


class Gate:
    """The checks, without I/O: ``handle(data, addr)`` -> an accepted TeleopCommand, or None (and a
    NACK to send, in ``self.nacks``)."""

    def __init__(self, key: bytes | None, *, max_packet_bytes: int = 512, max_rate_hz: float = 200.0,
                 max_senders: int = 64, clock_window_s: float = 60.0, state_path: str = "",
                 robot: str = "spiderbot", fleet: bool = False,
                 clock_ns=time.monotonic_ns, wall_us=lambda: time.time_ns() // 1000):
        self.key = key
        self.robot = robot    # the name a datagram's "to" must carry ("*" too when in a fleet)
        self.fleet = fleet
        self.max_bytes = max_packet_bytes
        self.rate = max_rate_hz
        self.total_rate = 4 * max_rate_hz
        self.max_senders = max_senders
        self.window_us = int(clock_window_s * 1e6)
        self.state_path = state_path if key is not None else ""
        self.clock_ns = clock_ns
        self.wall_us = wall_us
        self.senders: collections.OrderedDict[str, _Sender] = collections.OrderedDict()
        self.floor = -1          # raised by evictions: a new identity's seq must be above it
        self.rejects = collections.Counter()
        self.accepted = 0
        self.received = 0
        self.nacks: list[tuple[dict, tuple]] = []
        self._total = (float(BURST), clock_ns())
        self._strangers = _Sender(-1, clock_ns())
        self._dirty = False
        self._loaded: dict[str, int] = {}
        if self.state_path:
            self._load()

    # -- persistence ------------------------------------------------------------------------------
    def _load(self) -> None:
        try:
            with open(self.state_path, encoding="utf-8") as f:
                saved = json.load(f)
            senders = dict(saved.get("senders", {}))
            floor = saved.get("floor", -1)
        except FileNotFoundError:
            return
        except (OSError, ValueError, AttributeError, TypeError):
            senders, floor = {}, -1  # unreadable: the clock window alone still refuses older datagrams
        pad = int(SAVE_INTERVAL_S * 1e6) + 1  # seqs accepted after the last save are below this
        known = sorted(((seq, ident) for ident, seq in senders.items()
                        if isinstance(ident, str) and isinstance(seq, int)), reverse=True)
        for seq, ident in known[:self.max_senders]:
            self._loaded[ident] = seq + pad
        dropped = [seq for seq, _ in known[self.max_senders:]]
        top = max([floor if isinstance(floor, int) else -1, *dropped])
        if top >= 0:
            self.floor = top + pad

    def save(self) -> None:
        if not self.state_path or not self._dirty:
            return
        table = dict(self._loaded)
        table.update({k: s.seq for k, s in self.senders.items()})
        if len(table) > self.max_senders:  # keep the newest; the rest raise the floor
            ranked = sorted(table.items(), key=lambda kv: kv[1], reverse=True)
            table = dict(ranked[:self.max_senders])
            self.floor = max(self.floor, ranked[self.max_senders][1])
        tmp = self.state_path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump({"v": 1, "saved_us": self.wall_us(), "floor": self.floor, "senders": table}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.state_path)
        self._dirty = False

    # -- the checks -------------------------------------------------------------------------------
    def handle(self, data: bytes, addr) -> TeleopCommand | None:
        self.received += 1
        key = self.key
        if key is not None:  # the storm's path: size and MAC first, without raising anything
            n = len(data)
            if n > self.max_bytes:
                self.rejects["too_large"] += 1
                return None
            if n < MAC_HEX + 2 or data[-MAC_HEX - 1] != 0x0A:
                self.rejects["unsigned"] += 1
                return None
            if not hmac.compare_digest(sign(key, data[:-MAC_HEX - 1]), data[-MAC_HEX:]):
                self.rejects["bad_hmac"] += 1
                return None
        try:
            cmd = parse(data, self.key, self.max_bytes, f"{addr[0]}:{addr[1]}", self.robot, self.fleet)
            self._admit(cmd)
        except Reject as r:
            self.rejects[r.reason] += 1
            if r.sender is not None:
                self._nack(r, addr)
            return None
        except Exception:  # noqa: BLE001  a bug here must cost one datagram, not the gate
            self.rejects["internal"] += 1
            return None
        self.accepted += 1
        return cmd

    def _admit(self, cmd: TeleopCommand) -> None:
        who = cmd.sender if self.key is not None else None
        now = self.clock_ns()
        if self.key is not None and abs(cmd.seq - self.wall_us()) > self.window_us:
            raise Reject("clock_window", who, cmd.seq)
        s = self.senders.get(cmd.sender)
        last = s.seq if s is not None else self._loaded.get(cmd.sender, self.floor)
        if cmd.seq <= last:
            raise Reject("duplicate_seq" if cmd.seq == last else "old_seq", who, cmd.seq)
        if s is None:
            s = _Sender(-1, now)
        s.tokens = min(float(BURST), s.tokens + (now - s.t_ns) * 1e-9 * self.rate)
        s.t_ns = now
        if s.tokens < 1.0:
            raise Reject("rate", who, cmd.seq)
        tokens, t = self._total
        tokens = min(4.0 * BURST, tokens + (now - t) * 1e-9 * self.total_rate)
        if tokens < 1.0:
            self._total = (tokens, now)
            raise Reject("rate_total", who, cmd.seq)
        self._total = (tokens - 1.0, now)
        s.tokens -= 1.0
        s.seq = cmd.seq
        if cmd.sender not in self.senders:
            self._loaded.pop(cmd.sender, None)
            while len(self.senders) >= self.max_senders:
                _, old = self.senders.popitem(last=False)
                if self.key is not None:  # unsigned seqs are anyone's: no floor from them
                    self.floor = max(self.floor, old.seq)
            self.senders[cmd.sender] = s
        else:
            self.senders.move_to_end(cmd.sender)
        self._dirty = True

    def _nack(self, r: Reject, addr) -> None:
        # an identity not yet accepted shares one small budget with all others like it
        s = self.senders.get(r.sender) or self._strangers
        now = self.clock_ns()
        s.nack_tokens = min(5.0, s.nack_tokens + (now - s.nack_t_ns) * 1e-9 * NACK_RATE_HZ)
        s.nack_t_ns = now
        if s.nack_tokens < 1.0:
            return
        s.nack_tokens -= 1.0
        self.nacks.append(({"v": 2, "type": "nack", "nack": r.seq, "id": r.sender, "reason": r.reason},
                           addr))

    def stats(self) -> dict:
        return {"t": "stats", "received": self.received, "accepted": self.accepted,
                "rejects": {k: self.rejects[k] for k in REASONS if self.rejects[k]}}


class Lanes:
    """A socket of its own for each authenticated sender: bound to the teleop port too (SO_REUSEPORT)
    and connected to the sender's address, so the kernel queues that sender's datagrams apart from the
    shared socket's (Linux prefers a connected socket's exact match). A storm from other addresses can
    fill the shared queue and be dropped there, never this one. One lane per identity in the gate's
    table (bounded by ``max_senders``), made only after an authenticated datagram was accepted."""

    def __init__(self, udp: socket.socket, poller):
        self.local = udp.getsockname()
        self.family = udp.family
        self.poller = poller
        self.by_id: dict[str, tuple[socket.socket, tuple]] = {}
        self.by_fd: dict[int, socket.socket] = {}

    def open(self, ident: str, addr, known) -> None:
        lane = self.by_id.get(ident)
        if lane is not None and lane[1] == tuple(addr[:2]):
            return
        if lane is not None:
            self._close(ident)
        for other in [i for i in self.by_id if i not in known]:  # evicted from the gate's table
            self._close(other)
        s = socket.socket(self.family, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
            s.bind(self.local)
            s.connect(tuple(addr[:2]))
            s.setblocking(False)
        except OSError:
            s.close()
            return  # no lane: this sender stays on the shared socket
        self.by_id[ident] = (s, tuple(addr[:2]))
        self.by_fd[s.fileno()] = s
        self.poller.register(s.fileno(), select.POLLIN)

    def _close(self, ident: str) -> None:
        s, _ = self.by_id.pop(ident)
        self.by_fd.pop(s.fileno(), None)
        self.poller.unregister(s.fileno())
        s.close()


def serve(gate: Gate, udp: socket.socket, pipe: socket.socket, control, session: dict) -> None:
    """The gate's main loop: the senders' own lanes first, then a bounded batch from the shared socket,
    then housekeeping; ends when ``control`` (the daemon's end of a pipe) closes, i.e. when the daemon
    stops or dies."""
    udp.setblocking(False)
    last_stats = last_save = 0.0
    sent_stats = None
    poller = select.poll()
    poller.register(udp.fileno(), select.POLLIN)
    poller.register(control.fileno(), select.POLLIN | select.POLLHUP)
    lanes = Lanes(udp, poller) if gate.key is not None else None
    bufsize = max(2048, gate.max_bytes + 1)  # a larger datagram is cut to this, and still too large

    def one(sock, data, addr, shared: bool) -> None:
        cmd = gate.handle(data, addr)
        if cmd is not None:
            msg = {"t": "cmd", "seq": cmd.seq, "id": cmd.sender, "vx": cmd.vx, "vy": cmd.vy,
                   "wz": cmd.wz, "mode": cmd.mode, "estop": cmd.estop, "reset": cmd.reset,
                   "to": cmd.to, "addr": list(addr[:2])}
            try:
                pipe.send(json.dumps(msg).encode())
            except OSError:
                pass
            if shared and lanes is not None:
                lanes.open(cmd.sender, addr, gate.senders)
        if gate.nacks:
            for reply, to in gate.nacks:
                reply.update(session)
                try:
                    udp.sendto(encode_reply(reply, gate.key), to)
                except OSError:
                    pass
            gate.nacks.clear()

    pipe.send(json.dumps({"t": "ready", "pid": os.getpid()}).encode())
    while True:
        events = dict(poller.poll(100))
        if control.fileno() in events:
            if not os.read(control.fileno(), 4096):
                break
        if lanes is not None:
            for fd in events:
                lane = lanes.by_fd.get(fd)
                for _ in range(16 if lane is not None else 0):
                    try:
                        data, addr = lane.recvfrom(bufsize)
                    except OSError:
                        break
                    one(lane, data, addr, False)
        for _ in range(BATCH):
            try:
                data, addr = udp.recvfrom(bufsize)
            except OSError:  # BlockingIOError included: the queue is empty
                break
            one(udp, data, addr, True)
        now = time.monotonic()
        if now - last_stats >= STATS_INTERVAL_S:
            last_stats = now
            st = gate.stats()
            if st != sent_stats:
                sent_stats = st
                try:
                    pipe.send(json.dumps(st).encode())
                except OSError:
                    pass
        if now - last_save >= SAVE_INTERVAL_S:
            last_save = now
            _save(gate, pipe)
    _save(gate, pipe)
    try:
        pipe.send(json.dumps(gate.stats()).encode())
    except OSError:
        pass


def _save(gate: Gate, pipe) -> None:
    try:
        gate.save()
    except OSError as e:
        try:
            pipe.send(json.dumps({"t": "error", "message": f"cannot save teleop state: {e}"}).encode())
        except OSError:
            pass


def main() -> None:
    """The child process: ``python -m spiderbot_rt.teleop.gate UDP_FD PIPE_FD``; its settings (key
    included, never in argv) arrive as one JSON line on stdin, which then stays open until the end."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon decides when the gate ends
    udp_fd, pipe_fd = int(sys.argv[1]), int(sys.argv[2])
    line = sys.stdin.buffer.readline()
    cfg = json.loads(line)
    try:
        # never real-time, whatever the daemon runs as: a storm must not take a core from the loop
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        os.nice(cfg.get("nice", 0))
        # the daemon may be pinned to a core (the systemd unit's CPUAffinity): the gate belongs elsewhere
        others = set(range(os.cpu_count() or 1)) - set(cfg.get("daemon_cpus", ()))
        if others:
            os.sched_setaffinity(0, others)
    except (OSError, AttributeError, ValueError):
        pass
    key = bytes.fromhex(cfg["key"]) if cfg.get("key") is not None else None
    udp = socket.socket(fileno=udp_fd)
    pipe = socket.socket(fileno=pipe_fd)
    gate = Gate(key, max_packet_bytes=cfg["max_packet_bytes"], max_rate_hz=cfg["max_rate_hz"],
                max_senders=cfg["max_senders"], clock_window_s=cfg["clock_window_s"],
                state_path=cfg.get("state_path", ""), robot=cfg.get("robot", "spiderbot"),
                fleet=bool(cfg.get("fleet", False)))
    serve(gate, udp, pipe, sys.stdin, cfg.get("session", {}))


if __name__ == "__main__":
    main()
