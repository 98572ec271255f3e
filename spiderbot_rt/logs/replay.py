"""Reading session logs back: info (like ``ros2 bag info``), policy re-runs (regression check for a new
export), CSV export, and recovery of files whose writer was killed before ``finish()``.

Readers accept both message layouts the recorder has written: ``/joint_states`` as parallel lists
(``name``/``position``/``velocity``/``load``) and as ``foxglove.JointStates`` (``joints: [{name,
position, velocity, effort}]``). Every problem with the file itself is a ``LogError``: one line, and for
an unfinished log the way out (``spiderbot-rt log recover``)."""

from __future__ import annotations

import csv
import datetime
import json
import os
from collections import Counter

import numpy as np

from ..display import num

from ..errors import InputError
from .faults import event as fault_event
from .faults import is_latching, safety_config
from .provenance import POLICY_ATTACHMENT, PROVENANCE

MCAP_MAGIC = b"\x89MCAP0\r\n"


class LogError(InputError):
    """A session log that cannot be read as asked (not an MCAP file, unfinished, no such topic)."""


def _check_mcap(path: str) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - len(MCAP_MAGIC)))
            tail = f.read()
    except OSError as e:
        raise LogError(f"{path}: {e.strerror or e}") from None
    if head != MCAP_MAGIC:
        raise LogError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    if tail != MCAP_MAGIC:
        raise LogError(f"{path}: unfinished log (the writer was killed before closing it): "
                       f"run 'spiderbot-rt log recover {path}' and use the .recovered.mcap file")


def _reader(f, path):
    from mcap.reader import make_reader
    try:
        return make_reader(f)
    except Exception as e:  # the mcap library raises its own exception types for damaged files
        raise LogError(f"{path}: damaged MCAP ({type(e).__name__}: {e}); try 'spiderbot-rt log recover "
                       f"{path}'") from None


def _decode(channel, data: bytes, path: str) -> dict:
    if channel.message_encoding != "json":
        raise LogError(f"{path}: {channel.topic} is {channel.message_encoding}-encoded; this reader "
                       "reads the recorder's JSON channels")
    return json.loads(data)


def iter_messages(path: str, topics=None):
    """(topic, log_time_ns, message dict, schema name) in log-time order."""
    _check_mcap(path)
    with open(path, "rb") as f:
        reader = _reader(f, path)
        try:
            for schema, channel, message in reader.iter_messages(topics=topics):
                yield channel.topic, message.log_time, _decode(channel, message.data, path), \
                    schema.name if schema else ""
        except LogError:
            raise
        except Exception as e:
            raise LogError(f"{path}: damaged MCAP ({type(e).__name__}); try 'spiderbot-rt log recover "
                           f"{path}'") from None


def iter_json(path: str, topics=None):
    """(topic, log_time_ns, message dict) in log-time order."""
    for topic, t, msg, _ in iter_messages(path, topics):
        yield topic, t, msg


def joint_states(msg: dict) -> tuple[list[str], list, list, list]:
    """(names, positions, velocities, efforts/loads) from either /joint_states layout."""
    if "joints" in msg:
        js = msg["joints"]
        return ([j.get("name") for j in js], [j.get("position") for j in js], [j.get("velocity") for j in js],
                [j.get("effort") for j in js])
    n = len(msg.get("name", []))
    return (msg.get("name", []), msg.get("position", []), msg.get("velocity", [None] * n),
            msg.get("load", msg.get("effort", [None] * n)))


def metadata(path: str) -> dict[str, dict]:
    _check_mcap(path)
    with open(path, "rb") as f:
        try:
            return {m.name: dict(m.metadata) for m in _reader(f, path).iter_metadata()}
        except LogError:
            raise
        except Exception as e:
            raise LogError(f"{path}: damaged MCAP ({type(e).__name__})") from None


def attachment(path: str, name: str = POLICY_ATTACHMENT) -> bytes | None:
    _check_mcap(path)
    with open(path, "rb") as f:
        try:
            for a in _reader(f, path).iter_attachments():
                if a.name == name:
                    return bytes(a.data)
        except Exception as e:
            raise LogError(f"{path}: damaged MCAP ({type(e).__name__})") from None
    return None


def _iso(t_ns: int) -> str:
    return datetime.datetime.fromtimestamp(t_ns / 1e9, datetime.timezone.utc).isoformat(timespec="milliseconds")


