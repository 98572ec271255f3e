"""The MCAP session recorder, a ``TickObserver``. ``on_tick`` only hands the record over; the encoding
(``encoding.TickEncoder``: pure functions record -> messages), JSON, zstd and file I/O run elsewhere:

* ``logging.writer: process`` (the default): in a child process (``writer_process``), off the loop's
  interpreter and, where there are CPUs outside the daemon's set, off its cores (affinity to those, nice
  10, SCHED_OTHER). The loop's thread packs the record into one bytes blob (``tickpack``: about 25 us on
  x86) and appends it to a buffer that goes down a non-blocking pipe in batches (16 kB or 0.2 s);
* ``logging.writer: thread``: a thread in the daemon's process, fed by reference through a deque.

Both run the same ``McapSink`` (same channels, schemas, metadata, attachments, decimation, rotation,
flushes), so the two logs are message for message the same. A writer that falls ``queue_size`` records
behind drops (and counts) new ones: the loop never waits on disk. Chunks are flushed every ``flush_s``,
so a SIGKILL of everything loses about that much (a SIGKILL of the daemon alone: the child finishes the
file, losing the unsent batch); a write error (full disk) stops recording, is counted and reported, and
the robot keeps running.

Extra sources (``extra_source``): per-tick values the loop cannot know, such as a simulator's ground
truth, logged on their own channels. Their ``fn(record)`` runs in ``on_tick`` (it must be cheap and its
value must not change afterwards) and the value travels beside the record; their ``encode(value, t_ns)``
runs in the writer like the record's own encoding. A recorder with extra sources (simulation only) writes
in a thread: their values are not packed for the writer process."""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time

import yaml
from mcap.writer import CompressionType, Writer

from . import tickpack
from .encoding import TickEncoder, dumps
from .provenance import open_unique, write_provenance
from .schemas import FORMAT_VERSION, ROBOT_DESCRIPTION, SCHEMAS

log = logging.getLogger("spiderbot.logs")

# /tf is the largest message (a transform per link): every 2nd tick (25 Hz at 50 Hz) keeps replays smooth
# at half the writer's cost. The command arrow only changes with the command (Foxglove keeps showing an
# entity until it is replaced): written on change and once a second, so a seek finds one.
TF_EVERY_TICKS = 2
MARKERS_AT_LEAST_EVERY_TICKS = 50
EVERY_TICK = frozenset(SCHEMAS) - {"/tf", "/markers"}
WRITER_NICE = 10  # the writer process yields to everything else in the daemon's slice of the machine


def writer_cpus(loop_cpus=()) -> tuple[int, ...]:
    """The CPUs for the writer process: those outside the daemon's (its current affinity, e.g. systemd's
    CPUAffinity=2 3, and ``control.cpu_affinity``, which the loop pins itself to later); () when the
    daemon has them all (it then shares them, at a lower priority)."""
    try:
        mine = set(os.sched_getaffinity(0)) | set(loop_cpus)
        others = set(range(os.cpu_count() or 1)) - mine
    except (AttributeError, OSError):
        return ()
    return tuple(sorted(others))


