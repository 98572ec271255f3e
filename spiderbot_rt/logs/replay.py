"""Reading session logs back: info, policy re-runs (regression check for a new export), CSV export,
and recovery of files whose writer was killed before ``finish()``."""

from __future__ import annotations

import csv
import json
import os
from collections import Counter

import numpy as np
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer


def iter_json(path: str, topics=None):
    """(topic, log_time_ns, message dict) in log-time order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(topics=topics):
            yield channel.topic, message.log_time, json.loads(message.data)


def metadata(path: str) -> dict[str, dict]:
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def info(path: str) -> dict:
    counts: Counter = Counter()
    first = last = None
    ticks = overruns = 0
    lateness = []
    states = []
    faults: list[str] = []
    for topic, t, msg in iter_json(path):
        counts[topic] += 1
        first = t if first is None else first
        last = t
        if topic == "/timing":
            ticks += 1
            overruns = msg["overruns"]
            lateness.append(msg["lateness_ms"])
        elif topic == "/state":
            states.append((msg["tick"], msg["from"], msg["to"], msg["reason"]))
            if msg["to"] in ("FAULT", "ESTOP"):
                faults.append(msg["reason"])
    duration = (last - first) / 1e9 if first is not None else 0.0
    return {"file": path, "duration_s": duration, "ticks": ticks,
            "rate_hz": (ticks - 1) / duration if duration > 0 else 0.0, "overruns": overruns,
            "lateness_ms_p50": float(np.percentile(lateness, 50)) if lateness else None,
            "lateness_ms_p99": float(np.percentile(lateness, 99)) if lateness else None,
            "messages": dict(counts), "states": states, "faults": faults}


def policy_divergence(path: str, policy, progress=None) -> dict:
    """Feed every logged observation (while the policy was active) to ``policy``; compare actions."""
    diffs = []
    for i, (_, _, msg) in enumerate(iter_json(path, ["/policy"])):
        if progress and i % 500 == 0:
            progress(i)
        if not msg.get("active"):
            continue
        obs = np.array(msg["observation"], dtype=np.float32)
        if obs.size != policy.contract.obs_dim:
            raise ValueError(f"logged observation has {obs.size} floats, the policy takes "
                             f"{policy.contract.obs_dim}")
        diffs.append(np.abs(policy.act(obs) - np.array(msg["action"], dtype=np.float32)))
    if not diffs:
        return {"steps": 0, "max_abs": {}, "mean_abs": {}}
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
            for k, v in msg.items():
                if k == "timestamp":
                    continue
                if isinstance(v, list):
                    for i, x in enumerate(v):
                        flat[f"{k}[{i}]"] = x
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
    return files


def recover(src: str, dst: str) -> dict:
    """Rebuild an unfinished MCAP (no summary/footer) into a valid indexed file: every message from
    complete chunks is kept; the partial tail is dropped."""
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
        try:
            f.seek(0)
            for m in NonSeekingReader(f).iter_metadata():
                w.add_metadata(m.name, dict(m.metadata))
        except Exception:
            pass
        w.finish()
    return {"messages": recovered, "truncated": truncated, "output": dst}
