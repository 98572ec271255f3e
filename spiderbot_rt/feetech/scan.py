"""Finding servos on a bus: every baud in Feetech's table, broadcast PING where the family answers it
(STS) and an ID sweep otherwise (SCS has no broadcast PING). Each servo found is identified from its own
registers (model number, END byte = byte order, firmware) and read for position, voltage, temperature
and error bits. Two servos on one ID garble each other's replies: that is flagged as a duplicate."""

from __future__ import annotations

from dataclasses import dataclass, field

from . import protocol
from .bus import FeetechBus
from .errors import FeetechError
from .tables import BAUD_CODES, MAX_ID, MODELS_BY_NUMBER, Model, decode_error_bits


@dataclass
class Found:
    id: int
    baud: int
    model_number: int | None = None
    model: str = "unknown"
    firmware: str = ""
    byte_order: str = ""
    position: int | None = None
    voltage: float | None = None
    temperature: int | None = None
    error_bits: int = 0
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["errors"] = decode_error_bits(self.error_bits)
        return d


def _probe(bus: FeetechBus, sid: int) -> str:
    """'ok', 'none' or 'garbled' (a reply that failed its checksum: a collision, usually)."""
    garbage = bus.bus_stats.garbage_bytes
    frames, corrupt = bus._exchange(protocol.ping(sid), {sid: 0})
    if sid in frames:
        return "ok"
    return "garbled" if corrupt or bus.bus_stats.garbage_bytes > garbage else "none"


def identify(bus: FeetechBus, sid: int, baud: int) -> Found:
    f = Found(sid, baud)
    try:
        end = bus.read_raw(sid, 2, 1)[0]
        raw = bus.read_raw(sid, 3, 2)
        major, minor = bus.read_raw(sid, 0, 2)
    except FeetechError:
        f.problems.append("garbled replies: two servos share this ID (duplicate)")
        return f
    big = end == 1
    f.byte_order = "big-endian (SCS)" if big else "little-endian (STS)"
    f.model_number = int.from_bytes(raw, "big" if big else "little")
    model: Model | None = MODELS_BY_NUMBER.get(f.model_number)
    f.model = model.name if model else "unknown"
    f.firmware = f"{major}.{minor}"
    if model is not None:
        bus.servos[sid] = model
        try:
            g = bus.read_group(["present_position", "present_speed", "present_load", "present_voltage",
                                "present_temperature"], [sid])
            if sid not in g.values:
                raise FeetechError("no reply")
            v = g.values[sid]
            f.position, f.voltage, f.temperature = v["present_position"], v["present_voltage"] / 10, \
                v["present_temperature"]
            f.error_bits = g.error_bits[sid]
            # a second read must agree with the first: colliding servos rarely answer identically twice
            again = bus.read(sid, "present_position")
            if abs(again - f.position) > 20:
                f.problems.append("position jumps between reads: duplicate ID?")
        except FeetechError:
            f.problems.append("garbled replies: two servos share this ID (duplicate)")
    return f


def scan(bus: FeetechBus, bauds: list[int] | None = None, ids: range | None = None, progress=None) -> list[Found]:
    """Everything that answers, at each baud. ``progress(done, total, baud)`` is called as it goes."""
    bauds = bauds or list(BAUD_CODES.values())
    ids = ids if ids is not None else range(0, MAX_ID + 1)
    saved_retries = bus.retries
    bus.retries = 1
    found: list[Found] = []
    total = len(bauds) * len(ids)
    done = 0
    try:
        for baud in bauds:
            bus.set_baud(baud)
            hits: dict[int, str] = {}
            for sid in bus.broadcast_ping():
                if sid in ids:  # broadcast replies honour the asked range too
                    hits[sid] = "ok"
            for sid in ids:
                if sid not in hits:
                    state = _probe(bus, sid)
                    if state != "none":
                        hits[sid] = state
                done += 1
                if progress:
                    progress(done, total, baud)
            for sid, state in sorted(hits.items()):
                f = identify(bus, sid, baud)
                if state == "garbled" and not f.problems:
                    f.problems.append("garbled PING reply: duplicate ID?")
                found.append(f)
    finally:
        bus.retries = saved_retries
    return found


def check_against_config(found: list[Found], config, bus_name: str) -> None:
    """Annotate servos whose model disagrees with the config (the same ID on that bus)."""
    joints = {j.id: j for j in config.joints_on(bus_name)}
    for f in found:
        j = joints.get(f.id)
        if j and f.model != "unknown" and f.model != j.model.name:
            f.problems.append(f"config says {j.name} is a {j.model.name}")
        if j and f.baud != config.buses[bus_name].baud:
            f.problems.append(f"at {f.baud} baud, the bus is configured for {config.buses[bus_name].baud}")