class Recorder:
    tf_every_ticks = TF_EVERY_TICKS   # extra sources on /tf (and their markers) follow the log's own rate

    def __init__(self, config, directory: str, *, clock_ns=time.time_ns, model=None, writer: str | None = None,
                 lossless: bool = False):
        """``lossless``: a loop on a simulated clock, which runs as fast as the CPU allows: the writer is a
        thread and the loop waits for it when it falls ``queue_size`` records behind, instead of
        dropping, so the log is complete (and the same run after run) whatever the machine's load."""
        self.settings = config.logging   # the logging section
        self.lossless = lossless
        self.config = config
        self.dir = directory
        self.clock_ns = clock_ns
        self.mode = "thread" if lossless else (writer or getattr(self.settings, "writer", "process"))
        self.queue: collections.deque = collections.deque()   # the thread's input; side items for the process
        self.queue_size = self.settings.queue_size
        self._stopping = threading.Event()
        self.dropped = 0
        self.written = 0
        self.pickled = 0         # records the fast packing did not cover (sent as pickles, just as exact)
        self.writer_cpu_ns = 0   # the writer's CPU (encoding, compression, writes), thread or process
        self.error: str | None = None
        self.files: list[str] = []
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._started = False
        self._session = None
        self._sink: McapSink | None = None
        self._proc = None        # writer_process.WriterProcess
        self._lock = threading.Lock()
        self._model = model
        self._busy = False
        self._last_arrow = None
        self._extras: list[tuple[str, dict, object, object, int]] = []
        self._attachments: list[tuple[str, str, bytes, dict]] = []   # extra_attachment: every file gets them
        self._dead = False       # the writer process died: nothing more is sent

    def extra_source(self, topic: str, schema: dict, fn, encode, *, every_ticks: int = 1) -> None:
        """Log ``encode(fn(record), t_ns)`` (a message dict, or None for nothing) on ``topic`` every
        ``every_ticks`` ticks. ``fn`` runs on the loop's thread in ``on_tick``: a hand-off, no I/O.
        ``encode`` runs in the writer thread; a module-level function (or a ``functools.partial`` of
        one) so it can run in another process too. ``topic`` may be one of the recorder's own channels
        if ``schema`` is that channel's (e.g. more transforms on ``/tf``). Call before the loop starts."""
        if self._session is not None:
            raise ValueError(f"extra source {topic}: the session has started (register it before)")
        known = {**SCHEMAS, **{t: sc for t, sc, *_ in self._extras}}.get(topic)
        if known is not None and known != schema:
            raise ValueError(f"extra source {topic}: the channel exists with another schema")
        self._extras.append((topic, schema, fn, encode, max(1, int(every_ticks))))

    def extra_attachment(self, name: str, media_type: str, data: bytes, metadata: dict | None = None) -> None:
        """Attach ``data`` (and a metadata record ``name`` of string values) to every log file, e.g. a
        physics run's MJCF and its hash. Call before the loop starts."""
        self._attachments.append((name, media_type, bytes(data), {k: str(v) for k, v in (metadata or {}).items()}))

    # -- observer side (the loop's thread: hand-off only) ---------------------------------------------
    def on_start(self, session) -> None:
        self._session = session
        model = self._model
        if model is None:
            from ..robot.model import model_for
            model = model_for(session.joint_names)
        setup = dict(settings=self.settings, config_yaml=yaml.safe_dump(_plain(self.config), sort_keys=False),
                     config_path=os.path.abspath(self.config.path), directory=self.dir, session=session,
                     model=model, attachments=tuple(self._attachments))
        if self.mode == "process" and not self.error and not self._extras:
            self._proc = self._spawn(setup)
        if self._proc is None:
            self.mode = "thread"
            self._sink = McapSink(**setup, extras=self._extras)
        self._begin()
        if self.mode == "thread" and not self._thread.is_alive():  # the process did not start
            self._thread.start()

    def _spawn(self, setup):
        import pickle
        from .writer_process import WriterError, WriterProcess
        try:
            blob = pickle.dumps(setup, protocol=pickle.HIGHEST_PROTOCOL)
            cpus = writer_cpus(getattr(self.config.control, "cpu_affinity", ()))
            return WriterProcess.open(os.path.join(self.dir, "unused.mcap"), [], sink=blob, cpus=cpus,
                                      nice=WRITER_NICE, max_buffer_bytes=max(1 << 20, self.queue_size * 4096))
        except (WriterError, pickle.PicklingError, TypeError, AttributeError) as e:
            log.warning("the log writer process did not start (%s); writing in a thread instead", e)
            return None

    def on_tick(self, record) -> None:
        """Hand the record over: a reference (thread), or one packed blob (process)."""
        if self._proc is None:
            item = (self.clock_ns(), _snapshot(record))
            if self._extras:
                n = record.tick
                item += (tuple(fn(record) if n % every == 0 else None for _, _, fn, _, every in self._extras),)
            self._put(item)
            return
        self._send((self.clock_ns(), record))

    def _send(self, item) -> None:
        with self._lock:
            p = self._proc
            if p is None:
                return
            queue = self.queue
            while queue:  # log lines and the last transitions, queued from any thread
                self._send_one(p, queue.popleft())
            if item is not None:
                self._send_one(p, item)

    def _send_one(self, p, item) -> None:
        if self._dead:
            self.dropped += 1
            return
        if p.put_count - p.acked >= self.queue_size:
            p.poll()
            if p.put_count - p.acked >= self.queue_size:
                self.dropped += 1
                return
        blob, fast = tickpack.packed(item)  # a live view among the observers reuses it
        if not fast:
            self.pickled += 1
        try:
            if not p.put_blob(item[1] if isinstance(item[0], str) else item[0], blob):
                self.dropped += 1
        except Exception as e:  # WriterError: the child died: recording stops, the robot does not
            self.dropped += 1
            self._dead = True
            if not self.error:
                self.error = f"log writer process failed ({e}); recording stopped, robot unaffected"
                log.error("%s", self.error)

    def on_stop(self, summary: dict) -> None:
        """Transitions after the last tick's record (the shutdown's end) still go into the log."""
        trs = summary.get("unrecorded_transitions", [])
        if trs:
            self._put(("state", self.clock_ns(), tuple(trs), tuple(summary.get("faults", ()))))

    def start(self, rt=None) -> None:
        """Start the writer thread and the log handler (before the loop starts; ``rt`` is unused: the
        session's facts come in ``on_start``)."""
        self._begin()

    def _begin(self) -> None:
        if self._started:
            return
        self._started = True
        try:
            os.makedirs(self.dir, exist_ok=True)
        except OSError as e:  # the robot runs without a log rather than not at all; said loudly
            self.error = f"log directory {self.dir}: {e.strerror or e}; not recording"
            log.error("%s", self.error)
        if self.mode == "thread":
            self._thread.start()
        handler = _LogHandler(self)
        logging.getLogger("spiderbot").addHandler(handler)
        self._log_handler = handler

    def _put(self, item) -> None:
        if self.lossless:   # wait for the writer (a simulated clock does not mind), never drop
            while len(self.queue) >= self.queue_size and self._thread.is_alive() and not self.error:
                time.sleep(0.001)
        if len(self.queue) >= self.queue_size:
            self.dropped += 1
            return
        self.queue.append(item)  # atomic under the GIL; the writer (or the next tick's hand-off) polls

    def pending(self) -> int:
        """Records handed over and not yet handled by the writer (its file is up to date when 0)."""
        if self._proc is not None:
            from .writer_process import WriterError
            self._send(None)
            with self._lock:
                try:
                    self._proc.flush()
                except WriterError:
                    return 0  # nothing will be handled any more
                self._proc.poll()
                return self._proc.put_count - self._proc.acked + len(self.queue)
        return len(self.queue) + (1 if self._busy else 0)

    def log_message(self, level: int, message: str, name: str, file: str, line: int) -> None:
        self._put(("log", self.clock_ns(), level, message, name, file, line))

    def close(self) -> str | None:
        if hasattr(self, "_log_handler"):
            logging.getLogger("spiderbot").removeHandler(self._log_handler)
        if self._proc is not None:
            self._close_process()
        elif self._thread.is_alive():
            self._stopping.set()
            self._thread.join(timeout=30)
        if self.dropped or self.error:
            log.warning("recorder: %d records dropped%s", self.dropped, f"; {self.error}" if self.error else "")
        return ", ".join(self.files) if self.files else None

    def _close_process(self) -> None:
        from .writer_process import WriterError
        self._send(None)
        p, self._proc = self._proc, None
        try:
            result = p.close()
        except WriterError as e:
            self.error = self.error or f"log writer process failed ({e})"
            self.files = list(p.files)  # as the child announced them (unfinished: `log recover` reads them)
            return
        self.written = result.get("written", 0)
        self.files = list(result.get("files", []))
        self.writer_cpu_ns = result.get("cpu_ns", 0)
        self.error = self.error or result.get("error")

    # -- writer thread ----------------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            stopping = self._stopping.is_set()
            if self._sink is None and not stopping:  # the file opens once the session is known
                self._stopping.wait(0.02)
                continue
            t = time.thread_time_ns()
            sink = self._sink
            while self.queue and sink is not None:
                self._busy = True
                self._handle(self.queue.popleft())
            self._busy = False
            self.writer_cpu_ns += time.thread_time_ns() - t
            if stopping:
                break
            self._stopping.wait(0.02)
        if self._sink is not None:
            self._sink.close()
            self._sync()

    def _handle(self, item) -> None:
        self._sink.handle(item)
        self._sync()

    def _sync(self) -> None:
        s = self._sink
        self.written, self.files = s.written, s.files
        if s.error and not self.error:
            self.error = s.error


