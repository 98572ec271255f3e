"""The MCAP session recorder. The loop only copies a few arrays into a bounded deque (``tick``): no
lock, no syscall, no thread wake-up on the hot path. A background thread wakes every 20 ms, encodes
JSON and writes. A full deque drops the record and counts it: the loop never waits on disk. Chunks are flushed every ``flush_s`` so a SIGKILL loses about that much; files rotate
by size and duration; a write error (full disk) stops recording, is counted and reported, and the
robot keeps running."""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time

import yaml
from mcap.writer import CompressionType, Writer

from .schemas import SCHEMAS

log = logging.getLogger("spiderbot.logs")


def _ts(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _lst(a) -> list:
    return [round(float(x), 6) for x in a]


class Recorder:
    def __init__(self, config, directory: str, *, clock_ns=time.time_ns):
        self.cfg = config.logging
        self.config = config
        self.dir = directory
        self.clock_ns = clock_ns
        self.queue: collections.deque = collections.deque()
        self.queue_size = self.cfg.queue_size
        self._stopping = threading.Event()
        self.dropped = 0
        self.written = 0
        self.error: str | None = None
        self.files: list[str] = []
        self._writer = None
        self._fh = None
        self._channels: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._health_every = 1
        self._meta: dict = {}
        self._joint_names: list[str] = []
        self._term_slices: dict = {}
        self._file_start = 0
        self._last_flush = 0
        self._busy = False

    # -- loop side (hot path: copies only) ------------------------------------------------------------
    def start(self, rt) -> None:
        try:
            os.makedirs(self.dir, exist_ok=True)
        except OSError as e:  # the robot runs without a log rather than not at all; said loudly
            self.error = f"log directory {self.dir}: {e.strerror or e}; not recording"
            log.error("%s", self.error)
        self._joint_names = list(rt.robot.names)
        self._term_slices = {k: list(v) for k, v in rt.policy.contract.offsets().items()}
        self._health_every = max(1, int(round(self.config.control.rate_hz / self.cfg.servo_health_hz)))
        self._meta = {"policy": rt.policy.metadata, "policy_file": rt.policy.path}
        self._robot = rt.robot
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

    def tick(self, loop, t0: int) -> None:
        """Hand the tick over. No copies: every array here is made fresh each tick (the IMU reading,
        the robot state, the ORT output, the shaped targets, the observation copy) and never written
        again, so references are enough."""
        imu, rs, cmd = loop.last_imu, loop.last_state, loop.last_command
        rec = ("tick", self.clock_ns(), loop.tick, getattr(loop, "_deadline", t0), t0,
               getattr(loop, "_phases", {}), loop.stats.overruns,
               imu.accel, imu.gyro, imu.temperature_c, imu.projected_gravity, imu.healthy,
               imu.reason, imu.samples,
               rs.position, rs.velocity, rs.counts, rs.responded,
               [h.load for h in rs.health.values()],
               cmd.vx, cmd.vy, cmd.wz, cmd.mode, cmd.source, cmd.sequence, cmd.fresh,
               loop.last_obs, loop.last_raw_action, loop.inference_ns, loop.state.value,
               loop.targets)
        self._put(rec)
        if loop.tick % self._health_every == 0:
            # the bus statistics are formatted by the writer thread, not here
            health = {n: (h.load, h.voltage, h.temperature, h.error_bits, h.current_a, h.torque_enable, h.tick)
                      for n, h in rs.health.items()}
            self._put(("health", self.clock_ns(), health))

    def state(self, transition, faults) -> None:
        self._put(("state", self.clock_ns(), transition.tick, transition.old.value, transition.new.value,
                   transition.reason, list(faults)))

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
        name = time.strftime("spiderbot-%Y%m%d-%H%M%S", time.gmtime(t_ns / 1e9))
        path = os.path.join(self.dir, f"{name}-{len(self.files):03d}.mcap")
        self._fh = open(path, "wb")
        w = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start(profile="", library="spiderbot_rt")
        self._channels = {}
        for topic, schema in SCHEMAS.items():
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            self._channels[topic] = w.register_channel(topic, "json", sid)
        cfg_text = yaml.safe_dump(_plain(self.config), sort_keys=False)
        w.add_metadata("config", {"yaml": cfg_text, "path": os.path.abspath(self.config.path)})
        w.add_metadata("policy", {k: str(v) for k, v in self._meta.get("policy", {}).items()})
        w.add_metadata("session", {"policy_file": str(self._meta.get("policy_file", "")),
                                   "joint_names": ",".join(self._joint_names),
                                   "observation_terms": json.dumps(self._term_slices)})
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
        msg["timestamp"] = _ts(t_ns)
        self._writer.add_message(self._channels[topic], log_time=t_ns, publish_time=t_ns,
                                 data=json.dumps(msg, separators=(",", ":")).encode())
        self.written += 1

    def _run(self) -> None:
        while True:
            stopping = self._stopping.is_set()
            while self.queue:
                self._busy = True
                self._handle(self.queue.popleft())
            self._busy = False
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
            t = item[1]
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
        except OSError as e:
            self.error = f"log write failed ({e.strerror or e}); recording stopped, robot unaffected"
            log.error("%s", self.error)

    def _encode(self, item) -> None:
        kind, t = item[0], item[1]
        if kind == "tick":
            (_, t, tick, sched, actual, phases, overruns, acc, gyr, temp, grav, healthy, reason, samples,
             pos, vel, counts, responded, load, vx, vy, wz, mode, source, seq, fresh, obs, action, inf_ns,
             state, targets) = item
            self._write("/imu", t, {"accel": _lst(acc), "gyro": _lst(gyr), "temperature": temp,
                                    "projected_gravity": _lst(grav), "healthy": healthy, "reason": reason,
                                    "samples": samples})
            self._write("/joint_states", t, {"name": self._joint_names, "position": _lst(pos),
                                             "velocity": _lst(vel), "load": _lst(load),
                                             "counts": [int(c) for c in counts],
                                             "responded": [bool(r) for r in responded]})
            self._write("/command", t, {"vx": vx, "vy": vy, "wz": wz, "mode": mode, "source": source,
                                        "sequence": seq, "fresh": fresh, "tick": tick})
            self._write("/policy", t, {"observation": _lst(obs), "terms": self._term_slices,
                                       "action": _lst(action), "inference_ms": inf_ns / 1e6,
                                       "active": state == "RUNNING", "tick": tick})
            robot_joints = self._robot.joints
            self._write("/targets", t, {"name": self._joint_names, "position": _lst(targets),
                                        "counts": [j.to_counts(float(x)) for j, x in zip(robot_joints, targets)]})
            self._write("/timing", t, {"tick": tick, "scheduled_ns": sched, "actual_ns": actual,
                                       "lateness_ms": (actual - sched) / 1e6, "state": state,
                                       "phases_ms": {k: v / 1e6 for k, v in phases.items()},
                                       "overruns": overruns})
        elif kind == "health":
            _, t, health = item
            buses = self._robot.bus_stats()  # plain counters, read from this thread
            self._write("/servo_health", t, {
                "joints": {n: {"load": h[0], "voltage": h[1] if h[1] == h[1] else None,
                               "temperature": h[2] if h[2] == h[2] else None, "error_bits": h[3],
                               "current_a": h[4] if h[4] == h[4] else None, "torque_enable": h[5],
                               "read_tick": h[6]}
                           for n, h in health.items()},
                "buses": buses})  # json turns the integer servo IDs into keys itself
        elif kind == "state":
            _, t, tick, old, new, reason, faults = item
            self._write("/state", t, {"tick": tick, "from": old, "to": new, "reason": reason, "faults": faults})
        elif kind == "log":
            _, t, level, message, name, file, line = item
            self._write("/log", t, {"level": level, "message": message, "name": name, "file": file,
                                    "line": line})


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
