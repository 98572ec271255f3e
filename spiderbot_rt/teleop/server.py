"""The teleop server, the daemon's side: the command source of the control loop and a TickObserver.

Datagrams are read, authenticated and filtered by the gate, a child process (``gate.py``); this side
sees only accepted commands, over a Unix socket, in a small thread that also sends the status replies.
``latest(now_ns)`` never waits. A command older than the timeout (PX4's 0.5 s default) reads as stale
with zero velocity, and the loop stands.

E-stop and reset are edge events the loop cannot miss: each is queued until a ``latest()`` call has
returned it (an e-stop drops any reset queued before it; a reset that comes after an e-stop is
delivered on the call after the e-stop's), and the e-stop stays latched in every command until a reset
has been delivered. Status replies are built from the newest TickRecord (``on_tick`` only keeps the
reference) and the SessionInfo, and carry every documented field from the first reply on.

The server knows its robot's name (``robot``: fleet.name when the fleet is on, else the config's
``robot``) and whether it is in a fleet; the gate refuses datagrams addressed to anything else. A
command forwarded by the fleet link arrives from the forwarder's own loopback socket, which the link
registers (``fleet_sources``): its source then reads ``fleet:<id>``, not ``udp:<id>``. That is a label
only; the checks are the same whichever socket a datagram came from.
"""

from __future__ import annotations

import collections
import errno
import json
import logging
import math
import os
import secrets
import select
import socket
import subprocess
import sys
import threading
import time

from ..control.loop import Command
from .wire import REASONS, VERSION, TeleopError, encode_reply, load_key, printable

log = logging.getLogger("spiderbot.teleop")
LOOPBACK = ("127.0.0.1", "::1", "localhost")
REJECT_LOG_INTERVAL_S = 10.0


