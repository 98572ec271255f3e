"""``run --live``: the tick records served over Foxglove's WebSocket protocol (foxglove-sdk), so the
Foxglove app connects to ``ws://robot:8765`` and shows the robot moving.

A ``TickObserver``. On the loop's thread ``on_tick`` appends the record's reference to a bounded deque
(the oldest is dropped when full: the loop never waits). A publisher thread wakes every 20 ms, takes
the records, and for each channel that is due (a per-channel rate, by tick number) and has a
subscriber, encodes it with the recorder's own encoder (same schemas, same messages as the log) and
hands the bytes to the SDK, whose own threads talk to the clients. Transitions are never decimated.

``extra_source`` (as the recorder's): per-tick values the loop cannot know (a physics run's ground
truth), taken by ``fn(record)`` in ``on_tick`` on the ticks the channel is due, encoded in the publisher
thread.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

from ..errors import SpiderbotError
from ..logs.encoding import TickEncoder, dumps
from ..logs.schemas import ROBOT_DESCRIPTION, SCHEMAS

log = logging.getLogger("spiderbot.live")

DEFAULT_PORT = 8765
# Hz per channel: what a person watching needs, not every tick (the log has every tick); a channel is
# sent every round(rate_hz / Hz) ticks (16.7 Hz: every 3rd tick at 50 Hz). Chosen so the view costs the
# loop's process about +10 % CPU (bench live); the 3D model still moves smoothly at 16.7 Hz.
DEFAULT_RATES = {
    "/joint_states": 16.7, "/tf": 16.7, "/imu": 10.0, "/markers": 10.0, "/command": 10.0, "/timing": 10.0,
    "/servo_health": 2.0, "/state": None, "/log": None,  # None: every event
    "/sim/ground_truth": 10.0, "/sim/contacts": 10.0,   # physics runs only (extra sources)
}
# the debugging channels are in every log; live only when asked for (LiveServer(rates={...}))
OPTIONAL_RATES = {"/targets": 10.0, "/joint_raw": 5.0, "/policy": 5.0}
ROBOT_DESCRIPTION_EVERY_S = 2.0
PUBLISH_EVERY_S = 0.05  # the publisher wakes this often and sends what is due (the view lags by at most this)


class LiveError(SpiderbotError):
    pass


class LiveServer:
    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, rates: dict | None = None,
                 model=None, queue_size: int = 256, name: str = "spiderbot"):
        try:
            import foxglove  # noqa: F401
        except ImportError:
            raise LiveError("run --live needs foxglove-sdk: pip install 'spiderbot_rt[live]'") from None
        self.host, self.port, self.name = host, port, name
        self.rates = {k: v for k, v in {**DEFAULT_RATES, **(rates or {})}.items() if v != 0}
        self.queue: collections.deque = collections.deque(maxlen=queue_size)
        self.model = model
        self.published = collections.Counter()
        self.received = 0
        self.publisher_cpu_ns = 0   # this module's own thread (encoding + hand-off to the SDK)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live", daemon=True)
        self._server = None
        self._channels: dict = {}
        self._every: dict[str, int] = {}
        self._encoder = None
        self._describe_at = 0.0
        self._log_handler = None
        self._extras: list = []   # (topic, schema, fn, encode, every_ticks)

    def extra_source(self, topic: str, schema: dict, fn, encode, *, every_ticks: int | None = None) -> None:
        """Serve ``encode(fn(record), t_ns)`` (a message dict, or None) on ``topic`` every ``every_ticks``
        ticks (default: the topic's configured rate; a topic without one is not served). ``fn`` runs on the
        loop's thread; call before the loop starts."""
        self._extras.append((topic, schema, fn, encode, every_ticks))

    def listen(self) -> None:
        """Bind the WebSocket server (before the robot starts, so a busy port is one clear error)."""
        import foxglove
        from foxglove.websocket import ServerListener
        self._context = foxglove.Context()
        live = self

        class Listener(ServerListener):
            def on_subscribe(self, client, channel):
                if channel.topic == "/robot_description":
                    live._describe_at = 0.0  # send it now, not in up to 2 s

        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self.port,
                                                 context=self._context, server_listener=Listener())
        except Exception as e:  # the SDK's own error type for a busy port or a bad address
            raise LiveError(f"live server on {self.host}:{self.port}: {e}") from None
        self.port = self._server.port

    # -- observer side (the loop's thread: hand-off only) ---------------------------------------------
    def on_start(self, session) -> None:
        import foxglove
        if self._server is None:
            self.listen()
        if self.model is None:
            from ..robot.model import model_for
            self.model = model_for(session.joint_names)
        self._encoder = TickEncoder(session, self.model)
        self._every = {t: max(1, round(session.rate_hz / hz)) for t, hz in self.rates.items() if hz is not None}
        schemas = {**SCHEMAS, "/robot_description": ROBOT_DESCRIPTION}
        self._channels = {t: foxglove.Channel(t, schema=s, context=self._context) for t, s in schemas.items()
                          if t in self.rates or t == "/robot_description"}
        extras = []
        for topic, schema, fn, encode, every in self._extras:
            every = every or self._every.get(topic)
            if every is None or (topic in schemas and schemas[topic] != schema):
                continue
            if topic not in self._channels:
                self._channels[topic] = foxglove.Channel(topic, schema=schema, context=self._context)
            self._every.setdefault(topic, every)
            extras.append((topic, fn, encode, every))
        self._extras = extras
        self._every = {t: n for t, n in self._every.items() if t in self._channels}
        self._thread.start()
        self._log_handler = _LogHandler(self.queue)
        logging.getLogger("spiderbot").addHandler(self._log_handler)
        log.info("live view: ws://%s:%d (Foxglove: Open connection -> Foxglove WebSocket)", self.host, self.port)

    def on_tick(self, record) -> None:
        if self._extras:
            n = record.tick
            record = _WithExtras(record, tuple(fn(record) if n % every == 0 else None
                                               for _, fn, _, every in self._extras))
        self.queue.append(record)  # a full deque drops its oldest: the loop never waits

    def on_stop(self, summary: dict) -> None:
        self.close()

    def close(self) -> None:
        if self._log_handler is not None:
            logging.getLogger("spiderbot").removeHandler(self._log_handler)
            self._log_handler = None
        if self._thread.is_alive():
            self._stop.set()
            self._thread.join(timeout=5)
        if self._server is not None:
            self._server.stop()
            self._server = None

    # -- publisher thread -------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(PUBLISH_EVERY_S):
            t = time.thread_time_ns()
            try:
                self._publish_pending()
            except Exception:  # the view must never take the robot down; say it once per burst
                log.exception("live publisher")
            self.publisher_cpu_ns += time.thread_time_ns() - t

    def _publish_pending(self) -> None:
        now = time.monotonic()
        if now >= self._describe_at and self.model is not None:
            self._describe_at = now + ROBOT_DESCRIPTION_EVERY_S
            self._send("/robot_description", time.time_ns(), {"data": self.model.urdf})
        while self.queue:
            item = self.queue.popleft()
            if isinstance(item, tuple):  # a log line
                topic, msg = TickEncoder.log(*item)
                self._send(topic, item[0], msg)
                continue
            self.received += 1
            extras = ()
            if isinstance(item, _WithExtras):
                item, extras = item.record, item.values
            due = {t for t, n in self._every.items() if item.tick % n == 0 and self._channels[t].has_sinks()}
            if item.transitions and "/state" in self._channels and self._channels["/state"].has_sinks():
                due.add("/state")
            if not due:
                continue
            t_ns = item.wall_ns or time.time_ns()
            for topic, msg in self._encoder.encode(item, t_ns, due, health="/servo_health" in due):
                self._send(topic, t_ns, msg)
            for (topic, _, encode, _), value in zip(self._extras, extras):
                msg = None if value is None or topic not in due else encode(value, t_ns)
                if msg is not None:
                    self._send(topic, t_ns, msg)
            time.sleep(0)  # let a waiting loop thread have the GIL now, not at the next switch interval

    def _send(self, topic: str, t_ns: int, msg: dict) -> None:
        ch = self._channels.get(topic)
        if ch is not None:
            ch.log(dumps(msg), log_time=t_ns)
            self.published[topic] += 1


class _WithExtras:
    """A record and its extra sources' values, as queued."""

    __slots__ = ("record", "values")

    def __init__(self, record, values):
        self.record, self.values = record, values


_LEVELS = {logging.DEBUG: 1, logging.INFO: 2, logging.WARNING: 3, logging.ERROR: 4, logging.CRITICAL: 5}


class _LogHandler(logging.Handler):
    def __init__(self, queue):
        super().__init__(logging.INFO)
        self.queue = queue

    def emit(self, r: logging.LogRecord) -> None:
        self.queue.append((time.time_ns(), _LEVELS.get(r.levelno, 0), r.getMessage(), r.name, r.pathname,
                           r.lineno))
