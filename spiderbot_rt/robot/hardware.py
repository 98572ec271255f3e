"""The Robot, with a ros2_control-style lifecycle: configure (buses open, servos verified) -> activate
(torque on) -> read()/write() each tick -> deactivate (torque off) -> close.

Joints are addressed by name and in radians above this layer; counts, IDs and buses stay below it. The
two buses are driven at once by the bus driver (``feetech.bus.drive``: one poll over both ports on the
robot, the modelled replies of ``sim://`` ports on their clock in the simulator; the same exchange code
either way), so a tick's I/O costs the slower bus, not the sum.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..feetech.bus import FeetechBus, GroupRead, ReadGroup, SyncWrite, drive
from ..feetech.errors import BusError, FeetechError, ServoTimeout
from ..feetech import identity
from ..feetech.scan import RoundTrip, answers, measure_round_trip, measure_sync_round_trip
from ..feetech.tables import BROADCAST_ID, STS, identify_model
from ..timebase import Clock, RealClock
from .config import Config, JointConfig

POSITION_SPEED = ("present_position", "present_speed")
# The health block per family. One READ/SYNC_READ from torque_enable (40) up to the last of these: STS
# 40..70 (31 bytes, through present_current), SCS 40..63 (24 bytes; the SC15 has no current register).
HEALTH_STS = ("torque_enable", "present_load", "present_voltage", "present_temperature", "present_current")
HEALTH_SCS = ("torque_enable", "present_load", "present_voltage", "present_temperature")
HEALTH = HEALTH_SCS
STS_CURRENT_A = 0.0065  # present_current unit: 6.5 mA (Feetech STS memory table)
log = logging.getLogger("spiderbot.robot")
BOOT_WAIT_S = 1.0  # how long configure() waits for servos still booting after power-up
HEALTH_EVERY = 5  # every 5th tick the STS servos' SYNC_READ carries their whole health block
SYNC_EXCHANGES = ((56, 4), (40, 31))  # present position+speed; torque_enable..present_current (health)


from ..errors import SpiderbotError


class RobotError(SpiderbotError):
    """The robot cannot be brought up (missing servo, wrong model, port missing). Message says which."""


@dataclass
class JointHealth:
    load: float = 0.0          # fraction of max torque, signed
    voltage: float = float("nan")
    temperature: float = float("nan")
    error_bits: int = 0
    current_a: float = float("nan")   # STS present_current; NaN on the SC15 (no such register)
    torque_enable: int = -1           # last read-back of register 40 (-1: never read)
    tick: int = -1                    # Robot.read() count when these values were last refreshed

    def snapshot(self) -> "JointHealth":
        """A copy (what each tick's RobotState carries), about 5x cheaper than ``copy.copy``."""
        new = object.__new__(JointHealth)
        new.__dict__.update(self.__dict__)
        return new


@dataclass
class RobotState:
    t_ns: int
    position: np.ndarray          # rad, config joint order
    velocity: np.ndarray          # rad/s
    counts: np.ndarray            # raw present position
    responded: np.ndarray         # bool per joint: answered this tick
    error_bits: np.ndarray        # status byte per joint (last reply)
    health: dict[str, JointHealth] = field(default_factory=dict)
    io_ns: int = 0
    bus_errors: dict[str, str] = field(default_factory=dict)  # bus name -> why its port failed this tick
    # per joint: torque_enable as last read back from the servo (carried forward between health reads)
    torque_enabled: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    tick: int = 0                 # Robot.read() count


class Robot:
    def __init__(self, config: Config, clock: Clock | None = None):
        self.config = config
        self.clock = clock or RealClock()
        self.joints: list[JointConfig] = list(config.joints.values())
        self.names = [j.name for j in self.joints]
        self.index = {n: i for i, n in enumerate(self.names)}
        self.buses: dict[str, FeetechBus] = {}
        self.active = False
        self._bus_errors: dict[str, str] = {}
        n = len(self.joints)
        self._last_counts = np.array([j.zero for j in self.joints], dtype=float)
        self._position = np.zeros(n)
        self._velocity = np.zeros(n)
        self._health_cursor: dict[str, int] = {}
        self._health_split: dict[str, tuple[list, list]] = {}
        self.health = {name: JointHealth() for name in self.names}
        self._torque_enabled = np.zeros(n, dtype=bool)
        self._index_by_bus = {b: {j.id: self.index[j.name] for j in self.joints if j.bus == b} for b in config.buses}
        self.round_trips: dict[str, RoundTrip] = {}
        self.sync_round_trips: dict[str, RoundTrip] = {}   # the loop's SYNC_READs, per bus
        self._bus_errors: dict[str, str] = {}
        self.identity_warnings: list[str] = []
        self._tick = 0
        self._by_bus = {b: [(self.index[j.name], j) for j in self.joints if j.bus == b] for b in config.buses}
        # JointConfig.to_counts/to_rad for all joints at once (the same float operations, in the same order)
        self._zero = np.array([j.zero for j in self.joints], dtype=float)
        self._dir = np.array([j.direction for j in self.joints], dtype=float)
        self._cpr = np.array([j.counts_per_rad for j in self.joints], dtype=float)
        self._pmax = np.array([j.model.position_max for j in self.joints], dtype=float)

    # -- lifecycle -------------------------------------------------------------------------------
    def configure(self, verify: bool = True, measure_rtt: bool = True) -> None:
        """Open every bus; measure its round-trip time and set the reply allowance from it (p99 plus a
        margin, at least the configured ``reply_allowance_ms``); with ``verify``, check each configured
        servo answers and speaks its model's protocol."""
        for name, bc in self.config.buses.items():
            servos = {j.id: j.model for j in self.joints if j.bus == name}
            try:
                bus = FeetechBus.open(bc.port, bc.baud, servos, name=name, retries=bc.retries,
                                      reply_allowance_s=bc.reply_allowance_ms / 1000.0)
            except BusError as e:
                raise RobotError(f"bus {name}: {e}") from None
            self.buses[name] = bus
            self._wait_for_boot(bus, list(servos))
            if servos and measure_rtt:
                rt = measure_round_trip(bus, list(servos), self.clock, floor_ms=bc.reply_allowance_ms)
                bus.reply_allowance_s = rt.allowance_ms / 1000.0
                self.round_trips[name] = rt
                synced = [sid for sid, m in servos.items() if m.family.supports_sync_read]
                if len(synced) > 1:   # what the loop sends: position+speed, and the widened health read
                    srt = measure_sync_round_trip(bus, synced, self.clock, SYNC_EXCHANGES,
                                                  floor_ms=rt.allowance_ms)
                    bus.sync_reply_allowance_s = srt.allowance_ms / 1000.0
                    self.sync_round_trips[name] = srt
        if verify:
            problems = self.verify()
            if problems:
                raise RobotError("; ".join(problems))

    def return_delay_refusals(self) -> list[str]:
        """STS servos with a non-zero return delay: each adds it to every sync read the loop makes (six
        servos at the factory 500 us: 3 ms), so ``run`` refuses them until ``servo prepare``."""
        out = []
        for j in self.joints:
            if not j.model.family.supports_sync_read:
                continue
            try:
                delay = self.buses[j.bus].read(j.id, "return_delay")
            except FeetechError:
                continue   # verify() reports a servo that does not answer
            if delay:
                out.append(f"{j.name} (bus {j.bus}, ID {j.id}): return delay {delay * 2} us stacks in every "
                           "sync read; run `spiderbot-rt servo prepare` (sets it to 0)")
        return out

    def _wait_for_boot(self, bus: FeetechBus, ids: list[int], boot_s: float = BOOT_WAIT_S) -> None:
        """Servos powered up with the board answer nothing until they have booted (about 0.8 s after a
        REBOOT per Feetech): READ the missing ones until all answer or ``boot_s`` has passed."""
        deadline = self.clock.now_ns() + int(boot_s * 1e9)
        missing = list(ids)
        while missing:
            missing = [sid for sid in missing if not answers(bus, sid)]
            if not missing or self.clock.now_ns() >= deadline:
                return
            self.clock.sleep_ns(50_000_000)

    def verify(self) -> list[str]:
        """Each configured servo answers and speaks its model's protocol. Returns the problems found
        (refusals); a known variant or an unknown model number of the right protocol is a warning
        (``identity_warnings``, logged), since real SCS15 variants report other numbers."""
        problems = []
        self.identity_warnings = []
        for j in self.joints:
            bus = self.buses[j.bus]
            try:
                raw = bus.read_raw(j.id, 3, 2)
            except FeetechError as e:
                problems.append(f"{j.name} (bus {j.bus}, ID {j.id}, {j.model.name}): no answer ({e})")
                continue
            family = j.model.family
            number = int.from_bytes(raw, "big" if family.big_endian else "little")
            model, desc = identify_model(family, number)
            if model is j.model:
                if number != j.model.model_number:
                    self.identity_warnings.append(f"{j.name} (bus {j.bus}, ID {j.id}): {desc}")
                continue
            ident = identity.probe(bus, j.id)[0]   # the bytes decide; SYNC_READ and END cross-check
            seen = ident.family
            if seen is None:
                problems.append(f"{j.name} (bus {j.bus}, ID {j.id}, {j.model.name}): protocol undecided: "
                                f"{ident.disagreement}")
                continue
            if seen is not family:
                other, other_desc = identify_model(seen, int.from_bytes(raw, "big" if seen.big_endian else "little"))
                problems.append(f"{j.name} (bus {j.bus}, ID {j.id}): found a {other.name if other else other_desc}, "
                                f"expected {j.model.name} ({seen.name.upper()} protocol, not "
                                f"{family.name.upper()}; decided by the {ident.decided_by})")
                continue
            self.identity_warnings.append(f"{j.name} (bus {j.bus}, ID {j.id}): {desc}, expected "
                                          f"{j.model.name}: the protocol matches, running it as one")
        for w in self.identity_warnings:
            log.warning("servo identity: %s", w)
        return problems

    def activate(self, torque_limit: float = 1.0, speed_limit_rad_s: float | None = None,
                 retries: int = 3, state: RobotState | None = None) -> None:
        """Torque on, holding the present pose, verified. A servo's goal register still holds its last
        target from an earlier run, so goal := present is written first, read back, and only then torque
        goes on; every servo must then read back torque_enable = 1, or torque goes off again everywhere
        and RobotError names the servos that did not come on. ``state``: a reading taken just now (the
        loop's tick), to save a bus read.

        ``speed_limit_rad_s`` limits the servos' own goal speed (the SC15 has no RAM torque limit: its
        standup is made gentle by speed instead)."""
        if state is None or not state.responded.all():
            state = self.read()
        for _ in range(2):
            if state.responded.all():
                break
            state = self.read()
        missing = [n for n, ok in zip(self.names, state.responded) if not ok]
        if missing:
            raise RobotError(f"cannot enable torque: no position from {', '.join(missing)}")
        for name, bus in self.buses.items():
            goals = {j.id: int(state.counts[i]) for i, j in self._by_bus[name]}
            try:
                bus.sync_write("goal_position", goals)  # no reply: read back
                seen = bus.read_group(["goal_position"]).values
                for sid, goal in goals.items():
                    if seen.get(sid, {}).get("goal_position") != goal:
                        bus.write(sid, "goal_position", goal)  # acknowledged write, retried by the bus
            except FeetechError as e:
                raise RobotError(f"cannot enable torque: bus {name}: {e}") from None
        limits = self.set_torque_limit(torque_limit, verify=True) + self.set_speed_limit(speed_limit_rad_s, verify=True)
        if limits:  # a standup at full torque or speed is not a standup: refuse before torque
            raise RobotError("standup limits not verified: " + "; ".join(limits))
        problems = self._set_torque(True, retries)
        if problems:
            self.deactivate(retries)
            raise RobotError("torque on not verified: " + "; ".join(problems))
        self.active = True

    def set_torque_limit(self, fraction: float, verify: bool = False) -> list[str]:
        """RAM torque limit on the ST3215s (the SC15 has none in RAM; its EEPROM max_torque stays).
        With ``verify``, read back and rewrite what did not take; returns the problems left."""
        value = int(round(max(0.0, min(1.0, fraction)) * 1000))
        return self._write_all("torque_limit", lambda j: value if j.model.family is STS else None, verify)

    def set_speed_limit(self, rad_s: float | None, verify: bool = False) -> list[str]:
        """Goal speed of every servo (counts/s, 0 = the servo's maximum): a gentle standup on both models.
        ``None``: the running speed, each bus's ``goal_speed`` (0 = maximum); a standup limit never raises a
        bus's own lower running speed. STS servos on a bus with an ``acceleration`` get it too. These are RAM
        registers that hold until power-off, so the goal-position writes stay two bytes a servo (the authors'
        deploy script resends speed and acceleration in every frame to the same effect)."""
        def speed(j):
            run = self.config.buses[j.bus].goal_speed
            if not rad_s:
                return run
            limit = max(1, int(round(rad_s * j.counts_per_rad)))
            return min(limit, run) if run else limit
        problems = self._write_all("goal_speed", speed, verify)
        if any(b.acceleration for b in self.config.buses.values()):
            problems += self._write_all("acceleration", lambda j: (self.config.buses[j.bus].acceleration or None)
                                        if j.model.family is STS else None, verify)
        return problems

    def _write_all(self, register: str, value_of, verify: bool) -> list[str]:
        """One SYNC_WRITE per bus of ``value_of(joint)`` (None: skip the joint); with ``verify``, each
        value is read back and rewritten with an acknowledged write where it did not take (a lost frame)."""
        problems = []
        for name, bus in self.buses.items():
            values = {j.id: v for _, j in self._by_bus[name] if (v := value_of(j)) is not None}
            if not values:
                continue
            try:
                bus.sync_write(register, values)
                if not verify:
                    continue
                seen = bus.read_group([register], list(values)).values
                for sid, v in values.items():
                    if seen.get(sid, {}).get(register) != v:
                        bus.write(sid, register, v)
                        if bus.read(sid, register) != v:
                            problems.append(f"bus {name}: ID {sid} {register} reads back other than {v}")
            except FeetechError as e:
                if verify:
                    problems.append(f"bus {name}: {register} not verified ({e})")
        return problems

    def deactivate(self, retries: int = 3) -> list[str]:
        """Torque off on every servo of every bus, verified: a broadcast per bus, then every servo's
        torque_enable is read back; servos still on get the write again (unicast), up to ``retries``
        rounds. Returns the problems left (empty: every servo reads back 0), each naming its bus and
        servo; a bus whose port fails is reported as that bus. Never raises."""
        problems = self._set_torque(False, retries)
        self.active = False
        return problems

    @property
    def reads(self) -> int:
        """How many ``read()`` calls so far (``RobotState.tick`` of the latest)."""
        return self._tick

    def _set_torque(self, on: bool, retries: int) -> list[str]:
        value = 1 if on else 0
        pending: dict[str, dict[int, str]] = {b: {j.id: j.name for _, j in self._by_bus[b]} for b in self.buses}
        problems: dict[str, str] = {}
        for attempt in range(max(1, retries)):
            problems = {}
            for bus_name, bus in self.buses.items():
                todo = pending[bus_name]
                if not todo:
                    continue
                try:
                    if attempt == 0:
                        bus.write_raw(BROADCAST_ID, 40, bytes([value]))  # torque_enable is 40 on both
                    else:
                        for sid in todo:
                            try:
                                bus.write_raw(sid, 40, bytes([value]))  # acknowledged, retried by the bus
                            except ServoTimeout:
                                pass  # the read-back below names it
                    seen = bus.read_group(["torque_enable"], list(todo))
                except (BusError, OSError) as e:
                    problems[bus_name] = f"bus {bus_name}: port failed ({e}); its torque state is unknown"
                    continue
                for sid in list(todo):
                    got = seen.values.get(sid, {}).get("torque_enable")
                    if got is not None:  # a fresh read-back: what read() carries forward from now on
                        i = self._index_by_bus[bus_name][sid]
                        self._torque_enabled[i] = got != 0
                        self.health[self.names[i]].torque_enable = int(got)
                    if got is not None and (got != 0) == on:
                        del todo[sid]
                    elif got is None:
                        problems[f"{bus_name}/{sid}"] = (f"bus {bus_name}: {todo[sid]} (ID {sid}) did not answer "
                                                         f"the torque read-back")
                    else:
                        problems[f"{bus_name}/{sid}"] = (f"bus {bus_name}: {todo[sid]} (ID {sid}) still reads "
                                                         f"torque_enable={got}")
            if not any(pending.values()):
                return []
        return list(problems.values())

    def close(self) -> None:
        for bus in self.buses.values():
            bus.close()
        self.buses.clear()

    # -- per tick ---------------------------------------------------------------------------------
    def read(self, meanwhile=None) -> RobotState:
        """Position and speed of every joint (plus the rotating health read), both buses at once.

        ``meanwhile``: other I/O of the tick (the loop's IMU read), run while the servos answer. Both buses
        are driven together from this thread by ``feetech.bus.drive``, whatever their ports."""
        t0 = self.clock.now_ns()
        n = len(self.joints)
        # per joint in Python lists, made arrays once (a numpy item assignment per value costs more)
        counts_l = self._last_counts.tolist()
        responded_l = [False] * n
        error_l = [0] * n
        speeds_l = [0.0] * n
        self._bus_errors = {}
        names = list(self.buses)
        extras = [self._health_extra(name) for name in names]
        groups = drive(list(self.buses.values()), [ReadGroup(POSITION_SPEED, extra=e) for e in extras],
                       meanwhile, return_bus_errors=True)
        results = []
        for name, extra, group in zip(names, extras, groups):
            members = self._by_bus[name]
            if isinstance(group, BusError):
                self._bus_errors[name] = str(group)
                group = GroupRead(missing=[m.id for _, m in members])
            results.append((group, [(i, group.values[j.id]) for i, j in members
                                    if j.id in extra and j.id in group.values]))
        self._tick += 1
        for bus_name, (group, health) in zip(self.buses, results):
            values, bits = group.values, group.error_bits
            for i, j in self._by_bus[bus_name]:
                vals = values.get(j.id)
                if vals is None:
                    continue
                responded_l[i] = True
                counts_l[i] = vals["present_position"]
                speeds_l[i] = vals["present_speed"]
                error_l[i] = bits.get(j.id, 0)
            for i, vals in health:
                h = self.health[self.names[i]]
                h.load = vals["present_load"] / 1000.0
                h.voltage = vals["present_voltage"] / 10.0
                h.temperature = float(vals["present_temperature"])
                if "present_current" in vals:
                    h.current_a = vals["present_current"] * STS_CURRENT_A
                h.torque_enable = int(vals["torque_enable"])
                h.tick = self._tick
                self._torque_enabled[i] = h.torque_enable != 0
        counts = np.array(counts_l, dtype=float)
        responded = np.array(responded_l, dtype=bool)
        error_bits = np.array(error_l, dtype=np.int64)
        speeds = np.array(speeds_l, dtype=float)
        if True in responded_l:
            # JointConfig.to_rad, every joint at once; present_speed is in counts/s (documented for STS;
            # assumed for the SC15, unverified)
            position = self._dir * (counts - self._zero) / self._cpr
            velocity = self._dir * speeds / self._cpr
            if False in responded_l:
                self._position[responded] = position[responded]
                self._velocity[responded] = velocity[responded]
            else:   # everyone answered (the usual tick): no mask
                self._position[:] = position
                self._velocity[:] = velocity
            health, names = self.health, self.names
            for i in range(n):
                if responded_l[i]:
                    health[names[i]].error_bits = int(error_l[i])
        self._last_counts = counts
        t1 = self.clock.now_ns()
        return RobotState(t1, self._position.copy(), self._velocity.copy(), counts, responded, error_bits,
                          # a snapshot: the Robot updates its own JointHealth objects in place next tick
                          {n: h.snapshot() for n, h in self.health.items()}, io_ns=t1 - t0,
                          bus_errors=self._bus_errors,
                          torque_enabled=self._torque_enabled.copy(), tick=self._tick)

    def _health_extra(self, bus_name: str) -> dict[int, tuple[str, ...]]:
        """The rotating health read that covers every servo of the bus, as registers added to the tick's
        position and speed read: each tick one SCS servo's READ is widened to its health block (no extra
        exchange, only bytes), and every HEALTH_EVERY ticks the STS servos' SYNC_READ is widened to theirs
        (one block, position through current)."""
        k = self._health_cursor.get(bus_name, 0)
        self._health_cursor[bus_name] = k + 1
        split = self._health_split.get(bus_name)
        if split is None:   # the bus's members by family: fixed once the Robot is built
            members = self._by_bus[bus_name]
            split = self._health_split[bus_name] = (
                [m for m in members if not m[1].model.family.supports_sync_read],
                [m for m in members if m[1].model.family.supports_sync_read])
        solo, synced = split
        extra: dict[int, tuple[str, ...]] = {}
        if solo:
            _, j = solo[k % len(solo)]
            extra[j.id] = HEALTH_SCS
        if synced and k % HEALTH_EVERY == 0:
            for _, j in synced:
                extra[j.id] = HEALTH_STS
        return extra

    def counts_for(self, targets_rad: np.ndarray) -> np.ndarray:
        """Goal counts for joint targets (rad), in joint order: what ``write`` puts on the wire
        (JointConfig.to_counts for every joint at once: np.rint rounds half to even as round() does)."""
        t = np.asarray(targets_rad, dtype=float)
        if t.shape != self._zero.shape or not np.isfinite(t).all():   # the per-joint path raises as before
            return np.array([j.to_counts(float(x)) for j, x in zip(self.joints, targets_rad)], dtype=np.int64)
        c = np.rint(self._zero + self._dir * t * self._cpr)
        return np.minimum(np.maximum(c, 0.0), self._pmax).astype(np.int64)

    def write(self, targets_rad: np.ndarray) -> int:
        """Goal positions for every joint: one SYNC_WRITE per bus, in parallel. Returns bytes sent."""
        return self.write_counts(self.counts_for(targets_rad))

    def write_counts(self, counts: np.ndarray) -> int:
        """Goal counts for every joint (joint order): one SYNC_WRITE per bus, both through the driver (a
        write waits for nothing: the port takes the bytes). Returns bytes sent (0 for a failed port)."""
        # Python ints as int() makes them (tolist of an integer array: one C call, not one per joint)
        c = counts.tolist() if isinstance(counts, np.ndarray) and counts.dtype.kind in "iu" else \
            [int(x) for x in counts]
        writes = [SyncWrite("goal_position", {j.id: c[i] for i, j in self._by_bus[b]}) for b in self.buses]
        sent = drive(list(self.buses.values()), writes, return_bus_errors=True)
        return sum(0 if isinstance(n, BusError) else n for n in sent)

    def joints_on(self, bus_name: str) -> list[tuple[int, JointConfig]]:
        """(joint index, joint) of every joint on ``bus_name``, in joint order."""
        return list(self._by_bus[bus_name])

    def bus_stats(self) -> dict[str, dict]:
        out = {}
        for name, bus in self.buses.items():
            out[name] = {
                "bytes_sent": bus.bus_stats.bytes_sent, "bytes_received": bus.bus_stats.bytes_received,
                "garbage_bytes": bus.bus_stats.garbage_bytes, "drives": bus.bus_stats.drives,
                "waits": bus.bus_stats.waits, "drive_ms": bus.bus_stats.drive_ns / 1e6,
                "servos": {sid: s.as_dict() for sid, s in list(bus.stats.items())},
            }
        return out
