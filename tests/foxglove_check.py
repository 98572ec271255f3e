"""Checks written without the project's code, for the live and MCAP tests:

* ``validate(instance, schema)``: the subset of JSON Schema the channels use (type, properties,
  required, items, additionalProperties, minimum, maximum). jsonschema is not a dependency.
* ``check_foxglove(name, message)``: a JSON message against Foxglove's published definition of
  ``name``, taken from foxglove-sdk's own schema (a protobuf FileDescriptorSet): every key is a field of
  the message, with the field's type; Timestamp/Duration in Foxglove's JSON form ``{sec, nsec}``.
* ``WsClient``: a client of the Foxglove WebSocket protocol v1 written from its spec
  (https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md): subprotocol foxglove.websocket.v1
  (foxglove-sdk 0.30's server selects only its newer name for it, foxglove.sdk.v1; both are offered),
  JSON ``serverInfo``/``advertise`` from the server, ``subscribe`` from the client, binary
  ``Message Data`` frames (opcode 0x01, uint32 subscription id, uint64 log time, payload; little-endian).
"""

from __future__ import annotations

import json
import struct

_JSON_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def validate(v, schema: dict, path: str = "$") -> None:
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        assert any(_JSON_TYPES[t](v) for t in types), f"{path}: {v!r} is not {types}"
    if isinstance(v, dict):
        for key in schema.get("required", []):
            assert key in v, f"{path}: missing {key!r}"
        props = schema.get("properties", {})
        for key, item in v.items():
            if key in props:
                validate(item, props[key], f"{path}.{key}")
            elif isinstance(schema.get("additionalProperties"), dict):
                validate(item, schema["additionalProperties"], f"{path}.{key}")
    if isinstance(v, list) and "items" in schema:
        for i, item in enumerate(v):
            validate(item, schema["items"], f"{path}[{i}]")
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if "minimum" in schema:
            assert v >= schema["minimum"], f"{path}: {v} < {schema['minimum']}"
        if "maximum" in schema:
            assert v <= schema["maximum"], f"{path}: {v} > {schema['maximum']}"


# -- Foxglove's published definitions (from the SDK's protobuf descriptors) --------------------------------
_DESCRIPTORS: dict = {}


def _message_types(name: str) -> dict:
    """{full type name: DescriptorProto} of the files that define foxglove.<name>."""
    if name not in _DESCRIPTORS:
        import warnings
        from google.protobuf import descriptor_pb2
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import foxglove.schemas as fs
        data = getattr(fs, name.split(".", 1)[1]).get_schema().data
        types = {}
        for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
            for m in f.message_type:
                types[f".{f.package}.{m.name}"] = m
        _DESCRIPTORS[name] = types
    return _DESCRIPTORS[name]


def check_foxglove(name: str, msg: dict) -> None:
    types = _message_types(name)
    _check(msg, types[f".{name}"], types, name)


def _check(v, desc, types, path) -> None:
    from google.protobuf.descriptor_pb2 import FieldDescriptorProto as F
    assert isinstance(v, dict), f"{path}: not an object"
    fields = {f.name: f for f in desc.field}
    unknown = set(v) - set(fields)
    assert not unknown, f"{path}: {sorted(unknown)} are not fields of {desc.name}"
    for f in desc.field:
        if f.name not in v:
            # proto3 scalars and messages may be absent (default); a wrong name was caught above
            continue
        val = v[f.name]
        vals = val if f.label == F.LABEL_REPEATED else [val]
        if f.label == F.LABEL_REPEATED:
            assert isinstance(val, list), f"{path}.{f.name}: repeated field is not an array"
        for x in vals:
            p = f"{path}.{f.name}"
            if f.type == F.TYPE_MESSAGE:
                if f.type_name in (".google.protobuf.Timestamp", ".google.protobuf.Duration"):
                    assert isinstance(x, dict) and set(x) == {"sec", "nsec"}, f"{p}: time is {{sec, nsec}}"
                    assert all(isinstance(x[k], int) for k in x) and 0 <= x["nsec"] < 1_000_000_000, p
                else:
                    _check(x, types[f.type_name], types, p)
            elif f.type in (F.TYPE_DOUBLE, F.TYPE_FLOAT):
                assert isinstance(x, (int, float)) and not isinstance(x, bool), f"{p}: {x!r} is not a number"
            elif f.type in (F.TYPE_FIXED32, F.TYPE_UINT32, F.TYPE_INT32, F.TYPE_INT64, F.TYPE_UINT64,
                            F.TYPE_ENUM):
                assert isinstance(x, int) and not isinstance(x, bool), f"{p}: {x!r} is not an integer"
            elif f.type == F.TYPE_STRING or f.type == F.TYPE_BYTES:
                assert isinstance(x, str), f"{p}: {x!r} is not a string"
            elif f.type == F.TYPE_BOOL:
                assert isinstance(x, bool), f"{p}: {x!r} is not a boolean"


# -- a Foxglove WebSocket client from the protocol spec ----------------------------------------------------
# the ws-protocol spec's name, and the name foxglove-sdk >= 0.2x servers select for the same framing
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
OP_MESSAGE_DATA = 0x01


class WsClient:
    def __init__(self, url: str):
        self.url = url
        self.server_info = None
        self.channels: dict[int, dict] = {}     # channel id -> advertised channel
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id

    async def __aenter__(self):
        import websockets
        self.ws = await websockets.connect(self.url, subprotocols=SUBPROTOCOLS, max_size=None)
        assert self.ws.subprotocol in SUBPROTOCOLS
        return self

    async def __aexit__(self, *exc):
        await self.ws.close()

    def _control(self, msg: dict) -> None:
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["id"]] = ch
        elif msg["op"] == "unadvertise":
            for cid in msg["channelIds"]:
                self.channels.pop(cid, None)

    # a deadline against a hang, not a latency figure: under load (two CPU hogs on 2 cores) the live
    # process can take over 10 s to start and advertise; `bench live` measures what the view costs
    async def wait_for_channels(self, topics, timeout: float = 60.0) -> None:
        import asyncio
        async def until():
            while not set(topics) <= {c["topic"] for c in self.channels.values()}:
                frame = await self.ws.recv()
                if isinstance(frame, str):
                    self._control(json.loads(frame))
        await asyncio.wait_for(until(), timeout)

    async def subscribe(self, topics) -> None:
        subs = []
        for cid, ch in self.channels.items():
            if ch["topic"] in topics:
                sid = len(self.subscriptions) + 1
                self.subscriptions[sid] = cid
                subs.append({"id": sid, "channelId": cid})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def messages_until(self, done, timeout: float):
        """(channel, log_time_ns, payload bytes) until ``done(messages so far)`` or ``timeout`` s: waits
        for what the test needs instead of a fixed time that a loaded machine may not meet."""
        import asyncio
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        out = []
        while not done(out) and (left := end - loop.time()) > 0:
            out += await self.messages(min(left, 0.2))
        return out

    async def messages(self, seconds: float):
        """(channel, log_time_ns, payload bytes) for ``seconds``."""
        import asyncio
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        out = []
        while (left := end - loop.time()) > 0:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), left)
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                self._control(json.loads(frame))
                continue
            if frame[0] == OP_MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                out.append((self.channels[self.subscriptions[sid]], log_time, frame[13:]))
        return out
