"""The MCAP writer process: what goes in comes out, read back by the mcap package's own reader, byte for
byte the messages an in-process Writer writes; rotation; a dead child is an error, not a hang."""

import json
import os

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from spiderbot_rt.logs.schemas import SCHEMAS
from spiderbot_rt.logs.writer_process import Channel, WriterError, WriterProcess


def _channels():
    return [Channel(topic, schema["title"], json.dumps(schema).encode()) for topic, schema in SCHEMAS.items()]


def _messages(n):
    topics = list(SCHEMAS)
    return [(topics[i % len(topics)], 1_000_000_000 + i * 20_000_000,
             json.dumps({"i": i, "q": [i * 0.001] * 12}).encode()) for i in range(n)]


def _read(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(ch.topic, m.log_time, m.publish_time, m.data, sc.name, sc.encoding, sc.data, ch.message_encoding)
                for sc, ch, m in r.iter_messages(log_time_order=False)]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return msgs, summary, meta


def test_messages_channels_and_metadata_read_back_as_an_in_process_writer_writes_them(tmp_path):
    msgs = _messages(2000)
    meta = {"session": {"joint_names": "a,b", "n": "12"}}
    w = WriterProcess.open(str(tmp_path / "child.mcap"), _channels(), metadata=meta, batch_bytes=4096)
    for topic, t, data in msgs:
        assert w.put(topic, t, data)
    result = w.close()
    assert result["written"] == 2000 and result["dropped"] == 0
    # the reference: the same messages through an in-process Writer
    with open(tmp_path / "ref.mcap", "wb") as fh:
        ref = Writer(fh, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        ref.start(profile="", library="spiderbot_rt")
        ids = {}
        for c in _channels():
            sid = ref.register_schema(c.schema_name, "jsonschema", c.schema)
            ids[c.topic] = ref.register_channel(c.topic, "json", sid)
        ref.add_metadata("session", meta["session"])
        for topic, t, data in msgs:
            ref.add_message(ids[topic], log_time=t, publish_time=t, data=data)
        ref.finish()
    got, summary, got_meta = _read(tmp_path / "child.mcap")
    want, ref_summary, _ = _read(tmp_path / "ref.mcap")
    assert got == want
    assert {c.topic for c in summary.channels.values()} == set(SCHEMAS)
    assert summary.statistics.message_count == ref_summary.statistics.message_count == 2000
    assert got_meta == meta


def test_rotation_starts_a_new_file_with_the_same_channels(tmp_path):
    w = WriterProcess.open(str(tmp_path / "a.mcap"), _channels())
    msgs = _messages(30)
    for topic, t, data in msgs[:10]:
        w.put(topic, t, data)
    w.rotate(str(tmp_path / "b.mcap"), {"session": {"part": "2"}})
    for topic, t, data in msgs[10:]:
        w.put(topic, t, data)
    result = w.close()
    assert [os.path.basename(f) for f in result["files"]] == ["a.mcap", "b.mcap"]
    a, _, _ = _read(tmp_path / "a.mcap")
    b, summary, meta = _read(tmp_path / "b.mcap")
    assert [m[3] for m in a] == [d for _, _, d in msgs[:10]]
    assert [m[3] for m in b] == [d for _, _, d in msgs[10:]]
    assert {c.topic for c in summary.channels.values()} == set(SCHEMAS) and meta == {"session": {"part": "2"}}


def test_a_child_that_cannot_write_is_a_clear_error(tmp_path):
    w = WriterProcess.open(str(tmp_path / "missing-dir" / "x.mcap"), _channels())
    with pytest.raises(WriterError, match="writer process"):
        for topic, t, data in _messages(5000):
            w.put(topic, t, data)
        w.close()


def compact_json(obj) -> bytes:  # a transform for the test: runs in the child
    return json.dumps({"q": [round(x, 4) for x in obj[0]], "state": obj[1]}, separators=(",", ":")).encode()


def test_objects_are_encoded_by_the_channels_transform_in_the_child(tmp_path, monkeypatch):
    here = os.path.dirname(os.path.abspath(__file__))  # the child imports the transform from this file
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p))
    ch = [Channel("/tick", "Tick", b"{}", transform="test_writer_process:compact_json")]
    w = WriterProcess.open(str(tmp_path / "t.mcap"), ch)
    objs = [([i * 0.123456789, -1.0 / (i + 1)], "RUNNING") for i in range(100)]
    for i, o in enumerate(objs):
        assert w.put_object("/tick", i, o)
    assert w.close()["written"] == 100
    got, _, _ = _read(tmp_path / "t.mcap")
    assert [m[3] for m in got] == [compact_json(o) for o in objs]
