"""The teleop server, the daemon's side: the command source of the control loop and a TickObserver.

Datagrams are read, authenticated and filtered by the gate, a child process (``gate.py``); this side
sees only accepted commands, over a Unix socket, in a small thread that also sends the status replies.
``latest(now_ns)`` never waits. A command older than the timeout (PX4's 0.5 s default) reads as stale
with zero velocity, and the loop stands.

E-stop and reset are edge events the loop cannot miss: each is queued until a ``latest()`` call has
returned it (an e-stop drops any reset queued before it, and is an edge of its own then even while
latched; a reset that comes after an e-stop is delivered on the call after the e-stop's), and the
e-stop stays latched in every command until a reset has been delivered. An e-stop datagram's
velocities are never a command: it reads as zero and stand. The moment the loop takes one, its sender gets a second status (``last_estop`` /
``last_reset`` = its seq), sent from the teleop thread. Status replies are built from the newest
TickRecord (``on_tick`` only keeps the reference) and the SessionInfo, and carry every documented field
from the first reply on.

A reset's authority is checked here, where the latch is known: with keys, only an operator or supervisor
key; while an e-stop is latched, by default (``teleop.reset_by: latcher``) only the key (or keys) that
latched it, whichever of its clients sends the reset, or a supervisor key (``reset_by: operator``: any operator). Without a key
the gate already took resets only from the robot's console. A refused reset is NACKed (``not_owner``),
counted and logged with who sent it. Who latched is forgotten only once a tick record after the
loop took a reset shows it out of ESTOP: the loop may refuse a reset (tilt, stale sensors, ...), and
then the latch is still theirs.

The server knows its robot's name (``robot``: fleet.name when the fleet is on, else the config's
``robot``) and whether it is in a fleet; the gate refuses datagrams addressed to anything else. In a
fleet the gate has two *doors* (Unix datagram sockets, ``own`` and ``fleet``: one per zenoh key) that
only the fleet link writes to (``door_send``); their answers go to ``fleet_reply(tag, reply)``, and a
command from a door reads ``fleet:<identity>`` as its source, not ``udp:<identity>``. The checks are the
same whichever way a datagram came.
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
from .wire import REASONS, VERSION, KeyTable, TeleopError, encode_reply, load_shared_key, printable

log = logging.getLogger("spiderbot.teleop")
LOOPBACK = ("127.0.0.1", "::1", "localhost")
DOORS = ("own", "fleet")   # the fleet link's ways in: spiderbot/<name>/cmd and spiderbot/fleet/cmd
REJECT_LOG_INTERVAL_S = 10.0
CONSOLE_FILE = "teleop.sock"       # without a key: the console socket, in the state directory
LATCH_FILE = "teleop_latch.json"   # who latched the e-stop (teleop.state_dir, beside teleop_seq.json)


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


def console_path(config, state_dir: str | None = None) -> str:
    """Where the console socket of a daemon with this teleop config is (``teleop.console_socket``, else
    ``teleop.sock`` in its state directory): the server binds it, the CLI client finds it."""
    if getattr(config, "console_socket", ""):
        return config.console_socket
    d = state_dir if state_dir is not None else (config.state_dir or default_state_dir())
    return os.path.join(d, CONSOLE_FILE)


def open_console(path: str) -> socket.socket:
    """The console: an AF_UNIX datagram socket at ``path`` (its directory made mode 700, the socket mode
    600), with SO_PASSCRED, so the kernel attaches each sender's credentials to its datagram when it is
    sent: who sent it is known, never guessed afterwards. A stale socket file (no daemon behind it) is
    replaced; a live one is an error."""
    d = os.path.dirname(path) or "."
    os.makedirs(d, mode=0o700, exist_ok=True)
    if os.path.lexists(path):
        import stat
        if not stat.S_ISSOCK(os.lstat(path).st_mode):
            raise OSError(errno.EEXIST, f"{path} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            probe.connect(path)
            raise OSError(errno.EADDRINUSE, "another daemon's console is there")
        except ConnectionRefusedError:
            os.unlink(path)  # nobody behind it: left by a daemon that died
        finally:
            probe.close()
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        old = os.umask(0o177)
        try:
            s.bind(path)
        finally:
            os.umask(old)
        os.chmod(path, 0o600)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
    except OSError:
        s.close()
        raise
    return s


class TeleopServer:
    def __init__(self, config, timeout_s: float = 0.5, *, fallback=None, clock_ns=time.monotonic_ns,
                 state_dir: str | None = None, nice: int = 0, robot: str = "spiderbot", fleet: bool = False):
        self.settings = config   # the teleop section
        self.timeout_ns = int(timeout_s * 1e9)
        self.fallback = fallback
        self.clock_ns = clock_ns
        self.nice = nice
        keys_file = getattr(config, "keys_file", "")
        if keys_file and config.key_file:
            raise TeleopError("teleop: set keys_file (per-operator keys) or key_file (one shared key), not both")
        self.table = KeyTable.load(keys_file) if keys_file else None
        self.key = self.table if self.table is not None else \
            (load_shared_key(config.key_file) if config.key_file else None)
        self.reply_key = self.key if isinstance(self.key, bytes) else None  # replies: HMAC with a shared key
        self.reset_by = getattr(config, "reset_by", "latcher")
        # loopback unless a key is configured; anything else without a key needs an explicit opt-in
        bind = config.bind or ("0.0.0.0" if self.key is not None else "127.0.0.1")
        self.bind = bind
        if self.key is None and bind not in LOOPBACK:
            if not config.allow_unauthenticated:
                raise TeleopError(f"teleop bind {bind} without a key: set teleop.key_file, or "
                                  "allow_unauthenticated: true to accept anyone on the network")
            log.warning("teleop listening on %s WITHOUT authentication", bind)
        self.state_path = ""
        self.latch_path = ""   # who latched the e-stop: the latch itself survives a restart, so must they
        if self.key is not None:
            d = state_dir if state_dir is not None else (config.state_dir or default_state_dir())
            try:
                os.makedirs(d, mode=0o700, exist_ok=True)
            except OSError as e:
                raise TeleopError(f"teleop.state_dir {d}: {e.strerror or e}") from None
            if not os.access(d, os.W_OK):
                raise TeleopError(f"teleop.state_dir {d} is not writable (the replay state lives there)")
            self.state_path = os.path.join(d, "teleop_seq.json")
            self.latch_path = os.path.join(d, LATCH_FILE)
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
        # without a key, drive and reset come only from the console: an AF_UNIX socket whose datagrams
        # carry their sender's credentials (SCM_CREDENTIALS); unkeyed UDP takes e-stops only
        self.console: socket.socket | None = None
        self.console_path = ""
        if self.key is None and not config.allow_unauthenticated:
            path = console_path(config, state_dir)
            try:
                self.console = open_console(path)
                self.console_path = path
                self._console_ino = os.stat(path).st_ino
            except OSError as e:
                log.warning("teleop: no console at %s (%s): without a key only e-stops are taken; set "
                            "teleop.console_socket", path, e.strerror or e)
        self.session_id = secrets.token_hex(4)  # tells a client that the daemon restarted
        self.robot = robot      # the name in every status reply, and the "to" the gate takes
        self.fleet = fleet      # in a fleet: "to": "*" is taken too
        self.fleet_reply = None   # the fleet link's callback for the answers to door datagrams
        self._doors: dict[str, socket.socket] = {}
        self.rate_hz: float | None = None
        self.accepted = 0
        self.gate_stats: dict = {"received": 0, "accepted": 0, "rejects": {}}
        self.rejects = collections.Counter()   # the server's own (a reset's authority)
        self._owners: set[str] = set()         # who latched the current e-stop
        self._saved_owners: set[str] = set()   # what latch_path holds
        self._restored = False                 # owners from before a restart, before the loop's first tick
        # the tick of the record current when the loop took a reset (-1: none yet), until a later record
        # says whether the loop accepted it: only then are the owners forgotten
        self._reset_tick: int | None = None
        self._load_owners()
        self._taken: collections.deque = collections.deque()  # edges the loop took: acked by the thread
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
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

    # -- who latched, across a restart -------------------------------------------------------------
    def _load_owners(self) -> None:
        if not self.latch_path:
            return
        try:
            with open(self.latch_path, encoding="utf-8") as f:
                owners = json.load(f).get("owners", [])
            if not isinstance(owners, list) or not all(isinstance(o, str) for o in owners):
                raise ValueError("owners is not a list of names")
        except FileNotFoundError:
            return
        except (OSError, ValueError, AttributeError) as e:
            log.warning("teleop: %s unreadable (%s): who latched an e-stop from before the restart is not "
                        "known, any operator may reset it", self.latch_path, e)
            return
        self._owners = set(owners)
        self._saved_owners = set(owners)  # a set of its own: one object would make every change look saved
        self._restored = bool(owners)

    def _save_owners(self) -> None:
        """Write who latched (the teleop thread, after the e-stop is queued: never in its way)."""
        with self._lock:
            owners = set(self._owners)
        if not self.latch_path or owners == self._saved_owners:
            return
        tmp = self.latch_path + ".tmp"
        try:
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump({"v": 1, "owners": sorted(owners), "saved_us": time.time_ns() // 1000}, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.latch_path)
            self._saved_owners = owners
        except OSError as e:
            log.error("teleop: cannot save who latched the e-stop to %s: %s (after a restart any operator "
                      "could reset it)", self.latch_path, e.strerror or e)

    def _record_latched(self) -> bool:
        rec = self._record
        if rec is None:
            return self._restored  # before the loop's first tick: as it was when the daemon stopped
        self._restored = False
        return rec.state == "ESTOP"

    # -- the gate process ---------------------------------------------------------------------------
    def start(self, pump_thread: bool = True) -> "TeleopServer":
        """Start the gate process (and, unless told not to, the thread that pumps its messages)."""
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        mine.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        import spiderbot_rt
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(spiderbot_rt.__file__)))
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        fds = [self.sock.fileno(), theirs.fileno()]
        door_args, door_ends = [], []
        if self.console is not None:
            door_args.append(f"console={self.console.fileno()}")
            fds.append(self.console.fileno())
        if self.fleet:  # one bounded kernel queue per zenoh key: junk on one never fills the other's
            for name in DOORS:
                ours, gates = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
                ours.setblocking(False)
                gates.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
                self._doors[name] = ours
                door_ends.append(gates)
                door_args.append(f"{name}={gates.fileno()}")
                fds.append(gates.fileno())
        self._proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.teleop.gate", *map(str, fds[:2]),
                                       *door_args], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                      pass_fds=fds, env=env)
        theirs.close()
        for d in door_ends:
            d.close()
        self._pipe = mine
        keyed = self.key is not None
        console = None if keyed or self.settings.allow_unauthenticated else sorted({os.geteuid(), 0})
        settings = {"key": self.key.hex() if isinstance(self.key, bytes) else None,
                    "keys": [[kid, self.table.roles[kid], pub.hex()] for kid, pub in self.table.public.items()]
                    if self.table is not None else None,
                    "console_uids": console, "nack_unkeyed": not keyed and self.bind in LOOPBACK,
                    "max_packet_bytes": self.settings.max_packet_bytes, "max_rate_hz": self.settings.max_rate_hz,
                    "max_senders": self.settings.max_senders, "clock_window_s": self.settings.clock_window_s,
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

    def door_send(self, name: str, tag: int, data: bytes) -> bool:
        """The fleet link's way in: ``data`` into door ``name`` without waiting; False when that door's
        queue is full (the caller counts the drop) or there is no such door."""
        d = self._doors.get(name)
        if d is None:
            return False
        try:
            d.send(tag.to_bytes(8, "big") + data)
            return True
        except OSError:  # BlockingIOError: full
            return False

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
        if self._pipe is None:
            return 0
        ready = select.select([self._pipe, self._wake_r], [], [], timeout)[0]
        if self._wake_r in ready or self._taken:
            self._ack_taken()
        self._judge_reset()
        if self._pipe not in ready:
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
            elif kind == "nack":  # a door datagram's NACK: the answer goes to the fleet link
                self._to_fleet(msg["door"], msg["reply"])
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

    def _to_fleet(self, tag, reply: dict) -> None:
        cb = self.fleet_reply
        if cb is not None:
            try:
                cb(tag, reply)
            except Exception:  # noqa: BLE001  the link's trouble must not stop teleop
                log.exception("teleop: the fleet link's reply callback failed")

    def _reply(self, msg: dict, obj: dict) -> None:
        if "door" in msg:
            self._to_fleet(msg["door"], obj)
            return
        try:
            if "console" in msg:
                to = console_addr(msg["console"])
                if to is not None and self.console is not None:
                    self.console.sendto(encode_reply(obj, None), to)
                return
            self.sock.sendto(encode_reply(obj, self.reply_key), tuple(msg["addr"]))
        except OSError:
            pass

    def _ack_taken(self) -> None:
        """The status for each e-stop/reset the loop has taken since the last call (its seq now in
        last_estop / last_reset), to its sender."""
        try:
            while os.read(self._wake_r, 4096):
                pass
        except (BlockingIOError, OSError):
            pass
        while self._taken:
            m = self._taken.popleft()
            self._reply(m, self.status(m["seq"], m["id"]))

    def _judge_reset(self) -> None:
        """Forget who latched once a record from the tick that took a reset (or a later one) shows the
        loop out of ESTOP. Taking a reset is not clearing the latch: the loop refuses one (tilt, stale
        sensors, battery, a jam, the first reset after a failed IMU calibration) and stays in ESTOP, and
        then the latchers must still be the only ones who may reset it."""
        rec = self._record
        with self._lock:
            t = self._reset_tick
            if t is None or rec is None or rec.tick <= t:
                return  # no reset taken, or the loop has not recorded the tick that took it yet
            self._reset_tick = None
            if self._latched or rec.state == "ESTOP":
                return  # refused (or an e-stop came since): the latchers stay the owners
            self._owners = set()
            self._restored = False
        self._save_owners()

    def _where(self, msg: dict) -> str:
        if "door" in msg:
            return f"{msg['via']} door"
        if "console" in msg:
            return f"console, uid {msg.get('uid')}"
        return "udp %s:%s" % tuple(msg["addr"])

    def _reset_refusal(self, msg: dict, ident: str) -> str | None:
        """Why this (authentic) reset may not clear the latch, or None. Called under the lock."""
        if self.key is None:
            return None  # the gate took it from the robot's console only
        if msg.get("role") not in ("operator", "supervisor"):
            return "role"
        latched = self._latched or self._record_latched()
        if not latched:
            self._owners.clear()
            return None  # no e-stop to clear (a fault latch, or nothing): any operator
        if msg.get("role") == "supervisor" or self.reset_by == "operator":
            return None
        return None if self._owners <= {ident} else "not_owner"

    def _accept(self, msg: dict) -> None:
        now = self.clock_ns()
        ident = f"{msg['kid']}/{msg['id']}" if msg.get("kid") else msg["id"]
        # who may clear an e-stop: the key (a person: any of its clients, e.g. another `fleet` process), or
        # without a key table the id
        owner = msg.get("kid") or msg["id"]
        who = printable(ident)
        via = msg.get("via") and "fleet" or ("console" if "console" in msg else "udp")
        msg["source"] = f"{via}:{who}"
        edge = refused = None
        with self._lock:
            if msg["estop"]:
                if not (self._latched or self._record_latched()):
                    self._owners = set()  # a fresh latch: a reset from an earlier one is no claim
                self._owners.add(owner)
                pending_reset = any(e[0] == "reset" for e in self._edges)
                # a client repeats its e-stop until a reset: one edge per latch, and one more whenever a
                # reset the loop has not taken yet is queued (_latched is still True then): this e-stop
                # supersedes it, so the loop never takes that reset
                if not self._latched or pending_reset:
                    edge = "estop"
                    self._latched = True
                    self._edges = collections.deque(e for e in self._edges if e[0] != "reset")
                    self._edges.append(("estop", msg))
                # what the loop reads after the edge: never an e-stop datagram's velocities
                msg = dict(msg, vx=0.0, vy=0.0, wz=0.0, mode="stand")
            elif msg["reset"]:
                refused = self._reset_refusal(msg, owner)
                if refused is None:
                    edge = "reset"
                    self._edges.append(("reset", msg))
            if refused is None:
                self.accepted += 1
                self._latest = (msg, now)
            else:
                self.rejects[refused] += 1
        if edge == "estop" or self._owners != self._saved_owners:
            self._save_owners()
        if refused is not None:
            owners = ", ".join(sorted(printable(o) for o in self._owners)) or "-"
            log.warning("teleop reset from %s REFUSED (%s: e-stop latched by %s; %s, seq %d)", who, refused,
                        owners, self._where(msg), msg["seq"])
            self._reply(msg, {"v": VERSION, "type": "nack", "nack": msg["seq"], "id": ident, "reason": refused,
                              "session": self.session_id, "robot": self.robot})
            return
        if edge == "estop":
            log.warning("teleop e-stop from %s (%s, seq %d)", who, self._where(msg), msg["seq"])
        elif edge == "reset":
            log.warning("teleop reset from %s (role %s; %s, seq %d)", who, printable(msg.get("role") or "-"),
                        self._where(msg), msg["seq"])
        self._reply(msg, self.status(msg["seq"], msg["id"]))

    def status(self, ack: int | None = None, sender: str | None = None) -> dict:
        """The status reply: every documented field, null/"INIT" before the loop's first record."""
        rec = self._record
        with self._lock:
            latched = self._latched or any(e[0] == "estop" for e in self._edges) or self._record_latched()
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
            "estop_by": sorted(self._owners) if latched else [],
            "accepted": self.accepted, "rejects": self._all_rejects(),
            "lanes": dict(self.gate_stats.get("lanes", {})),
        }

    def _all_rejects(self) -> dict:
        r = collections.Counter(self.gate_stats.get("rejects", {}))
        r.update(self.rejects)
        return {k: r[k] for k in REASONS if r.get(k)}

    # -- the loop's side ----------------------------------------------------------------------------
    def latest(self, now_ns: int) -> Command:
        """The command the loop uses this tick (read, never waited for)."""
        with self._lock:
            if self._edges:
                kind, m = self._edges.popleft()
                source = m["source"]
                self._delivered[kind] = m["seq"]
                self._taken.append(m)  # acked as taken by the teleop thread, not on the loop's
                try:
                    os.write(self._wake_w, b"\0")
                except OSError:
                    pass
                if kind == "estop":
                    return Command(0.0, 0.0, 0.0, "stand", True, False, source, m["seq"], True)
                self._latched = False
                rec = self._record  # on_tick runs on this thread: the previous tick's record
                self._reset_tick = rec.tick if rec is not None else -1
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
        for d in self._doors.values():
            d.close()
        self._doors.clear()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1
        self.sock.close()
        if self.console is not None:
            self.console.close()
            self.console = None
            try:
                if os.stat(self.console_path).st_ino == self._console_ino:  # still ours
                    os.unlink(self.console_path)
            except OSError:
                pass
        out = {"accepted": self.accepted, "received": self.gate_stats.get("received", 0),
               "rejects": self._all_rejects()}
        if out["received"]:
            log.info("teleop: %d datagrams, %d accepted, rejected: %s", out["received"], out["accepted"],
                     _reasons(self.gate_stats) or "none")
        return out


def console_addr(enc):
    """A console sender's address from the gate's message (``["b", hex]``: an abstract or autobound
    name; ``["s", path]``), or None (an unbound sender: no reply can reach it)."""
    if not isinstance(enc, list) or len(enc) != 2:
        return None
    return bytes.fromhex(enc[1]) if enc[0] == "b" else enc[1]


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