def info(path: str) -> dict:
    """Start, end, duration, size, per-topic count/rate/schema; ticks, achieved rate and lateness from
    the tick timestamps (/timing), overruns, time in each state and the state timeline, faults once."""
    counts: Counter = Counter()
    schemas: dict[str, str] = {}
    span: dict[str, list[int]] = {}
    tick_t: dict[int, int] = {}
    first_actual = last_actual = None
    ticks = overruns = 0
    lateness = []
    state_ticks: Counter = Counter()
    transitions = []
    faults: list[str] = []
    latching: list[dict] = []   # the /state records that latched a cause (logs.faults)
    for topic, t, msg, schema in iter_messages(path):
        counts[topic] += 1
        schemas.setdefault(topic, schema)
        s = span.setdefault(topic, [t, t])
        s[1] = t
        if topic == "/timing":
            ticks += 1
            actual = int(msg.get("actual_ns", t))
            first_actual = actual if first_actual is None else first_actual
            last_actual = actual
            tick_t[int(msg.get("tick", ticks - 1))] = actual
            overruns = int(msg.get("overruns", overruns))
            if msg.get("lateness_ms") is not None:
                lateness.append(float(msg["lateness_ms"]))
            if msg.get("state"):
                state_ticks[msg["state"]] += 1
        elif topic == "/state":
            transitions.append((int(msg["tick"]), msg["from"], msg["to"], msg.get("reason", "")))
            if msg["to"] in ("FAULT", "ESTOP") and msg.get("reason") and msg["reason"] not in faults:
                faults.append(msg["reason"])
            if is_latching(msg):
                latching.append(msg)
    if not counts:
        raise LogError(f"{path}: no messages")
    start = min(s[0] for s in span.values())
    end = max(s[1] for s in span.values())
    tick_span_s = (last_actual - first_actual) / 1e9 if ticks > 1 else 0.0
    rate = (ticks - 1) / tick_span_s if tick_span_s > 0 else 0.0
    period_s = 1.0 / rate if rate else 0.0
    timeline = []
    for tick, a, b, why in transitions:
        t = tick_t.get(tick)
        timeline.append({"tick": tick, "t_s": round((t - first_actual) / 1e9, 3) if t is not None and
                         first_actual is not None else None, "from": a, "to": b, "reason": why})
    topics = {}
    for topic in sorted(counts):
        lo, hi = span[topic]
        n = counts[topic]
        topics[topic] = {"count": n, "rate_hz": round((n - 1) / ((hi - lo) / 1e9), 2) if n > 1 and hi > lo else 0.0,
                         "schema": schemas.get(topic, "")}
    meta = metadata(path)
    prov = meta.get(PROVENANCE, {})
    safety = safety_config(meta)

    def t_of(tick):
        t = tick_t.get(tick)
        return round((t - first_actual) / 1e9, 3) if t is not None and first_actual is not None else None
    fault_events = [fault_event(m, t_of(int(m["tick"])), safety).as_dict() for m in latching]

    def pct(q):
        return round(float(np.percentile(lateness, q)), 3) if lateness else None
    return {"file": path, "size_bytes": os.path.getsize(path), "start": _iso(start), "end": _iso(end),
            "duration_s": round((end - start) / 1e9, 3), "ticks": ticks, "tick_span_s": round(tick_span_s, 3),
            "rate_hz": round(rate, 2), "overruns": overruns,
            "lateness_ms_p50": pct(50), "lateness_ms_p99": pct(99),
            "lateness_ms_max": round(max(lateness), 3) if lateness else None,
            "state_seconds": {k: round(v * period_s, 2) for k, v in state_ticks.items()},
            "states": timeline, "faults": faults, "fault_events": fault_events, "topics": topics,
            "messages": dict(counts), "software_version": prov.get("software_version"),
            "policy_sha256": prov.get("policy_sha256"), "simulated": prov.get("simulated"),
            "policy_file": meta.get("session", {}).get("policy_file") or prov.get("policy_file"),
            "policy_embedded": attachment(path) is not None}


def format_info(r: dict) -> str:
    """The ``replay info`` text: ros2-bag-info-like header, topics table, state timeline."""
    lines = [f"Files:        {r['file']}",
             f"Size:         {r['size_bytes'] / 1e6:.2f} MB",
             f"Start:        {r['start']}",
             f"End:          {r['end']}",
             f"Duration:     {r['duration_s']:.3f} s",
             f"Ticks:        {r['ticks']} over {r['tick_span_s']:.3f} s = {r['rate_hz']:.2f} Hz achieved, "
             f"{r['overruns']} overruns",
             f"Lateness:     p50 {num(r['lateness_ms_p50'])} ms, p99 {num(r['lateness_ms_p99'])} ms, "
             f"max {num(r['lateness_ms_max'])} ms",
             f"Software:     spiderbot_rt {r['software_version'] or '-'}, "
             f"{'simulated' if r['simulated'] == 'true' else 'real' if r['simulated'] == 'false' else '-'} robot",
             f"Policy:       {r['policy_file'] or '-'} sha256 {(r['policy_sha256'] or '-')[:16]}"
             f"{' (embedded)' if r['policy_embedded'] else ' (not embedded)'}",
             "Time in state: " + ", ".join(f"{k} {v:.2f} s" for k, v in r["state_seconds"].items()),
             "Topics:"]
    w = max(len(t) for t in r["topics"])
    for t, d in r["topics"].items():
        lines.append(f"  {t:{w}s}  {d['count']:7d} msgs  {d['rate_hz']:7.2f} Hz  {d['schema']}")
    lines.append("State timeline:")
    for s in r["states"]:
        lines.append(f"  {num(s['t_s'], '8.3f')} s  tick {s['tick']:6d}  {s['from']} -> {s['to']} ({s['reason']})")
    lines += format_faults(r.get("fault_events", []))
    return "\n".join(lines)


