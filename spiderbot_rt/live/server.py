"""``run --live``: the tick records served over Foxglove's WebSocket protocol (foxglove-sdk), so the
Foxglove app connects to ``ws://robot:8765`` and shows the robot moving.

A ``TickObserver`` whose server runs in its own process (``live.child``), the way the MCAP writer does:
the SDK's threads, the channels, the subscriptions and all the encoding stay off the control loop's
interpreter (no GIL shared with it), at the lowest priority (SCHED_IDLE, ``LIVE_IDLE``) and, where the
daemon leaves CPUs free, off its cores. ``listen()`` starts the process and waits until it has bound the
port (before the robot starts, so a busy port is one clear ``LiveError``).

On the loop's thread ``on_tick`` decides from the tick number alone whether the child can use the record
(some channel due: a per-channel rate, by tick number; or a state transition, never decimated), packs it
into one blob (``logs.tickpack.packed``: the recorder's blob of the same record when it made one, so a
record is packed once for both) and writes it down a non-blocking pipe. The child rebuilds the very
TickRecord and encodes it with the recorder's own encoder (same schemas, same messages as the log) for
the channels that are due and have a subscriber. The child says a few times a second whether anyone is
subscribed at all; while nobody is, only transitions and log lines are sent.

The loop never waits: a full pipe keeps up to ``max_pending_bytes`` and then drops records (``dropped``);
a dead child is one log line, later records are dropped, and the robot keeps walking. The child ends at
the end of its input: when the daemon closes it, or dies.

``extra_source`` (as the recorder's): per-tick values the loop cannot know (a physics run's ground
truth), taken by ``fn(record)`` on the loop's thread on the ticks the channel is due and sent (pickled)
with the record; ``encode`` runs in the child, so it must be picklable (a module-level function or a
``functools.partial`` of one).
"""

from __future__ import annotations

import collections
import errno
import importlib.util
import json
import logging
import marshal
import os
import pickle
import select
import subprocess
import sys
import threading
import time

from ..errors import SpiderbotError
from ..logs import tickpack
from ..logs.schemas import ROBOT_DESCRIPTION, SCHEMAS
from . import child as wire

log = logging.getLogger("spiderbot.live")

DEFAULT_PORT = 8765
# Hz per channel: what a person watching needs, not every tick (the log has every tick); a channel is
# sent every round(rate_hz / Hz) ticks (16.7 Hz: every 3rd tick at 50 Hz); the 3D model still moves
# smoothly at 16.7 Hz.
DEFAULT_RATES = {
    "/joint_states": 16.7, "/tf": 16.7, "/imu": 10.0, "/markers": 10.0, "/command": 10.0, "/timing": 10.0,
    "/servo_health": 2.0, "/state": None, "/log": None,  # None: every event
    "/sim/ground_truth": 10.0, "/sim/contacts": 10.0,   # physics runs only (extra sources)
}
# the debugging channels are in every log; live only when asked for (LiveServer(rates={...}))
OPTIONAL_RATES = {"/targets": 10.0, "/joint_raw": 5.0, "/policy": 5.0}
ROBOT_DESCRIPTION_EVERY_S = wire.ROBOT_DESCRIPTION_EVERY_S
# The live process runs SCHED_IDLE (where allowed; else nice LIVE_NICE): a log is kept, a view is only
# watched. Under the kernel's EEVDF scheduler a merely niced task that holds a CPU may finish its slice
# (about a millisecond) before a waking control loop gets that CPU; an idle-policy task is preempted by
# any other task at once. On a saturated board the view starves instead: its pipe fills, records are
# dropped (counted), the loop is untouched.
LIVE_NICE = 15
LIVE_IDLE = True
POLL_EVERY_TICKS = 25  # the child's status (anyone subscribed?) is read this often (0.5 s at 50 Hz)
START_TIMEOUT_S = 30.0


class LiveError(SpiderbotError):
    pass