def default_state_dir() -> str:
    """$SPIDERBOT_STATE_DIR, else systemd's StateDirectory, else /var/lib/spiderbot where writable, else
    the user's state directory (where the safety latch lives too)."""
    if os.environ.get("SPIDERBOT_STATE_DIR"):
        return os.environ["SPIDERBOT_STATE_DIR"]
    if os.environ.get("STATE_DIRECTORY"):
        return os.environ["STATE_DIRECTORY"].split(":")[0]
    if os.access("/var/lib/spiderbot", os.W_OK):
        return "/var/lib/spiderbot"
    return os.path.join(os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state"), "spiderbot")


class TeleopServer:
    def __init__(self, config, timeout_s: float = 0.5, *, fallback=None, clock_ns=time.monotonic_ns,
                 state_dir: str | None = None, nice: int = 0, robot: str = "spiderbot", fleet: bool = False):
        self.cfg = config
        self.timeout_ns = int(timeout_s * 1e9)
        self.fallback = fallback
        self.clock_ns = clock_ns
        self.nice = nice
        self.key = load_key(config.key_file) if config.key_file else None
        # loopback unless a key is configured; anything else without a key needs an explicit opt-in
        bind = config.bind or ("0.0.0.0" if self.key is not None else "127.0.0.1")
        if self.key is None and bind not in LOOPBACK:
            if not config.allow_unauthenticated:
                raise TeleopError(f"teleop bind {bind} without a key: set teleop.key_file, or "
                                  "allow_unauthenticated: true to accept anyone on the network")
            log.warning("teleop listening on %s WITHOUT authentication", bind)
        self.state_path = ""
        if self.key is not None:
            d = state_dir if state_dir is not None else (config.state_dir or default_state_dir())
            try:
                os.makedirs(d, mode=0o700, exist_ok=True)
            except OSError as e:
                raise TeleopError(f"teleop.state_dir {d}: {e.strerror or e}") from None
            if not os.access(d, os.W_OK):
                raise TeleopError(f"teleop.state_dir {d} is not writable (the replay state lives there)")
            self.state_path = os.path.join(d, "teleop_seq.json")
        family = socket.AF_INET6 if ":" in bind else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            port = config.port
            if self.key is not None:
                # the gate gives each authenticated sender its own socket on this port (SO_REUSEPORT);
                # a plain bind first, so that a port already taken is still an error
                probe = socket.socket(family, socket.SOCK_DGRAM)
                try:
                    probe.bind((bind, port))
                    port = probe.getsockname()[1]
                finally:
                    probe.close()
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            self.sock.bind((bind, port))
        except OSError as e:
            self.sock.close()
            hint = (" (another spiderbot-rt running?): stop it, set teleop.port, or pass --no-teleop"
                    if e.errno == errno.EADDRINUSE else "")
            raise TeleopError(f"teleop cannot listen on {bind or '127.0.0.1'}:{config.port}: "
                              f"{e.strerror or e}{hint}") from None
        self.address = self.sock.getsockname()
        self.session_id = secrets.token_hex(4)  # tells a client that the daemon restarted
        self.robot = robot      # the name in every status reply, and the "to" the gate takes
        self.fleet = fleet      # in a fleet: "to": "*" is taken too
        self.fleet_sources: set[tuple] = set()  # (host, port) of the fleet link's forwarders
        self.rate_hz: float | None = None
        self.accepted = 0
        self.gate_stats: dict = {"received": 0, "accepted": 0, "rejects": {}}
        self._record = None
        self._latest: tuple[dict, int] | None = None
        self._edges: collections.deque = collections.deque()
        self._latched = False
        self._delivered = {"estop": None, "reset": None}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._proc: subprocess.Popen | None = None
        self._pipe: socket.socket | None = None
        self._gate_lost = False
        self._rejects_logged = (0, 0.0)

    # -- the gate process ---------------------------------------------------------------------------
    def start(self, pump_thread: bool = True) -> "TeleopServer":
        """Start the gate process (and, unless told not to, the thread that pumps its messages)."""
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        mine.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        import spiderbot_rt
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(spiderbot_rt.__file__)))
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        fds = (self.sock.fileno(), theirs.fileno())
        self._proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.teleop.gate", *map(str, fds)],
                                      stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, pass_fds=fds, env=env)
        theirs.close()
        self._pipe = mine
        settings = {"key": self.key.hex() if self.key is not None else None,
                    "max_packet_bytes": self.cfg.max_packet_bytes, "max_rate_hz": self.cfg.max_rate_hz,
                    "max_senders": self.cfg.max_senders, "clock_window_s": self.cfg.clock_window_s,
                    "state_path": self.state_path, "nice": self.nice, "daemon_cpus": _daemon_cpus(),
                    "robot": self.robot, "fleet": self.fleet,
                    "session": {"session": self.session_id, "robot": self.robot}}
        self._proc.stdin.write(json.dumps(settings).encode() + b"\n")
        self._proc.stdin.flush()
        ready = select.select([mine], [], [], 15.0)[0]
        msg = json.loads(mine.recv(65536)) if ready else {}
        if msg.get("t") != "ready":
            self._end_gate()
            raise TeleopError("the teleop gate process did not start")
        if pump_thread:
            self._thread = threading.Thread(target=self._run, name="teleop", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.pump(0.1)
            if self._proc is not None and self._proc.poll() is not None and not self._gate_lost:
                self._gate_lost = True  # commands go stale and the loop stands: fail safe
                log.error("the teleop gate process ended (exit %s): teleop is off", self._proc.returncode)

    def pump(self, timeout: float = 0.0, limit: int = 1000) -> int:
        """Handle the gate's pending messages (waiting up to ``timeout`` for the first); returns how many
        commands were accepted."""
        n = 0
        if self._pipe is None or not select.select([self._pipe], [], [], timeout)[0]:
            return 0
        for _ in range(limit):
            try:
                raw = self._pipe.recv(65536, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            msg = json.loads(raw)
            kind = msg.get("t")
            if kind == "cmd":
                self._accept(msg)
                n += 1
            elif kind == "stats":
                self.gate_stats = msg
                self._log_rejects()
            elif kind == "error":
                log.error("teleop: %s", msg.get("message"))
        return n

    def pump_until(self, accepted: int, timeout: float = 5.0) -> bool:
        """Tests and tools: pump until ``accepted`` commands in all, or ``timeout`` s."""
        end = time.monotonic() + timeout
        while self.accepted < accepted and time.monotonic() < end:
            self.pump(min(0.05, max(0.0, end - time.monotonic())))
        return self.accepted >= accepted

    def _log_rejects(self) -> None:
        total = sum(self.gate_stats.get("rejects", {}).values())
        logged, t = self._rejects_logged
        now = time.monotonic()
        if total > logged and now - t >= REJECT_LOG_INTERVAL_S:
            self._rejects_logged = (total, now)
            log.warning("teleop: %d datagrams rejected so far (%s)", total, _reasons(self.gate_stats))

    def _accept(self, msg: dict) -> None:
        now = self.clock_ns()
        who = printable(msg["id"])
        via = "fleet" if tuple(msg["addr"]) in self.fleet_sources else "udp"
        msg["source"] = f"{via}:{who}"
        edge = None
        with self._lock:
            self.accepted += 1
            self._latest = (msg, now)
            if msg["estop"]:
                if not self._latched:  # a client repeats its e-stop until a reset: one edge per latch
                    edge = "estop"
                    self._latched = True
                    # a reset queued before this e-stop is superseded by it
                    self._edges = collections.deque(e for e in self._edges if e[0] != "reset")
                    self._edges.append(("estop", msg))
            elif msg["reset"]:
                edge = "reset"
                self._edges.append(("reset", msg))
        if edge == "estop":
            log.warning("teleop e-stop from %s (%s %s:%s, seq %d)", who, via, *msg["addr"], msg["seq"])
        elif edge == "reset":
            log.warning("teleop reset from %s (%s %s:%s, seq %d)", who, via, *msg["addr"], msg["seq"])
        try:
            self.sock.sendto(encode_reply(self.status(msg["seq"], msg["id"]), self.key), tuple(msg["addr"]))
        except OSError:
            pass

    def status(self, ack: int | None = None, sender: str | None = None) -> dict:
        """The status reply: every documented field, null/"INIT" before the loop's first record."""
        rec = self._record
        with self._lock:
            latched = self._latched or any(e[0] == "estop" for e in self._edges)
            delivered = dict(self._delivered)
        bat = rec.battery_v if rec is not None else float("nan")
        return {
            "v": VERSION, "type": "status", "ack": ack, "id": sender, "robot": self.robot,
            "session": self.session_id, "state": rec.state if rec is not None else "INIT",
            "torque_on": rec.torque_on if rec is not None else None,
            "battery_v": round(bat, 2) if math.isfinite(bat) else None,
            "rate_hz": self.rate_hz, "tick": rec.tick if rec is not None else None,
            "faults": list(rec.faults)[-5:] if rec is not None else [],
            "estop_latched": latched or (rec is not None and rec.state == "ESTOP"),
            "last_estop": delivered["estop"], "last_reset": delivered["reset"],
            "accepted": self.accepted, "rejects": dict(self.gate_stats.get("rejects", {})),
        }

    # -- the loop's side ----------------------------------------------------------------------------
    def latest(self, now_ns: int) -> Command:
        """The command the loop uses this tick (read, never waited for)."""
        with self._lock:
            if self._edges:
                kind, m = self._edges.popleft()
                source = m["source"]
                self._delivered[kind] = m["seq"]
                if kind == "estop":
                    return Command(0.0, 0.0, 0.0, "stand", True, False, source, m["seq"], True)
                self._latched = False
                return Command(0.0, 0.0, 0.0, "stand", False, True, source, m["seq"], True)
            acc, latched = self._latest, self._latched
        if acc is None:
            if self.fallback is not None:
                c = self.fallback.latest(now_ns)
                return Command(c.vx, c.vy, c.wz, c.mode, latched or c.estop, c.reset, c.source, 0, c.fresh)
            return Command(fresh=False, estop=latched, source="none")
        m, t = acc
        source = m["source"]
        if now_ns - t > self.timeout_ns:  # stale: zero velocity, the loop stands
            return Command(0.0, 0.0, 0.0, "stand", latched, False, source, m["seq"], False)
        return Command(m["vx"], m["vy"], m["wz"], m["mode"], latched, False, source, m["seq"], True)

    def on_start(self, session) -> None:
        self.rate_hz = session.rate_hz  # the robot's name is the one the gate checks, set at start

    def on_tick(self, record) -> None:
        self._record = record  # a reference only: replies read it in the teleop thread

    def on_stop(self, summary: dict) -> None:
        pass

    # -- the end --------------------------------------------------------------------------------------
    def _end_gate(self) -> None:
        if self._proc is None:
            return
        try:
            self._proc.stdin.close()  # the gate's signal to save its state and end
        except OSError:
            pass
        try:
            self._proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    def stop(self) -> dict:
        """End the gate and the thread; returns the counters for the run summary (also logged)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self._end_gate()
        if self._pipe is not None:
            self.pump(0.0)  # the gate's final counters
            self._pipe.close()
            self._pipe = None
        self.sock.close()
        out = {"accepted": self.accepted, "received": self.gate_stats.get("received", 0),
               "rejects": dict(self.gate_stats.get("rejects", {}))}
        if out["received"]:
            log.info("teleop: %d datagrams, %d accepted, rejected: %s", out["received"], out["accepted"],
                     _reasons(self.gate_stats) or "none")
        return out


def _daemon_cpus() -> list[int]:
    """The CPUs the daemon is pinned to, when it is pinned to fewer than all of them."""
    try:
        mine = os.sched_getaffinity(0)
    except (OSError, AttributeError):
        return []
    return sorted(mine) if len(mine) < (os.cpu_count() or 1) else []


def _reasons(stats: dict) -> str:
    r = stats.get("rejects", {})
    return ", ".join(f"{k} {r[k]}" for k in REASONS if r.get(k))
