"""``fleet record``: every robot's status, tick records, events and liveliness into one MCAP file.

One channel per robot and stream (``/<robot>/status``, ``/<robot>/tick``, ``/<robot>/event``, and
``/<robot>/alive`` with {"alive": bool}), JSON messages with a permissive schema, log time = receive time.
Zenoh's callbacks only append to a bounded queue; this thread writes.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import threading
import time

from . import PREFIX, name_of

SCHEMA = json.dumps({"type": "object", "title": "spiderbot fleet message"}).encode()


def record(session, out_dir: str, duration: float | None = None, max_queue: int = 65536) -> tuple[str, dict]:
    import zenoh
    from mcap.writer import CompressionType, Writer
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, time.strftime("fleet-%Y%m%d-%H%M%S.mcap", time.gmtime()))
    q: collections.deque = collections.deque(maxlen=max_queue)
    wake, stop = threading.Event(), threading.Event()

    def on_data(sample):
        parts = str(sample.key_expr).split("/")
        q.append((time.time_ns(), f"/{parts[1]}/{parts[2]}", sample.payload.to_bytes()))
        wake.set()

    def on_alive(sample):
        alive = sample.kind == zenoh.SampleKind.PUT
        q.append((time.time_ns(), f"/{name_of(sample.key_expr)}/alive", json.dumps({"alive": alive}).encode()))
        wake.set()

    subs = [session.declare_subscriber(f"{PREFIX}/*/{leaf}", on_data) for leaf in ("status", "tick", "event")]
    subs.append(session.liveliness().declare_subscriber(f"{PREFIX}/*/alive", on_alive, history=True))
    if duration is None and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    counts: collections.Counter = collections.Counter()
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="spiderbot_rt fleet")
        sid = w.register_schema("spiderbot fleet message", "jsonschema", SCHEMA)
        channels: dict[str, int] = {}
        end = None if duration is None else time.monotonic() + duration
        try:
            while True:
                done = stop.is_set() or (end is not None and time.monotonic() >= end)
                while q:
                    t_ns, topic, data = q.popleft()
                    if topic not in channels:
                        channels[topic] = w.register_channel(topic, "json", sid)
                    w.add_message(channels[topic], log_time=t_ns, publish_time=t_ns, data=data)
                    counts[topic.rsplit("/", 1)[1]] += 1
                if done:
                    break
                wake.wait(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic())))
                wake.clear()
        finally:
            for s in subs:
                s.undeclare()
            w.finish()
    counts["robots"] = len({t.split("/")[1] for t in channels})
    return path, dict(counts)