class McapSink:
    """The file side of the recorder: items in, MCAP files out. Runs in the writer thread or in the
    writer process (built there from the same picklable arguments)."""

    def __init__(self, *, settings, config_yaml: str, config_path: str, directory: str, session, model,
                 extras=(), attachments=()):
        self.settings = settings   # the logging section
        self._attachments = list(attachments)   # (name, media type, bytes, metadata): in every file
        self._extras = list(extras)  # (topic, schema, fn, encode, every_ticks); thread mode only
        self.config_yaml = config_yaml
        self.config_path = config_path
        self.dir = directory
        self._session = session
        self._model = model
        self._encoder = TickEncoder(session, model)
        self._health_every = max(1, int(round(session.rate_hz / settings.servo_health_hz)))
        self.written = 0
        self.error: str | None = None
        self.files: list[str] = []
        self._writer = None
        self._fh = None
        self._channels: dict[str, int] = {}
        self._file_start = 0
        self._last_flush = 0
        self._last_arrow = None

    def _open(self, t_ns: int) -> None:
        path, self._fh = open_unique(self.dir, len(self.files))
        w = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start(profile="", library="spiderbot_rt")
        self._channels = {}
        extra = {t: sc for t, sc, *_ in self._extras}
        for topic, schema in {**SCHEMAS, "/robot_description": ROBOT_DESCRIPTION, **extra}.items():
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = w.register_channel(topic, "json", sid)
        session = self._session
        w.add_metadata("config", {"yaml": self.config_yaml, "path": self.config_path})
        w.add_metadata("policy", {k: str(v) for k, v in (session.policy_metadata if session else {}).items()})
        w.add_metadata("session", {"policy_file": str(session.policy_file if session else ""),
                                   "joint_names": ",".join(session.joint_names if session else ()),
                                   "observation_terms": json.dumps(session.observation_terms if session else {})})
        w.add_metadata("format", {"version": str(FORMAT_VERSION)})
        write_provenance(w, t_ns, session.policy_file if session else "", session.simulated if session else False)
        for name, media, data, meta in self._attachments:
            w.add_attachment(log_time=t_ns, create_time=t_ns, name=name, media_type=media, data=data)
            if meta:
                w.add_metadata(name, meta)
        if self._model is not None:  # the robot model, for the 3D panel in replays
            urdf = self._model.urdf
            w.add_attachment(log_time=t_ns, create_time=t_ns, name="robot.urdf", media_type="application/xml",
                             data=urdf.encode())
            self._writer = w
            self._write("/robot_description", t_ns, {"data": urdf})
        self._writer = w
        self.files.append(path)
        self._file_start = t_ns
        self._last_flush = t_ns

    def _close_file(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._fh.close()
            self._writer = None

    def close(self) -> None:
        try:
            self._close_file()
        except OSError as e:
            self.error = f"log finish failed ({e.strerror or e})"

    def _write(self, topic: str, t_ns: int, msg: dict) -> None:
        self._writer.add_message(self._channels[topic], log_time=t_ns, publish_time=t_ns, data=dumps(msg))
        self.written += 1

    def handle(self, item) -> None:
        if self.error:
            return  # keep draining so the loop never blocks; nothing more is written
        try:
            t = item[1] if isinstance(item[0], str) else item[0]
            if self._writer is None:
                self._open(t)
            self._encode(item)
            if t - self._last_flush >= self.settings.flush_s * 1e9:
                self._writer.flush()   # closes the chunk: a kill now loses at most flush_s
                self._fh.flush()
                self._last_flush = t
            if (t - self._file_start >= self.settings.rotate_s * 1e9 or
                    self._fh.tell() >= self.settings.rotate_mb * 1e6):
                self._close_file()
        except (OSError, ValueError) as e:
            self.error = f"log write failed ({getattr(e, 'strerror', None) or e}); recording stopped, robot unaffected"
            log.error("%s", self.error)

    def _encode(self, item) -> None:
        if item[0] == "log":
            _, t, level, message, name, file, line = item
            topic, msg = TickEncoder.log(t, level, message, name, file, line)
            self._write(topic, t, msg)
            return
        if item[0] == "state":
            _, t, transitions, faults = item
            for topic, msg in TickEncoder.states(t, transitions, faults):
                self._write(topic, t, msg)
            return
        t, record, *extras = item
        health = record.tick % self._health_every == 0
        topics = EVERY_TICK
        if record.tick % TF_EVERY_TICKS == 0:
            topics = topics | {"/tf"}
        c = record.command
        arrow = None if c is None else (c.vx, c.vy, c.wz, c.fresh)
        if arrow != self._last_arrow or record.tick % MARKERS_AT_LEAST_EVERY_TICKS == 0:
            self._last_arrow = arrow
            topics = topics | {"/markers"}
        for topic, msg in self._encoder.encode(record, t, topics, health=health):
            self._write(topic, t, msg)
        for (topic, _, _, encode, _), value in zip(self._extras, extras[0] if extras else ()):
            msg = None if value is None else encode(value, t)
            if msg is not None:
                self._write(topic, t, msg)


def _snapshot(record):
    """The record with its servo health and bus errors copied: the robot keeps one JointHealth per joint
    and one bus-error dict and updates them in place on later ticks, so a writer that reads the record
    later (the thread) must not see those values change. Arrays are fresh per tick: kept by reference."""
    js = record.joints
    if type(js) is not tickpack.RobotState or type(record) is not tickpack.TickRecord:
        return record  # not the robot's own: nothing known to change later
    jh, get = tickpack.JointHealth, tickpack._GET[tickpack.JointHealth]
    fields = list(tickpack._GET[tickpack.RobotState](js))
    fields[_HEALTH_AT] = {k: jh(*get(h)) if type(h) is jh else h for k, h in js.health.items()}
    fields[_BUS_ERRORS_AT] = dict(js.bus_errors)
    rec = list(tickpack._GET[tickpack.TickRecord](record))
    rec[_JOINTS_AT] = tickpack.RobotState(*fields)
    return tickpack.TickRecord(*rec)


_HEALTH_AT = tickpack._FIELDS[tickpack.RobotState].index("health")
_BUS_ERRORS_AT = tickpack._FIELDS[tickpack.RobotState].index("bus_errors")
_JOINTS_AT = tickpack._FIELDS[tickpack.TickRecord].index("joints")


_LEVELS = {logging.DEBUG: 1, logging.INFO: 2, logging.WARNING: 3, logging.ERROR: 4, logging.CRITICAL: 5}


class _LogHandler(logging.Handler):
    def __init__(self, recorder: Recorder):
        super().__init__(logging.INFO)
        self.recorder = recorder

    def emit(self, record: logging.LogRecord) -> None:
        self.recorder.log_message(_LEVELS.get(record.levelno, 0), record.getMessage(), record.name,
                                  record.pathname, record.lineno)


def _plain(obj):
    import dataclasses
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "name") and hasattr(obj, "family"):
        return obj.name  # a servo Model
    return obj
