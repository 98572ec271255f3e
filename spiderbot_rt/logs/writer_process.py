"""An MCAP writer in its own process, so that compression, chunking and file I/O never run on the
control loop's interpreter (no GIL shared with it) nor, with ``cpus``, on its core.

The parent only appends compact binary records to a buffer: ``put()`` costs a ``struct.pack`` and a
``bytearray`` extend, no system call. The buffer goes down a pipe in batches (when it holds
``batch_bytes``, or ``max_delay_s`` after its first record). The child owns the ``mcap`` Writer and
writes every record as given: the file is exactly what an in-process Writer would produce with the
same schemas, channels and messages, so independent MCAP readers see no difference.

Wire format on the pipe (parent -> child), all little-endian:

* a header: ``u32`` length + JSON ``{"path", "profile", "library", "compression", "chunk_size",
  "channels": [{"topic", "message_encoding", "schema_name", "schema_encoding", "schema": base64}],
  "metadata": {name: {key: value}}}``; channel *i* in the list is channel index *i* below;
* records: ``u16`` channel index, ``u32`` payload length, ``u64`` log time (ns), payload bytes;
* a control record: channel index 0xFFFF, its payload JSON ``{"op": "rotate", "path", "metadata"}``
  (finish this file, start the next with the same channels);
* end of input: finish the file and exit; the child prints ``{"written", "files"}`` as JSON.

If the child cannot keep up, the pipe fills: the parent keeps up to ``max_buffer_bytes`` pending and
then drops records (counted in ``dropped``) rather than block the loop.

API: ``w = WriterProcess.open(path, channels, metadata=..., cpus=..., nice=...)``,
``w.put(topic, log_time_ns, payload_bytes)`` (encoded already) or ``w.put_object(topic, log_time_ns,
obj)`` (a plain object the channel's ``transform`` encodes in the child), ``w.rotate(path, metadata)``,
``w.close()``.
"""

from __future__ import annotations

import base64
import errno
import fcntl
import json
import marshal
import os
import pickle
import struct
import subprocess
import sys
import time
from dataclasses import dataclass

from ..errors import SpiderbotError

RECORD = struct.Struct("<HIQ")
POLL_S = 0.05          # a sink child reads the pipe this often
PIPE_BYTES = 1 << 20   # asked for (F_SETPIPE_SZ; the unprivileged limit is usually 1 MiB): bursts fit
CONTROL = 0xFFFF
HEADER = struct.Struct("<I")


class WriterError(SpiderbotError):
    """The writer process failed (could not start, died, or reported an error)."""


@dataclass(frozen=True)
class Channel:
    """One MCAP channel. ``transform`` ("package.module:function"), if set, runs in the child on each
    object given to ``put_object`` and returns the message bytes: the encoding work (JSON, rounding)
    leaves the loop's process too, the loop only ``marshal``s plain numbers, lists and dicts."""

    topic: str
    schema_name: str
    schema: bytes
    schema_encoding: str = "jsonschema"
    message_encoding: str = "json"
    transform: str = ""


