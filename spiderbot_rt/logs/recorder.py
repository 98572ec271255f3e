"""The MCAP session recorder, a ``TickObserver``. ``on_tick`` only appends the record's reference (and
the log time) to a bounded deque: no copy, no encoding, no lock, no syscall, no thread wake-up on the
loop's thread. A background thread wakes every 20 ms, encodes (``encoding.TickEncoder``: pure functions
record -> messages) and writes. A full deque drops the record and counts it: the loop never waits on disk.
Chunks are flushed every ``flush_s`` so a SIGKILL loses about that much; files rotate by size and
duration; a write error (full disk) stops recording, is counted and reported, and the robot keeps
running.

Extra sources (``extra_source``): per-tick values the loop cannot know, such as a simulator's ground
truth, logged on their own channels. Their ``fn(record)`` runs in ``on_tick`` (it must be cheap and its
value must not change afterwards) and the value travels beside the record's reference; their
``encode(value, t_ns)`` runs in the writer thread like the record's own encoding."""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time

import yaml
from mcap.writer import CompressionType, Writer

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


class Recorder:
    def __init__(self, config, directory: str, *, clock_ns=time.time_ns, model=None):
        self.cfg = config.logging
        self.config = config
        self.dir = directory
        self.clock_ns = clock_ns
        self.queue: collections.deque = collections.deque()
        self.queue_size = self.cfg.queue_size
        self._stopping = threading.Event()
        self.dropped = 0
        self.written = 0
        self.writer_cpu_ns = 0   # the writer thread's CPU (encoding, compression, writes)
        self.error: str | None = None
        self.files: list[str] = []
        self._writer = None
        self._fh = None
        self._channels: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._health_every = 1
        self._session = None
        self._encoder: TickEncoder | None = None
        self._model = model
        self._file_start = 0
        self._last_flush = 0
        self._busy = False
        self._last_arrow = None
        self._extras: list[tuple[str, dict, object, object, int]] = []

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

    # -- observer side (the loop's thread: hand-off only) ---------------------------------------------
    def on_start(self, session) -> None:
        self._session = session
        if self._model is None:
            from ..robot.model import model_for
            self._model = model_for(session.joint_names)
        self._encoder = TickEncoder(session, self._model)
        self._health_every = max(1, int(round(session.rate_hz / self.cfg.servo_health_hz)))
        self._begin()

    def on_tick(self, record) -> None:
        """Hand the record over: its arrays are fresh per tick and read-only, so a reference is enough."""
        if self._extras:
            n = record.tick
            self._put((self.clock_ns(), record, tuple(fn(record) if n % every == 0 else None
                                                      for _, _, fn, _, every in self._extras)))
        else:
            self._put((self.clock_ns(), record))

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
        if self._thread.is_alive():
            return
        try:
            os.makedirs(self.dir, exist_ok=True)
        except OSError as e:  # the robot runs without a log rather than not at all; said loudly
            self.error = f"log directory {self.dir}: {e.strerror or e}; not recording"
            log.error("%s", self.error)
        self._thread.start()
        handler = _LogHandler(self)
        logging.getLogger("spiderbot").addHandler(handler)
        self._log_handler = handler

    def _put(self, item) -> None:
        if len(self.queue) >= self.queue_size:
            self.dropped += 1
            return
        self.queue.append(item)  # atomic under the GIL; the writer polls

    def pending(self) -> int:
        return len(self.queue) + (1 if self._busy else 0)

    def log_message(self, level: int, message: str, name: str, file: str, line: int) -> None:
        self._put(("log", self.clock_ns(), level, message, name, file, line))

    def close(self) -> str | None:
        if self._thread.is_alive():
            self._stopping.set()
            self._thread.join(timeout=30)
        if hasattr(self, "_log_handler"):
            logging.getLogger("spiderbot").removeHandler(self._log_handler)
        if self.dropped or self.error:
            log.warning("recorder: %d records dropped%s", self.dropped, f"; {self.error}" if self.error else "")
        return ", ".join(self.files) if self.files else None

    # -- writer thread ----------------------------------------------------------------------------------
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
        cfg_text = yaml.safe_dump(_plain(self.config), sort_keys=False)
        w.add_metadata("config", {"yaml": cfg_text, "path": os.path.abspath(self.config.path)})
        w.add_metadata("policy", {k: str(v) for k, v in (session.policy_metadata if session else {}).items()})
        w.add_metadata("session", {"policy_file": str(session.policy_file if session else ""),
                                   "joint_names": ",".join(session.joint_names if session else ()),
                                   "observation_terms": json.dumps(session.observation_terms if session else {})})
        w.add_metadata("format", {"version": str(FORMAT_VERSION)})
        write_provenance(w, t_ns, session.policy_file if session else "", session.simulated if session else False)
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

    def _write(self, topic: str, t_ns: int, msg: dict) -> None:
        self._writer.add_message(self._channels[topic], log_time=t_ns, publish_time=t_ns, data=dumps(msg))
        self.written += 1

    def _run(self) -> None:
        while True:
            stopping = self._stopping.is_set()
            if self._encoder is None and not stopping:  # the file opens once the session is known
                self._stopping.wait(0.02)
                continue
            t = time.thread_time_ns()
            while self.queue:
                self._busy = True
                self._handle(self.queue.popleft())
            self._busy = False
            self.writer_cpu_ns += time.thread_time_ns() - t
            if stopping:
                break
            self._stopping.wait(0.02)
        try:
            self._close_file()
        except OSError as e:
            self.error = f"log finish failed ({e.strerror or e})"

    def _handle(self, item) -> None:
        if self.error:
            return  # keep draining so the loop never blocks; nothing more is written
        try:
            t = item[1] if isinstance(item[0], str) else item[0]
            if self._writer is None:
                self._open(t)
            self._encode(item)
            if t - self._last_flush >= self.cfg.flush_s * 1e9:
                self._writer.flush()   # closes the chunk: a kill now loses at most flush_s
                self._fh.flush()
                self._last_flush = t
            if (t - self._file_start >= self.cfg.rotate_s * 1e9 or
                    self._fh.tell() >= self.cfg.rotate_mb * 1e6):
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
