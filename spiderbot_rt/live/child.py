"""The live view's own process: the Foxglove WebSocket server (foxglove-sdk), its channels and clients,
and all the encoding, off the control loop's interpreter (no GIL shared with it) and, where the daemon
leaves CPUs free, off its cores. Started by ``server.LiveServer.listen`` as
``python -m spiderbot_rt.live.child '<json options>'``.

Input (stdin, from the daemon), frames of ``u8 kind, u32 length, payload`` (``FRAME``):

* ``SETUP``: a pickled dict ``session, model, every {topic: ticks}, schemas {topic: schema}, extras
  [(topic, encode)]``, once, when the loop starts: the channels are made then;
* ``TICK``: a ``logs.tickpack`` blob, which ``tickpack.unpack`` turns back into the very TickRecord the
  loop emitted; encoded with the recorder's ``TickEncoder``, so the messages are the log's, byte for byte;
* ``TICK_EXTRAS``: ``u32`` blob length, the blob, then a pickled tuple of the extra sources' values;
* ``LOG``: a marshalled log line ``(t_ns, level, message, name, file, line)``;
* ``ADVERTISE``: a pickled dict ``schemas {topic: schema}, model``, first, as soon as the port is bound: the
  channels are advertised and the robot description served from then on (``SETUP`` adds its extras).

The last ``/state`` message and the last ``RECENT_LOG_LINES`` log lines are kept and sent again when a
client subscribes to ``/state`` or ``/log``, so a viewer that connects while the robot calibrates or waits
latched reads the state, its reason, the latched faults and what the daemon said (a client subscribed
already sees those lines a second time).

Output (stdout, to the daemon), JSON lines: first ``{"port"}`` once bound (or ``{"error"}`` and exit 1),
then ``{"subscribed", "received", "published", "cpu_ns"}`` when whether anyone is subscribed changes and
every ``STATUS_EVERY_S``; the last one at exit has ``"final": true``.

The input is polled (``POLL_S``), never blocked on: a daemon's write into a pipe that a reader waits on
wakes the reader, and on a busy board that wake-up can preempt the loop in its tick (the MCAP writer
process does the same). End of input (the daemon closed it, or died) stops the server and exits, so the
process is never orphaned. SIGINT/SIGTERM (a Ctrl-C to the terminal's process group, systemd's stop to
the unit's cgroup) are ignored: the daemon ends it by closing the pipe.
"""

from __future__ import annotations

import collections
import json
import marshal
import os
import pickle
import signal
import struct
import sys
import time

FRAME = struct.Struct("<BI")
U32 = struct.Struct("<I")
SETUP, TICK, TICK_EXTRAS, LOG, ADVERTISE = 1, 2, 3, 4, 5
POLL_S = 0.05             # the view lags the loop by at most about this
STATUS_EVERY_S = 1.0
ROBOT_DESCRIPTION_EVERY_S = 2.0
ROBOT_DESCRIPTION = "/robot_description"
STATE = "/state"
LOG_TOPIC = "/log"
RECENT_LOG_LINES = 20     # sent again to a client that subscribes to /log (the others see them twice)


def _say(msg: dict) -> None:
    """One status line; dropped if the daemon is not reading (a line < PIPE_BUF is written whole or not)."""
    try:
        os.write(1, (json.dumps(msg) + "\n").encode())
    except (BlockingIOError, BrokenPipeError, OSError):
        pass