def format_faults(events: list[dict]) -> list[str]:
    """``Faults:`` and one row per latched cause: time, tick, state, joint (or bus), value, threshold; the
    daemon's sentence under it."""
    if not events:
        return ["Faults:       none"]
    rows = [("time", "tick", "latched", "kind", "joint", "value", "threshold")]
    for e in events:
        rows.append((f"{num(e['t_s'], '.3f')} s", str(e["tick"]), e["state"], e["kind"],
                     e["joint"] or (f"bus {e['bus']}" if e.get("bus") else "-"), e["value"] or "-",
                     e["threshold"] or "-"))
    w = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    out = [f"Faults:       {len(events)}"]
    for k, row in enumerate(rows):
        out.append("  " + "  ".join(c.rjust(w[i]) if i < 2 else c.ljust(w[i]) for i, c in enumerate(row)).rstrip())
        if k:
            out.append(f"      cause: {events[k - 1]['reason']}")
    return out


def policy_divergence(path: str, policy, progress=None) -> dict:
    """Feed every logged observation (while the policy was active) to ``policy``; compare actions."""
    diffs = []
    for i, (_, _, msg) in enumerate(iter_json(path, ["/policy"])):
        if progress and i % 500 == 0:
            progress(i)
        if not msg.get("active") or msg.get("observation") is None or msg.get("action") is None:
            continue
        obs = np.array(msg["observation"], dtype=np.float32)
        if obs.size != policy.contract.obs_dim:
            raise LogError(f"{path}: logged observation has {obs.size} floats, the policy takes "
                           f"{policy.contract.obs_dim}: not the same contract")
        diffs.append(np.abs(policy.act(obs) - np.array(msg["action"], dtype=np.float32)))
    if not diffs:
        return {"steps": 0, "max_abs": {}, "mean_abs": {}, "overall_max": 0.0}
    d = np.array(diffs)
    names = policy.contract.action_joint_names
    return {"steps": len(diffs), "max_abs": dict(zip(names, d.max(axis=0).tolist())),
            "mean_abs": dict(zip(names, d.mean(axis=0).tolist())), "overall_max": float(d.max())}


def export_csv(path: str, out_dir: str, topics=None) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    writers, files, handles = {}, [], []
    try:
        for topic, t, msg in iter_json(path, topics):
            flat = {"log_time_ns": t}
            if topic == "/joint_states" and "joints" in msg:  # foxglove.JointStates -> columns
                names, pos, vel, eff = joint_states(msg)
                msg = {"name": names, "position": pos, "velocity": vel, "effort": eff}
            for k, v in msg.items():
                if k == "timestamp":
                    continue
                if isinstance(v, list):
                    for i, x in enumerate(v):
                        flat[f"{k}[{i}]"] = json.dumps(x) if isinstance(x, (dict, list)) else x
                elif isinstance(v, dict):
                    flat[k] = json.dumps(v)
                else:
                    flat[k] = v
            if topic not in writers:
                fn = os.path.join(out_dir, topic.strip("/").replace("/", "_") + ".csv")
                fh = open(fn, "w", newline="")
                handles.append(fh)
                writers[topic] = csv.DictWriter(fh, fieldnames=list(flat), extrasaction="ignore")
                writers[topic].writeheader()
                files.append(fn)
            writers[topic].writerow(flat)
    finally:
        for fh in handles:
            fh.close()
    if topics and not files:
        raise LogError(f"{path}: no messages on {', '.join(topics)}")
    return files


def recover(src: str, dst: str) -> dict:
    """Rebuild an unfinished MCAP (no summary/footer) into a valid indexed file: every message from
    complete chunks is kept; the partial tail is dropped. Refuses files that are not MCAP at all."""
    from mcap.reader import NonSeekingReader
    from mcap.writer import CompressionType, Writer
    with open(src, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogError(f"{src}: not an MCAP file (no MCAP magic at the start): nothing to recover")
    if os.path.abspath(src) == os.path.abspath(dst):
        raise LogError(f"{dst}: the output must not be the input")
    recovered = 0
    truncated = False
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="spiderbot_rt recover")
        schema_map, channel_map = {}, {}
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is not None and schema.id not in schema_map:
                    schema_map[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in channel_map:
                    channel_map[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding, schema_map.get(channel.schema_id, 0),
                        dict(channel.metadata))
                w.add_message(channel_map[channel.id], message.log_time, message.data, message.publish_time,
                              message.sequence)
                recovered += 1
        except Exception:  # the reader stops at the torn tail: EndOfFile or a malformed last record
            truncated = True
        for kind in ("metadata", "attachments"):  # what the torn file holds before its tail
            f.seek(0)
            try:
                for m in getattr(NonSeekingReader(f), f"iter_{kind}")():
                    if kind == "metadata":
                        w.add_metadata(m.name, dict(m.metadata))
                    else:
                        w.add_attachment(create_time=m.create_time, log_time=m.log_time, name=m.name,
                                         media_type=m.media_type, data=bytes(m.data))
            except Exception:
                pass
        w.finish()
    return {"messages": recovered, "truncated": truncated, "output": dst}