class LiveServer:
    """The live view, as a TickObserver. ``listen()`` (before the robot starts) starts the live process and
    binds ``host:port`` (``port`` is the bound one afterwards; 0 picks a free one); ``rates`` overrides
    ``DEFAULT_RATES`` (Hz, None: every event, 0: off); ``cpus``: the live process's CPUs (default: those
    outside the daemon's current affinity). Counters for the caller: ``sent``, ``dropped``, ``pickled``,
    ``error``, ``published`` and ``child_cpu_ns`` (the live process's, as it last reported)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, rates: dict | None = None,
                 model=None, name: str = "spiderbot", cpus: tuple[int, ...] | None = None,
                 max_pending_bytes: int = 1 << 20, joint_names: tuple[str, ...] | None = None):
        if importlib.util.find_spec("foxglove") is None:
            raise LiveError("run --live needs foxglove-sdk: pip install 'spiderbot_rt[live]'")
        self.host, self.port, self.name = host, port, name
        self.rates = {k: v for k, v in {**DEFAULT_RATES, **(rates or {})}.items() if v != 0}
        self.model = model
        self.cpus = cpus              # the child's CPUs; None: those outside the daemon's (logs.recorder)
        self.max_pending = max_pending_bytes
        self.sent = 0                 # records written to the child
        self.dropped = 0              # records the child could have used and did not get (behind or dead)
        self.pickled = 0              # records tickpack's fast path did not cover (sent as pickles)
        self.subscribed = False       # as the child last said
        self.child_status: dict = {}  # the child's last status line (received, published, cpu_ns)
        self.pid: int | None = None
        self.error: str | None = None
        self._proc: subprocess.Popen | None = None
        self._fd = -1
        self._pending = bytearray()   # written when the pipe takes it
        self._pending_ticks = 0       # records (partly) in it
        self._out = b""
        self._every: dict[str, int] = {}
        self._divisors: tuple[int, ...] = ()
        self._extras: list = []       # (topic, schema, fn, encode, every_ticks)
        self._logs: collections.deque = collections.deque(maxlen=256)
        self._log_handler = None
        self._closed = False
        self.joint_names = joint_names   # known before the loop starts: the robot model from listen() on
        # before the first tick a log line is sent as it is emitted (start-up, the IMU calibration, a latched
        # start: a viewer reads why the robot waits); from the first tick on the loop's thread sends them
        self._ticking = False
        self._early = threading.Lock()

    @property
    def published(self) -> dict:
        """Messages the child handed to the SDK, per channel (as of its last status line)."""
        return self.child_status.get("published", {})

    @property
    def child_cpu_ns(self) -> int:
        """The live process's CPU so far (as of its last status line): still CPU on the board."""
        return self.child_status.get("cpu_ns", 0)

    def extra_source(self, topic: str, schema: dict, fn, encode, *, every_ticks: int | None = None) -> None:
        """Serve ``encode(fn(record), t_ns)`` (a message dict, or None) on ``topic`` every ``every_ticks``
        ticks (default: the topic's configured rate; a topic without one is not served). ``fn`` runs on the
        loop's thread and its value must pickle; ``encode`` runs in the live process (module-level, or a
        ``functools.partial`` of a module-level function). Call before the loop starts."""
        self._extras.append((topic, schema, fn, encode, every_ticks))

    def listen(self) -> None:
        """Start the live process and wait until it has bound the WebSocket server (before the robot
        starts, so a busy port is one clear error)."""
        if self._proc is not None:
            return
        from ..logs.recorder import writer_cpus
        cpus = writer_cpus() if self.cpus is None else self.cpus
        opts = {"host": self.host, "port": self.port, "name": self.name, "nice": LIVE_NICE, "idle": LIVE_IDLE,
                "cpus": ",".join(str(c) for c in cpus)}
        try:  # the child places itself after exec: a preexec_fn is not safe in a process with threads
            proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.live.child", json.dumps(opts)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True)
        except OSError as e:
            raise LiveError(f"live server on {self.host}:{self.port}: cannot start its process: {e}") from None
        hello = self._read_line(proc, START_TIMEOUT_S)
        if "port" not in hello:
            proc.stdin.close()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            why = hello.get("error") or f"its process ended (exit code {proc.returncode})"
            raise LiveError(f"live server on {self.host}:{self.port}: {why}")
        self._proc, self.port, self.pid = proc, int(hello["port"]), proc.pid
        self._fd = proc.stdin.fileno()
        try:
            import fcntl
            fcntl.fcntl(self._fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except OSError:
            pass  # the default 64 kB: about 25 records
        os.set_blocking(self._fd, False)   # never block the loop
        os.set_blocking(proc.stdout.fileno(), False)
        self._advertise()

    def _channel_schemas(self) -> dict:
        return {t: s for t, s in {**SCHEMAS, "/robot_description": ROBOT_DESCRIPTION}.items()
                if t in self.rates or t == "/robot_description"}

    def _advertise(self) -> None:
        """From the moment the port is bound: every channel advertised and the robot model served, and the
        daemon's log lines sent as they come, so a viewer that connects while the robot starts, calibrates
        its IMU or waits latched sees the robot and reads why (the tick channels fill from the first tick)."""
        if self.model is None and self.joint_names:
            from ..robot.model import model_for
            self.model = model_for(tuple(self.joint_names))
        self._frame(wire.ADVERTISE, pickle.dumps({"schemas": self._channel_schemas(), "model": self.model},
                                                 protocol=pickle.HIGHEST_PROTOCOL), force=True)
        self._flush()
        if self._log_handler is None:
            self._log_handler = _LogHandler(self._logs, self)
            logging.getLogger("spiderbot").addHandler(self._log_handler)

    def _early_log(self) -> None:
        """A log line emitted before the first tick: sent now (from whichever thread logged it)."""
        with self._early:
            if self._ticking or self._proc is None:
                return
            while self._logs:
                self._frame(wire.LOG, marshal.dumps(self._logs.popleft()))
            self._flush()

    @staticmethod
    def _read_line(proc, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        data = b""
        fd = proc.stdout.fileno()
        while b"\n" not in data and time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                break
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            data += chunk
        try:
            return json.loads(data.split(b"\n", 1)[0]) if b"\n" in data else {}
        except ValueError:
            return {}

    # -- observer side (the loop's thread: decide, pack, write; never wait) ---------------------------
    def on_start(self, session) -> None:
        if self.pid is None:  # not started by the daemon (a failed one stays failed)
            self.listen()
        if self.model is None:
            from ..robot.model import model_for
            self.model = model_for(session.joint_names)
        schemas = self._channel_schemas()
        every = {t: max(1, round(session.rate_hz / hz)) for t, hz in self.rates.items() if hz is not None}
        extras = []
        for topic, schema, fn, encode, n in self._extras:
            n = n or every.get(topic)
            known = {**SCHEMAS, **schemas}.get(topic)
            if n is None or (known is not None and known != schema):
                continue
            try:
                pickle.dumps(encode)
            except Exception as e:  # a lambda or a closure cannot run in the live process
                log.warning("live view: extra source %s not served: its encode does not pickle (%s)", topic, e)
                continue
            schemas.setdefault(topic, schema)
            every.setdefault(topic, n)
            extras.append((topic, fn, encode, n))
        self._extras = extras
        self._every = {t: n for t, n in every.items() if t in schemas}
        self._divisors = tuple(sorted(set(self._every.values())))
        setup = {"session": session, "model": self.model, "every": self._every, "schemas": schemas,
                 "extras": [(t, enc) for t, _, enc, _ in extras]}
        with self._early:
            self._frame(wire.SETUP, pickle.dumps(setup, protocol=pickle.HIGHEST_PROTOCOL), force=True)
            self._flush()
        if self._log_handler is None:
            self._log_handler = _LogHandler(self._logs, self)
            logging.getLogger("spiderbot").addHandler(self._log_handler)
        log.info("live view: ws://%s:%d (Foxglove: Open connection -> Foxglove WebSocket; process %d)",
                 self.host, self.port, self.pid)

    def on_tick(self, record) -> None:
        try:
            self._on_tick(record)
        except Exception as e:  # the view must never take the robot down
            self.dropped += 1
            self._failed(f"{type(e).__name__}: {e}")

    def _on_tick(self, record) -> None:
        if not self._ticking:
            with self._early:   # from now on only this thread writes to the pipe
                self._ticking = True
        n = record.tick
        if n % POLL_EVERY_TICKS == 0:
            self._poll()
        logs = self._logs
        while logs:
            self._frame(wire.LOG, marshal.dumps(logs.popleft()))
        if not (record.transitions or (self.subscribed and any(n % d == 0 for d in self._divisors))):
            if self._pending:
                self._flush()
            return
        if self._proc is None:
            self.dropped += 1
            return
        blob, fast = tickpack.packed((0, record), any_time=True)  # the child reads its time from the record
        self.pickled += not fast
        values = ()
        if self._extras and self.subscribed:
            values = tuple(fn(record) if n % every == 0 else None for _, fn, _, every in self._extras)
        if any(v is not None for v in values):
            blob = wire.U32.pack(len(blob)) + blob + pickle.dumps(values, protocol=pickle.HIGHEST_PROTOCOL)
            self._frame(wire.TICK_EXTRAS, blob, tick=True)
        else:
            self._frame(wire.TICK, blob, tick=True)
        self._flush()

    def _frame(self, kind: int, payload: bytes, *, tick: bool = False, force: bool = False) -> None:
        if self._proc is None:
            self.dropped += tick
            return
        if not force and len(self._pending) >= self.max_pending:
            self.dropped += tick  # the child is behind: this record is lost, the loop goes on
            return
        self._pending += wire.FRAME.pack(kind, len(payload))
        self._pending += payload
        self.sent += tick
        self._pending_ticks += tick

    def _flush(self) -> None:
        if not self._pending or self._proc is None:
            return
        try:
            n = os.write(self._fd, self._pending)
        except BlockingIOError:
            return  # the pipe is full: kept, tried again on the next tick
        except OSError as e:
            self._failed("its process ended" if e.errno == errno.EPIPE else str(e))
            return
        del self._pending[:n]
        if not self._pending:
            self._pending_ticks = 0

    def _poll(self) -> None:
        """The child's status lines (non-blocking); its end of the pipe closing means it died."""
        if self._proc is None:
            return
        try:
            data = os.read(self._proc.stdout.fileno(), 65536)
        except BlockingIOError:
            return
        except (OSError, ValueError) as e:
            self._failed(str(e))
            return
        if not data:
            self._failed("its process ended")
            return
        *lines, self._out = (self._out + data).split(b"\n")
        for line in lines:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            self.child_status = msg
            self.subscribed = bool(msg.get("subscribed"))

    def _failed(self, why: str) -> None:
        """The live process is gone (or unusable): one line, nothing more is sent, the robot goes on."""
        proc, self._proc = self._proc, None
        self._pending.clear()
        self.sent -= self._pending_ticks   # never reached it
        self.dropped += self._pending_ticks
        self._pending_ticks = 0
        if proc is None:
            return
        code = proc.poll()
        self.error = (f"live view process {proc.pid} failed ({why}"
                      f"{'' if code is None else f', exit code {code}'}); the live view is off, the robot "
                      "is unaffected")
        log.error("%s", self.error)
        if code is None:
            proc.kill()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass

    def on_stop(self, summary: dict) -> None:
        self.close()

    def close(self) -> None:
        """Send what is left, end the child's input and wait for it (a few seconds at most). Once."""
        if self._closed:
            return
        self._closed = True
        if self._log_handler is not None:
            logging.getLogger("spiderbot").removeHandler(self._log_handler)
            self._log_handler = None
        proc, self._proc = self._proc, None
        if proc is not None:
            self._end(proc)
        if self.dropped:
            log.warning("live view: %d records dropped", self.dropped)

    def _end(self, proc, timeout_s: float = 5.0) -> None:
        while self._logs:
            line = marshal.dumps(self._logs.popleft())
            self._pending += wire.FRAME.pack(wire.LOG, len(line)) + line
        deadline = time.monotonic() + timeout_s
        try:  # what is left, for as long as a live child takes it (a hung one does not hold the daemon)
            while self._pending and time.monotonic() < deadline:
                if select.select([], [self._fd], [], max(0.0, deadline - time.monotonic()))[1]:
                    del self._pending[:os.write(self._fd, self._pending)]
            proc.stdin.close()
        except (OSError, ValueError):
            pass  # a dead child: nothing more to say to it
        self._pending.clear()
        proc.stdin = None
        os.set_blocking(proc.stdout.fileno(), True)
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        for line in (self._out + (out or b"")).split(b"\n"):
            try:
                self.child_status = json.loads(line)
            except ValueError:
                continue
        if proc.returncode not in (0, None) and not self.error:
            self.error = f"live view process {proc.pid} ended with exit code {proc.returncode}"
            log.warning("%s", self.error)


_LEVELS = {logging.DEBUG: 1, logging.INFO: 2, logging.WARNING: 3, logging.ERROR: 4, logging.CRITICAL: 5}


class _LogHandler(logging.Handler):
    """Log lines for ``/log``: queued from any thread, sent from the loop's thread with the next tick (before
    the first tick: at once)."""

    def __init__(self, queue, server=None):
        super().__init__(logging.INFO)
        self.queue = queue
        self.server = server

    def emit(self, r: logging.LogRecord) -> None:
        self.queue.append((time.time_ns(), _LEVELS.get(r.levelno, 0), r.getMessage(), r.name, r.pathname,
                           r.lineno))
        if self.server is not None and not self.server._ticking:
            self.server._early_log()
