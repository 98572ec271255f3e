"""The daemon's persisted state: one small JSON file per robot, the only owner of what survives a restart.

It holds the latched state (FAULT or ESTOP, or none), the causes as records (text, first seen, last seen,
how many restarts they have been carried across) and the session marker (the run under way: pid, boot,
start time). The loop, ``spiderbot-rt safety latch`` and ``doctor`` read and write it only through
``StateStore``, so they cannot disagree, and ``safety latch --clear`` clears everything it reports.

Durability (issue #23 item 1). Every write is tmp file + fsync + rename + fsync of the directory, and the
session's first write (``begin_session``) is read back and compared: a state directory that cannot hold
the latch refuses the start (``StateStoreError``, exit 2) while the robot is still in IMU_CALIBRATION,
torque off. A write that fails later (the loop's LATCH action) is reported as a cause of its own and
keeps the robot latched: a reset re-proves the directory (``check``) before any torque.

Budgets. The logs (150 MB/h) may share the state directory's filesystem (the packaged config's logs are
below it), so ``begin_session`` keeps a reserve file of ``RESERVE_BYTES`` allocated in the state directory.
A latch write that meets ENOSPC releases the reserve and tries once more: a log that filled the disk
cannot take the latch with it. The reserve is re-made at the next start (refused if even that does not
fit); ``doctor`` reports free space, the reserve and whether the logs share the filesystem.

Where. The real robot: ``<state_dir>/state.json``. The simulator: one file per config file
(``sim-<hash of the config's real path>.json``), and a ``--inject`` rehearsal one per config and scenario
(``...-rehearsal-<hash>.json``): running the same rehearsal again starts latched, as the robot would,
but a rehearsal never latches the README's quick start, another rehearsal or another checkout. Files
of the earlier layout (``latch.json`` and its ``latch.running`` marker) are honoured for the real robot
(a restart after an upgrade still starts latched) and removed by the first write or a clear.

Writes only happen at start, end, latch, unlatch and the watchdog's take-over (never per tick); a lock
with a timeout keeps the watchdog's write from waiting for ever on a loop thread stuck inside a write.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shlex
import socket
import threading
import time
from dataclasses import dataclass, field

from ..errors import SetupRefused
from .safety import State

log = logging.getLogger("spiderbot.state")

FORMAT = 1
RESERVE_NAME = ".reserve"
RESERVE_BYTES = 256 * 1024     # a latch file is ~2 kB; this leaves room for a hundred writes
MAX_CAUSES = 20
LATCHED = (State.FAULT.value, State.ESTOP.value)


class StateStoreError(SetupRefused):
    """The state directory cannot hold the latch (read-only, full, not a directory): refused, exit 2."""


def _boot_id() -> str:
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            return f.read().strip()
    except OSError:
        return ""


def _when(t: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(t))) if t else "?"


@dataclass
class Cause:
    text: str
    first_seen: float
    last_seen: float
    restarts: int = 0        # starts of the daemon that found this cause latched

    def as_dict(self) -> dict:
        return {"text": self.text, "first_seen": self.first_seen, "last_seen": self.last_seen,
                "restarts": self.restarts}


@dataclass
class Status:
    """What the store holds: the latch, its causes and the session marker (``running``: the run under
    way, or one that never ended: a crash, a kill, a power loss)."""

    state: str | None = None          # "FAULT" | "ESTOP" | None
    since: float | None = None
    causes: list[Cause] = field(default_factory=list)
    running: dict | None = None       # {"pid", "boot", "started", "host"}
    unreadable: str | None = None     # why the file could not be read (counts as latched)

    @property
    def latched(self) -> bool:
        return self.state in LATCHED

    def marker_alive(self) -> bool:
        """The marker belongs to a daemon running now (another process, this boot)."""
        r = self.running
        if not r:
            return False
        pid = r.get("pid")
        if not isinstance(pid, int) or pid == os.getpid() or r.get("boot") != _boot_id():
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                return b"spiderbot" in f.read()
        except OSError:
            return True

    def as_dict(self) -> dict:
        return {"format": FORMAT, "state": self.state, "since": self.since,
                "causes": [c.as_dict() for c in self.causes], "running": self.running}


class _OsFs:
    """The file operations the store uses: a seam so tests can make the disk read-only or full."""

    open = staticmethod(os.open)
    write = staticmethod(os.write)
    fsync = staticmethod(os.fsync)
    close = staticmethod(os.close)
    replace = staticmethod(os.replace)
    unlink = staticmethod(os.unlink)
    makedirs = staticmethod(os.makedirs)

    @staticmethod
    def fallocate(fd: int, size: int) -> None:
        try:
            os.posix_fallocate(fd, 0, size)
        except (AttributeError, OSError) as e:
            if isinstance(e, OSError) and e.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                raise
            os.ftruncate(fd, size)   # a filesystem without fallocate: write the bytes instead
            os.pwrite(fd, b"\0" * size, 0)


class StateStore:
    """The persisted state of one robot (see the module's docstring). ``path`` None: nothing persists
    (tests of the table alone)."""

    def __init__(self, path: str | None, *, legacy: tuple[str, ...] = (), fs=None,
                 reserve_bytes: int = RESERVE_BYTES, clear_command: str = "", reset_command: str = ""):
        self.path = path
        self.legacy = tuple(legacy)         # files of the earlier layout, honoured and removed
        self.fs = fs or _OsFs()
        self.reserve_bytes = reserve_bytes
        self.error: str | None = None       # the last write's problem (None: persisted)
        self.reserve_used = False
        self.clear_command = clear_command or "spiderbot-rt safety latch --clear"
        self.reset_command = reset_command or "spiderbot-rt teleop send --reset"
        self._lock = threading.Lock()
        self._status = Status()
        self._restart_reason: str | None = None

    @property
    def directory(self) -> str:
        return os.path.dirname(os.path.abspath(self.path)) if self.path else ""

    # -- reading ---------------------------------------------------------------------------------------
    def status(self) -> Status:
        """The file as it is (never raises: an unreadable file is a latched FAULT that says why)."""
        if not self.path:
            return Status()
        st = self._read(self.path)
        if st is None:
            st = Status()
        for p in self.legacy:
            self._merge_legacy(st, p)
        return st

    def _read(self, path: str) -> Status | None:
        try:
            with open(path, "rb") as f:
                data = json.loads(f.read().decode("utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError, UnicodeDecodeError) as e:
            return self._unreadable(path, e)
        try:
            state = data.get("state")
            if state is not None and state not in LATCHED:
                raise ValueError(f"state {state!r} is not a latched state")
            now = time.time()
            causes = []
            for c in data.get("causes", []):
                if isinstance(c, str):           # the earlier layout: plain strings
                    c = {"text": c}
                causes.append(Cause(str(c["text"]), float(c.get("first_seen", data.get("time", now))),
                                    float(c.get("last_seen", c.get("first_seen", now))), int(c.get("restarts", 0))))
            running = data.get("running")
            if running is not None and not isinstance(running, dict):
                raise ValueError("running is not a mapping")
            since = data.get("since", data.get("time"))
            return Status(state, None if since is None else float(since), causes, running)
        except (AttributeError, KeyError, TypeError, ValueError) as e:
            return self._unreadable(path, e)

    @staticmethod
    def _unreadable(path: str, e: Exception) -> Status:
        why = f"state file {path} unreadable ({type(e).__name__}: {e}); latched to be safe"
        now = time.time()
        return Status(State.FAULT.value, now, [Cause(why, now, now)], None, why)

    def _merge_legacy(self, st: Status, path: str) -> None:
        if path.endswith(".running"):
            if os.path.exists(path) and st.running is None:
                try:
                    with open(path) as f:
                        prev = json.load(f)
                    st.running = {"pid": prev.get("pid"), "started": prev.get("time"), "boot": "", "host": ""}
                except (OSError, ValueError, AttributeError):
                    st.running = {"pid": None, "started": None, "boot": "", "host": ""}
            return
        old = self._read(path)
        if old is not None and old.latched:
            if not st.latched or old.state == State.ESTOP.value:
                st.state = old.state
            st.since = st.since or old.since
            known = {c.text for c in st.causes}
            st.causes.extend(c for c in old.causes if c.text not in known)
            st.unreadable = st.unreadable or old.unreadable

    def load(self) -> tuple[State, list[str]] | None:
        """The latch as (state, cause texts), or None: the interface the loop's start-up reads."""
        st = self.status()
        return (State(st.state), [c.text for c in st.causes]) if st.latched else None

    # -- writing ---------------------------------------------------------------------------------------
    def _write(self, st: Status) -> None:
        """tmp + fsync + rename + fsync(dir); raises OSError. The caller holds the lock."""
        d = self.directory
        self.fs.makedirs(d, exist_ok=True)
        data = json.dumps(st.as_dict(), indent=1).encode("utf-8")
        tmp = os.path.join(d, f".{os.path.basename(self.path)}.{os.getpid()}.tmp")
        fd = self.fs.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                n = self.fs.write(fd, view)
                view = view[n:]
            self.fs.fsync(fd)
        except BaseException:
            self.fs.close(fd)
            try:
                self.fs.unlink(tmp)
            except OSError:
                pass
            raise
        self.fs.close(fd)
        self.fs.replace(tmp, self.path)
        dfd = self.fs.open(d, os.O_RDONLY)
        try:
            self.fs.fsync(dfd)
        finally:
            self.fs.close(dfd)

    def _commit(self, st: Status, *, timeout_s: float = -1) -> str | None:
        """Write ``st``; on ENOSPC release the reserve and try once more. Returns the problem, or None."""
        if not self.path:
            return None
        if not self._lock.acquire(timeout=timeout_s):
            self.error = f"state {self.path} not written: another write did not finish within {timeout_s:g} s"
            return self.error
        try:
            try:
                self._write(st)
            except OSError as e:
                if e.errno != errno.ENOSPC or not self._release_reserve():
                    raise
                self._write(st)
            self._status = st
            self.error = None
            self._drop_legacy()
        except OSError as e:
            self.error = f"latch not persisted to {self.path}: {e.strerror or e}"
        finally:
            self._lock.release()
        if self.error:
            log.error("%s (a restart would not start latched)", self.error)
        return self.error

    def _drop_legacy(self) -> None:
        for p in self.legacy:
            try:
                self.fs.unlink(p)
            except FileNotFoundError:
                pass
            except OSError as e:
                log.warning("earlier latch file %s not removed: %s", p, e.strerror or e)

    # -- the reserve ---------------------------------------------------------------------------------
    @property
    def reserve_path(self) -> str:
        return os.path.join(self.directory, RESERVE_NAME)

    def _ensure_reserve(self) -> None:
        if self.reserve_bytes <= 0:
            return
        p = self.reserve_path
        try:
            if os.path.getsize(p) >= self.reserve_bytes:
                return
        except OSError:
            pass
        fd = self.fs.open(p, os.O_WRONLY | os.O_CREAT, 0o644)
        try:
            self.fs.fallocate(fd, self.reserve_bytes)
            self.fs.fsync(fd)
        finally:
            self.fs.close(fd)

    def _release_reserve(self) -> bool:
        try:
            self.fs.unlink(self.reserve_path)
        except OSError:
            return False
        self.reserve_used = True
        log.error("state directory %s is full: its reserve was released for the latch", self.directory)
        return True

    # -- the session ------------------------------------------------------------------------------------
    def begin_session(self) -> Status:
        """Start a run: read what the last one left, mark this one as under way, and prove the directory
        holds it (written, fsynced, renamed, read back). Returns the status found (a marker left behind
        is turned into a latched cause: the previous run did not shut down cleanly). Raises
        StateStoreError (one line) when the state cannot be persisted: never torque without a latch."""
        if not self.path:
            return Status()
        found = self.status()
        if found.marker_alive():
            r = found.running
            raise StateStoreError(f"another spiderbot-rt (pid {r.get('pid')}, started {_when(r.get('started'))}) "
                                  f"is running with the state file {self.path}: stop it first")
        now = time.time()
        st = Status(found.state, found.since, [Cause(**c.as_dict()) for c in found.causes], None)
        for c in st.causes:   # this start found them latched
            c.restarts += 1 if found.latched else 0
        if found.running is not None:
            r = found.running
            why = (f"the previous run (pid {r.get('pid', '?')}, started {_when(r.get('started'))}) did not shut "
                   "down cleanly (crash, watchdog, kill or power loss)")
            st.causes.append(Cause(why, now, now, 0))
            if not st.latched:
                st.state, st.since = State.FAULT.value, now
        st.running = {"pid": os.getpid(), "boot": _boot_id(), "started": now, "host": socket.gethostname()}
        try:
            self.fs.makedirs(self.directory, exist_ok=True)
        except OSError as e:
            raise StateStoreError(self._refusal(f"cannot create it ({e.strerror or e})")) from None
        try:
            self._ensure_reserve()
        except OSError as e:
            raise StateStoreError(self._refusal(f"cannot reserve {self.reserve_bytes // 1024} KiB for the latch "
                                                f"({e.strerror or e})")) from None
        if self._commit(st):
            raise StateStoreError(self._refusal(self.error.split(": ", 1)[-1]))
        back = self._read(self.path)
        if back is None or back.as_dict() != st.as_dict():
            raise StateStoreError(self._refusal("what was written does not read back"))
        if st.latched:
            self.restart_reason(st)
        return st

    def _refusal(self, why: str) -> str:
        return (f"state directory {self.directory} cannot hold the latch: {why}; torque stays off. Make it "
                f"writable with free space, or set safety.state_dir (or $SPIDERBOT_STATE_DIR)")

    def end_session(self) -> str | None:
        """A clean end: the marker goes, the latch (if any) stays."""
        if not self.path:
            return None
        st = self._current()
        st.running = None
        return self._commit(st)

    def _current(self) -> Status:
        s = self._status if self._status.running is not None else self.status()
        return Status(s.state, s.since, [Cause(**c.as_dict()) for c in s.causes], s.running)

    # -- the latch -------------------------------------------------------------------------------------
    def save(self, state: State, causes: list[str], *, timeout_s: float = -1) -> str | None:
        """Latch ``state`` with ``causes`` (texts; known ones keep their first-seen time and restart
        count). The start-up's own reason (``restart_reason``) is not a cause and is never stored."""
        now = time.time()
        st = self._current()
        by_text = {c.text: c for c in st.causes}
        for text in causes:
            if text == self._restart_reason:
                continue
            c = by_text.get(text)
            if c is None:
                c = by_text[text] = Cause(text, now, now)
                st.causes.append(c)
            c.last_seen = now
        st.causes = st.causes[-MAX_CAUSES:]
        if not st.latched or state == State.ESTOP:
            st.state = state.value
        st.since = st.since or now
        return self._commit(st, timeout_s=timeout_s)

    def clear(self) -> str | None:
        """Unlatch (a reset passed): no state, no causes; the marker of the run under way stays."""
        st = self._current()
        st.state, st.since, st.causes = None, None, []
        return self._commit(st)

    def clear_all(self) -> None:
        """``safety latch --clear``: the latch, its causes and a dead run's marker, all of them (the
        earlier layout's files too). Refused while a daemon is running with this file."""
        st = self.status()
        if st.marker_alive():
            raise StateStoreError(f"spiderbot-rt (pid {st.running.get('pid')}) is running with {self.path}: "
                                  f"stop it first, or send it a reset ({self.reset_command})")
        with self._lock:
            try:
                if os.path.exists(self.path):
                    self.fs.unlink(self.path)
                self._drop_legacy()
            except OSError as e:
                raise StateStoreError(f"{self.path} not cleared: {e.strerror or e}") from None
        self._status = Status()

    def check(self) -> str | None:
        """Re-prove the directory (the reset's re-check): the current state written, fsynced, renamed
        and read back. Returns the problem, or None."""
        if not self.path:
            return None
        st = self._current()
        if self._commit(st):
            return self.error
        back = self._read(self.path)
        if back is None or back.as_dict() != st.as_dict():
            self.error = f"state file {self.path} does not read back what was written"
            return self.error
        return None

    def probe(self) -> str | None:
        """``doctor``: prove the directory with a file of its own (write, fsync, rename, read back,
        remove), never touching the state file a running daemon owns. Returns the problem, or None."""
        d = self.directory
        tmp, final = os.path.join(d, ".probe.tmp"), os.path.join(d, ".probe")
        data = f"probe {os.getpid()} {time.time()}".encode()
        try:
            self.fs.makedirs(d, exist_ok=True)
            fd = self.fs.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                self.fs.write(fd, data)
                self.fs.fsync(fd)
            finally:
                self.fs.close(fd)
            self.fs.replace(tmp, final)
            with open(final, "rb") as f:
                ok = f.read() == data
            self.fs.unlink(final)
        except OSError as e:
            return f"{d}: not writable ({e.strerror or e})"
        return None if ok else f"{d}: a probe file does not read back what was written"

    # -- messages --------------------------------------------------------------------------------------
    def restart_reason(self, st: Status | None = None) -> str:
        """The one line a start-up that finds the robot latched says: since when, what, how often
        restarted, and the exact commands that clear it."""
        st = st or self.status()
        causes = st.causes
        first = causes[0].text if causes else "no cause recorded"   # the oldest: the root cause
        more = f" (+{len(causes) - 1} more: spiderbot-rt safety latch)" if len(causes) > 1 else ""
        restarts = max((c.restarts for c in causes), default=0)
        line = (f"latched by an earlier run ({st.state or 'FAULT'} since {_when(st.since)}, restart {restarts}): "
                f"{first}{more}. {self.how_to_clear()}")
        self._restart_reason = line   # the loop's reason for this start's FAULT: never stored as a cause
        return line

    def how_to_clear(self) -> str:
        return (f"To clear it, fix the cause, then `{self.reset_command}` (re-checked before torque), or with the "
                f"daemon stopped `{self.clear_command}`")

    def report(self) -> dict:
        st = self.status()
        return {"file": self.path, "latched": st.latched, "state": st.state, "since": st.since,
                "causes": [c.as_dict() for c in st.causes],
                "running": st.running, "daemon_running": st.marker_alive(),
                "unclean_previous_run": st.running is not None and not st.marker_alive(),
                "unreadable": st.unreadable}


# -- where the state lives ------------------------------------------------------------------------------
def default_state_dir(configured: str = "") -> str:
    """``safety.state_dir``, else $SPIDERBOT_STATE_DIR, else /var/lib/spiderbot when writable (the
    service's StateDirectory), else $XDG_STATE_HOME/spiderbot (~/.local/state/spiderbot)."""
    if configured:
        return configured
    env = os.environ.get("SPIDERBOT_STATE_DIR")
    if env:
        return env
    if os.access("/var/lib/spiderbot", os.W_OK):
        return "/var/lib/spiderbot"
    base = os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state")
    return os.path.join(base, "spiderbot")


def _key(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]


def config_key(config_path: str) -> str:
    return _key(os.path.realpath(os.path.abspath(config_path)))


def scenario_key(lines) -> str:
    return _key("\n".join(str(x) for x in lines))


def state_path(state_dir: str, *, simulated: bool, config_path: str = "", scenario=None) -> str:
    """The state file: ``state.json`` for the robot; per config (and per rehearsal scenario) for the
    simulator."""
    if not simulated:
        return os.path.join(state_dir, "state.json")
    name = f"sim-{config_key(config_path or 'default')}"
    if scenario:
        name += f"-rehearsal-{scenario_key(scenario)}"
    return os.path.join(state_dir, name + ".json")


def sim_paths(state_dir: str, config_path: str) -> list[str]:
    """Every simulator state file of a config: the plain one and its rehearsals'."""
    prefix = f"sim-{config_key(config_path or 'default')}"
    try:
        names = sorted(n for n in os.listdir(state_dir) if n.startswith(prefix) and n.endswith(".json"))
    except OSError:
        names = []
    plain = prefix + ".json"
    return [os.path.join(state_dir, plain)] + [os.path.join(state_dir, n) for n in names if n != plain]


def legacy_paths(state_dir: str, simulated: bool) -> tuple[str, ...]:
    """The earlier layout's files. The simulator's old ``latch-sim.json`` (one for every checkout) is
    not honoured by a run; ``safety latch --sim --clear`` removes it."""
    base = "latch-sim" if simulated else "latch"
    return (os.path.join(state_dir, base + ".json"), os.path.join(state_dir, base + ".running"))


def commands_for(config_path: str, simulated: bool) -> tuple[str, str]:
    """(reset, clear): the exact commands for this config, as an operator types them."""
    from ..robot.config import default_config_path
    cfg = ""
    try:
        if config_path and os.path.realpath(config_path) != os.path.realpath(default_config_path()):
            cfg = f" --config {shlex.quote(os.path.abspath(config_path))}"
    except OSError:
        pass
    # --config is the teleop group's option (teleop --config C send): after `send` click refuses it
    return (f"spiderbot-rt teleop{cfg} send --reset",
            f"spiderbot-rt safety latch --clear{' --sim' if simulated else ''}{cfg}")


def open_store(config, *, simulated: bool, path: str | None = None, scenario=None) -> StateStore:
    """The store of this robot (or simulated config / rehearsal): what the loop, ``safety latch`` and
    ``doctor`` all use. ``path`` overrides the file (tests)."""
    d = default_state_dir(config.safety.state_dir)
    legacy: tuple[str, ...] = ()
    if path is None:
        path = state_path(d, simulated=simulated, config_path=config.path, scenario=scenario)
        legacy = () if simulated else legacy_paths(d, False)
    reset, clear = commands_for(config.path, simulated)
    return StateStore(path, legacy=legacy, reset_command=reset, clear_command=clear)