class WriterProcess:
    def __init__(self, proc: subprocess.Popen, topics: list[str], *, batch_bytes: int, max_delay_s: float,
                 max_buffer_bytes: int):
        self._proc = proc
        self._fd = proc.stdin.fileno()
        self._index = {t: i for i, t in enumerate(topics)}
        self._buf = bytearray()
        self._first_ns = 0
        self._batch = batch_bytes
        self._delay_ns = int(max_delay_s * 1e9)
        self._max = max_buffer_bytes
        self.put_count = 0
        self.dropped = 0
        self.acked = 0          # records the child has handled (a sink acknowledges them)
        self.error: str | None = None  # a sink's write error, as soon as the child reports it
        self.files: list[str] = []     # the files a sink has opened so far
        self.result: dict | None = None
        self._out = b""

    @classmethod
    def open(cls, path: str, channels: list[Channel], *, metadata: dict[str, dict[str, str]] | None = None,
             profile: str = "", library: str = "spiderbot_rt", compression: str = "zstd",
             chunk_size: int = 256 * 1024, cpus: tuple[int, ...] = (), nice: int = 10,
             batch_bytes: int = 16 * 1024, max_delay_s: float = 0.2,
             max_buffer_bytes: int = 8 * 1024 * 1024, sink: bytes = b"") -> "WriterProcess":
        """Start the child and hand it the file's header. ``cpus``: the child's CPU affinity (keep it
        off the loop's core); ``nice``: its niceness; it always runs SCHED_OTHER. ``sink``: a pickled
        ``recorder.McapSink`` setup: the child then runs the recorder's own file logic (channels,
        metadata, attachments, rotation, flushes) on ``tickpack`` blobs given to ``put_blob``."""
        header = {"sink": base64.b64encode(sink).decode(), "path": os.path.abspath(path), "profile": profile, "library": library,
                  "compression": compression, "chunk_size": chunk_size, "metadata": metadata or {},
                  "channels": [{"topic": c.topic, "schema_name": c.schema_name,
                                "schema_encoding": c.schema_encoding, "message_encoding": c.message_encoding,
                                "transform": c.transform,
                                "schema": base64.b64encode(c.schema).decode()} for c in channels]}

        # the child places itself (``placement``), after exec: a preexec_fn is not safe in a process with
        # threads (the daemon has several), fork copies their locks
        try:
            # a sink's errors (a full disk) go to the daemon's own stderr, live (the journal)
            proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.logs.writer_process",
                                     ",".join(str(c) for c in cpus), str(int(nice))],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=None if sink else subprocess.PIPE,
                                    close_fds=True)
        except OSError as e:
            raise WriterError(f"cannot start the MCAP writer process: {e}") from None
        data = json.dumps(header).encode()
        try:
            proc.stdin.write(HEADER.pack(len(data)) + data)
            proc.stdin.flush()
        except OSError as e:
            proc.kill()
            raise WriterError(f"the MCAP writer process did not take its header: {e}") from None
        try:
            fcntl.fcntl(proc.stdin.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
        except OSError:
            pass  # the default 64 kB
        for fd in (proc.stdin.fileno(), proc.stdout.fileno()):  # never block the loop
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_NONBLOCK)
        return cls(proc, [c.topic for c in channels], batch_bytes=batch_bytes, max_delay_s=max_delay_s,
                   max_buffer_bytes=max_buffer_bytes)

    def put(self, topic: str, log_time_ns: int, payload: bytes) -> bool:
        """Queue one message (an already encoded payload). False if it was dropped (writer behind)."""
        return self.put_index(self._index[topic], log_time_ns, payload)

    def put_blob(self, log_time_ns: int, blob: bytes) -> bool:
        """Queue one ``tickpack`` blob for a sink child."""
        return self.put_index(0, log_time_ns, blob)

    def put_index(self, index: int, log_time_ns: int, payload: bytes) -> bool:
        buf = self._buf
        if len(buf) >= self._max:
            self.dropped += 1
            self._flush()
            return False
        if not buf:
            self._first_ns = time.monotonic_ns()
        buf += RECORD.pack(index, len(payload), log_time_ns)
        buf += payload
        self.put_count += 1
        if len(buf) >= self._batch or time.monotonic_ns() - self._first_ns >= self._delay_ns:
            self._flush()
        return True

    def poll(self) -> None:
        """Read the child's acknowledgements (non-blocking): ``acked`` and ``error``."""
        try:
            data = os.read(self._proc.stdout.fileno(), 65536)
        except (BlockingIOError, ValueError, OSError):
            return
        if not data:
            return
        self._out += data
        *lines, self._out = self._out.split(b"\n")
        for line in lines:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            self.acked = msg.get("handled", self.acked)
            self.error = msg.get("error") or self.error
            self.files = msg.get("files") or self.files

    def put_object(self, topic: str, log_time_ns: int, obj) -> bool:
        """Queue a plain object (numbers, strings, lists, tuples, dicts) for the channel's
        ``transform``, which encodes it in the child. ``marshal`` is C-fast and exact for floats."""
        return self.put(topic, log_time_ns, marshal.dumps(obj))

    def flush(self) -> None:
        """Hand over what is buffered now (as much as the pipe takes without blocking)."""
        self._flush()

    def rotate(self, path: str, metadata: dict[str, dict[str, str]] | None = None) -> None:
        """Finish the current file; later records go to ``path`` (same channels, new metadata)."""
        payload = json.dumps({"op": "rotate", "path": os.path.abspath(path), "metadata": metadata or {}}).encode()
        self._buf += RECORD.pack(CONTROL, len(payload), 0) + payload
        self._flush()

    def _flush(self) -> None:
        if not self._buf:
            return
        try:
            n = os.write(self._fd, self._buf)
        except BlockingIOError:
            return  # the pipe is full: keep it buffered, try on the next put
        except OSError as e:
            if e.errno == errno.EPIPE:
                raise WriterError(f"the MCAP writer process died: {self._stderr()}") from None
            raise
        del self._buf[:n]
        if self._buf:
            self._first_ns = time.monotonic_ns()
        self.poll()

    def _stderr(self) -> str:
        try:
            self._proc.wait(timeout=5)
            err = (self._proc.stderr.read().decode(errors="replace").strip().splitlines()
                   if self._proc.stderr else [])  # a sink's stderr is the daemon's own
        except (OSError, subprocess.TimeoutExpired):
            err = []
        return err[-1] if err else f"exit code {self._proc.returncode}"

    def close(self, timeout_s: float = 30.0) -> dict:
        """Send what is left, end the input, wait for the child to finish the file. Returns
        ``{"written", "files", "dropped"}``; raises WriterError if the child failed."""
        if self.result is not None:
            return self.result
        fl = fcntl.fcntl(self._fd, fcntl.F_GETFL)
        try:
            fcntl.fcntl(self._fd, fcntl.F_SETFL, fl & ~os.O_NONBLOCK)
            if self._buf:
                self._proc.stdin.write(bytes(self._buf))
                self._buf.clear()
            self._proc.stdin.close()
        except (OSError, ValueError):
            pass  # a dead child: its exit code and stderr say why
        self._proc.stdin = None  # closed: communicate() must not flush it
        out_fd = self._proc.stdout.fileno()
        fcntl.fcntl(out_fd, fcntl.F_SETFL, fcntl.fcntl(out_fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        try:
            out, err = self._proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, err = self._proc.communicate()
        if self._proc.returncode != 0:
            lines = (err or b"").decode(errors="replace").strip().splitlines()
            raise WriterError(f"the MCAP writer process failed: {lines[-1] if lines else self._proc.returncode}")
        out = self._out + (out or b"")
        self.result = dict(json.loads(out.decode().strip().splitlines()[-1]), dropped=self.dropped)
        return self.result


# -- the child ------------------------------------------------------------------------------------------
def _read_exact(f, n: int) -> bytes | None:
    data = f.read(n)
    if not data:
        return None
    while len(data) < n:  # a raw file returns what the pipe holds
        more = f.read(n - len(data))
        if not more:
            raise EOFError(f"truncated record: {len(data)} of {n} bytes")
        data += more
    return data


def child_main(inp=None, out=None) -> None:
    from mcap.writer import CompressionType, Writer
    import io
    # unbuffered for the header: a sink reads the rest in whole pipe-fulls itself
    inp = inp or io.FileIO(sys.stdin.fileno(), "rb", closefd=False)
    out = out or sys.stdout
    (n,) = HEADER.unpack(_read_exact(inp, HEADER.size))
    header = json.loads(_read_exact(inp, n))
    if header.get("sink"):
        return _sink_main(pickle.loads(base64.b64decode(header["sink"])), inp, out)
    if isinstance(inp, io.FileIO):
        inp = io.BufferedReader(inp, 1 << 16)
    compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                   "none": CompressionType.NONE}[header["compression"]]
    files: list[str] = []
    written = 0

    def start(path: str, metadata: dict):
        fh = open(path, "wb")
        w = Writer(fh, compression=compression, chunk_size=header["chunk_size"])
        w.start(profile=header["profile"], library=header["library"])
        ids = []
        for c in header["channels"]:
            if c.get("transform") and c["topic"] not in transforms:
                import importlib
                module, _, name = c["transform"].partition(":")
                transforms[c["topic"]] = getattr(importlib.import_module(module), name)
            sid = w.register_schema(c["schema_name"], c["schema_encoding"], base64.b64decode(c["schema"]))
            ids.append(w.register_channel(c["topic"], c["message_encoding"], sid))
        for name, data in metadata.items():
            w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
        files.append(path)
        return fh, w, ids

    transforms: dict = {}
    fh, w, ids = start(header["path"], header["metadata"])
    by_index = [transforms.get(c["topic"]) for c in header["channels"]]
    unpack, size = RECORD.unpack, RECORD.size
    try:
        while True:
            head = _read_exact(inp, size)
            if head is None:
                break
            index, length, t = unpack(head)
            payload = _read_exact(inp, length) if length else b""
            if index == CONTROL:
                op = json.loads(payload)
                if op.get("op") == "rotate":
                    w.finish()
                    fh.close()
                    fh, w, ids = start(op["path"], op.get("metadata") or {})
                continue
            fn = by_index[index]
            w.add_message(ids[index], log_time=t, publish_time=t,
                          data=payload if fn is None else fn(marshal.loads(payload)))
            written += 1
    finally:
        w.finish()
        fh.close()
    out.write(json.dumps({"written": written, "files": files}) + "\n")
    out.flush()


def _sink_main(setup: dict, inp, out) -> None:
    """The recorder's file logic (``recorder.McapSink``) on the blobs the daemon hands over. Reads what
    the pipe holds, handles every whole record in it, then acknowledges the count (and a write error,
    once). Ends, finishing the file, at the end of its input: the daemon closed it, or died (a SIGKILL
    of the daemon alone still leaves a finished file). SIGINT/SIGTERM (a Ctrl-C to the terminal's
    process group, systemd's stop to the unit's cgroup) are ignored so the last records get written."""
    import signal
    from . import tickpack
    from .recorder import McapSink
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sink = McapSink(**setup)
    buf = bytearray()
    handled = 0
    reported_error = None
    reported_files = 0
    orphan = False
    unpack, size = RECORD.unpack_from, RECORD.size
    cpu0 = time.process_time_ns()
    # polled, not blocked on: a daemon's write into a pipe that a reader waits on wakes the reader, and
    # on a busy machine that wake-up can preempt the control loop in the middle of its tick
    fd = inp.fileno()
    os.set_blocking(fd, False)
    while True:
        try:
            chunk = os.read(fd, 1 << 20)
        except BlockingIOError:
            time.sleep(POLL_S)
            continue
        if not chunk:
            break
        buf += chunk
        pos, n = 0, len(buf)
        while n - pos >= size:
            _, length, _ = unpack(buf, pos)
            end = pos + size + length
            if end > n:
                break
            sink.handle(tickpack.unpack(bytes(buf[pos + size:end])))
            handled += 1
            pos = end
        if pos:
            del buf[:pos]
            if orphan:
                continue
            msg = {"handled": handled}
            if sink.error and sink.error != reported_error:
                msg["error"] = reported_error = sink.error
            if len(sink.files) != reported_files:
                reported_files = len(sink.files)
                msg["files"] = list(sink.files)
            orphan = orphan or not _say(out, msg)
    sink.close()
    _say(out, {"written": sink.written, "files": sink.files, "error": sink.error, "handled": handled,
               "cpu_ns": time.process_time_ns() - cpu0})


def _say(out, msg: dict) -> bool:
    """One line to the daemon; False once nobody reads (the daemon died: the file is finished anyway)."""
    try:
        out.write(json.dumps(msg) + "\n")
        out.flush()
        return True
    except (BrokenPipeError, ValueError, OSError):
        try:  # nothing more is heard: keep the interpreter's exit from tripping on the same pipe
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return False


def placement(cpus: str, nice: int) -> None:
    """The loop may be SCHED_FIFO and pinned: the writer is neither. Each step on its own: a sandbox
    (the unit's system-call filter) may refuse one."""
    for step in (lambda: os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)),
                 lambda: os.sched_setaffinity(0, {int(c) for c in cpus.split(",")}) if cpus else None,
                 lambda: os.nice(nice) if nice else None):
        try:
            step()
        except (OSError, AttributeError, ValueError):
            pass


if __name__ == "__main__":
    if len(sys.argv) >= 3:
        placement(sys.argv[1], int(sys.argv[2]))
    child_main()