class LiveChild:
    def __init__(self, host: str, port: int, name: str):
        import foxglove
        from foxglove.websocket import ServerListener
        self._foxglove = foxglove
        self.context = foxglove.Context()
        self.describe_at = 0.0
        child = self

        class Listener(ServerListener):
            def on_subscribe(self, client, channel):
                if channel.topic == ROBOT_DESCRIPTION:
                    child.describe_at = 0.0  # send it now, not in up to 2 s
                elif channel.topic in (STATE, LOG_TOPIC):
                    child.restate = True     # the current state and the recent log lines again, for the newcomer

        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                            server_listener=Listener())
        self.port = self.server.port
        self.restate = False
        self.last_state: tuple[int, dict] | None = None   # (t_ns, the last /state message)
        self.recent_logs: collections.deque = collections.deque(maxlen=RECENT_LOG_LINES)
        self.channels: dict = {}
        self.every: dict[str, int] = {}
        self.extras: list = []     # (topic, encode), in the order of the values in a TICK_EXTRAS frame
        self.encoder = None
        self.model = None
        self.received = 0
        self.published: collections.Counter = collections.Counter()

    def advertise(self, schemas: dict, model=None) -> None:
        """Channels for ``schemas`` (those not made yet); the robot model, once known."""
        for t, schema in schemas.items():
            if t not in self.channels:
                self.channels[t] = self._foxglove.Channel(t, schema=schema, context=self.context)
        if model is not None:
            self.model = model

    def setup(self, s: dict) -> None:
        from ..logs.encoding import TickEncoder
        self.advertise(s["schemas"], s["model"])
        self.encoder = TickEncoder(s["session"], self.model)
        self.every = dict(s["every"])
        self.extras = list(s["extras"])

    def subscribed(self) -> bool:
        return any(ch.has_sinks() for ch in self.channels.values())

    def handle(self, kind: int, payload: bytes) -> None:
        from ..logs import tickpack
        from ..logs.encoding import TickEncoder
        if kind == TICK:
            self.tick(tickpack.unpack(payload)[1], ())
        elif kind == TICK_EXTRAS:
            (n,) = U32.unpack_from(payload)
            self.tick(tickpack.unpack(payload[4:4 + n])[1], pickle.loads(payload[4 + n:]))
        elif kind == LOG:
            line = marshal.loads(payload)
            topic, msg = TickEncoder.log(*line)
            self.send(topic, line[0], msg)
        elif kind == SETUP:
            self.setup(pickle.loads(payload))
        elif kind == ADVERTISE:
            a = pickle.loads(payload)
            self.advertise(a["schemas"], a.get("model"))

    def tick(self, record, extras) -> None:
        if self.encoder is None:
            return
        self.received += 1
        channels, n = self.channels, record.tick
        due = {t for t, every in self.every.items() if n % every == 0 and channels[t].has_sinks()}
        if record.transitions and STATE in channels:
            if channels[STATE].has_sinks():
                due.add(STATE)
            else:  # nobody to tell now: kept for whoever subscribes later (restate)
                from ..logs.encoding import TickEncoder
                self.last_state = (record.wall_ns or time.time_ns(),
                                   TickEncoder.states(record.wall_ns or time.time_ns(), record.transitions,
                                                      record.faults)[-1][1])
        if not due:
            return
        t_ns = record.wall_ns or time.time_ns()
        for topic, msg in self.encoder.encode(record, t_ns, due, health="/servo_health" in due):
            self.send(topic, t_ns, msg)
        for (topic, encode), value in zip(self.extras, extras):
            msg = None if value is None or topic not in due else encode(value, t_ns)
            if msg is not None:
                self.send(topic, t_ns, msg)

    def describe(self, now: float) -> None:
        if now >= self.describe_at and self.model is not None:
            self.describe_at = now + ROBOT_DESCRIPTION_EVERY_S
            self.send(ROBOT_DESCRIPTION, time.time_ns(), {"data": self.model.urdf})
        if self.restate:
            self.restate = False
            if self.last_state is not None:
                self.send(STATE, *self.last_state)
            for t_ns, msg in list(self.recent_logs):
                self.send(LOG_TOPIC, t_ns, msg, keep=False)

    def send(self, topic: str, t_ns: int, msg: dict, keep: bool = True) -> None:
        from ..logs.encoding import dumps
        if topic == STATE:
            self.last_state = (t_ns, msg)
        elif topic == LOG_TOPIC and keep:
            self.recent_logs.append((t_ns, msg))
        ch = self.channels.get(topic)
        if ch is not None:
            ch.log(dumps(msg), log_time=t_ns)
            self.published[topic] += 1

    def status(self, **extra) -> dict:
        return {"subscribed": self.subscribed(), "received": self.received, "published": dict(self.published),
                "cpu_ns": time.process_time_ns(), **extra}

    def close(self) -> None:
        self.server.stop()


def serve(child: LiveChild, fd: int = 0) -> None:
    import logging
    log = logging.getLogger("spiderbot.live")
    os.set_blocking(fd, False)
    buf = bytearray()
    size, unpack = FRAME.size, FRAME.unpack_from
    was_subscribed, status_at = None, 0.0
    failures = 0
    while True:
        try:
            chunk = os.read(fd, 1 << 20)
        except BlockingIOError:
            chunk = None
        if chunk == b"":
            break  # the daemon closed the pipe, or died
        if chunk:
            buf += chunk
            pos, n = 0, len(buf)
            while n - pos >= size:
                kind, length = unpack(buf, pos)
                end = pos + size + length
                if end > n:
                    break
                try:
                    child.handle(kind, bytes(buf[pos + size:end]))
                except Exception:  # one bad record must not end the view; said once per 100
                    failures += 1
                    if failures % 100 == 1:
                        log.exception("live view: a record could not be served (%d so far)", failures)
                pos = end
            del buf[:pos]
            if len(chunk) == 1 << 20:
                continue  # more is waiting
        now = time.monotonic()
        child.describe(now)
        subscribed = child.subscribed()
        if subscribed != was_subscribed or now >= status_at:
            was_subscribed, status_at = subscribed, now + STATUS_EVERY_S
            _say(child.status())
        time.sleep(POLL_S)


def main(argv) -> int:
    opts = json.loads(argv[1])
    from ..logs.writer_process import placement
    placement(opts.get("cpus", ""), int(opts.get("nice", 0)))
    if opts.get("idle"):
        try:  # SCHED_IDLE: any other task that wakes takes the CPU from it at once (see server.LIVE_IDLE)
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (OSError, AttributeError):
            pass  # refused (a sandbox): the nice value stands
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    import logging
    # the daemon's stderr (the journal): problems only, not the SDK's connect/disconnect chatter
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    try:
        child = LiveChild(opts["host"], int(opts["port"]), opts.get("name", "spiderbot"))
    except Exception as e:  # the SDK's own error type for a busy port or a bad address
        _say({"error": str(e) or type(e).__name__})
        return 1
    os.set_blocking(1, False)
    _say({"port": child.port, "pid": os.getpid()})
    try:
        serve(child)
    finally:
        child.close()
        os.set_blocking(1, True)
        _say(child.status(final=True))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
