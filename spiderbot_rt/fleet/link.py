"""The robot's side of the fleet: a ``TickObserver`` that publishes status, decimated tick records and
state transitions over zenoh, declares a liveliness token, and hands received commands to the gate.

Nothing here runs on the loop's thread except ``on_tick``, which stores a reference (and, on a state
change, appends to a bounded deque). Publishing runs in the ``fleet`` thread. Commands arrive on zenoh's
threads and go, after the checks that cost no cryptography (``gate.TeleopGate.precheck``), straight into
the teleop gate's door for their zenoh key: nothing waits for an answer. The answers (the gate's NACK,
the server's status, and a second status once the loop has taken an e-stop or reset) come back by tag
and are published as acks as they come; a command with no answer yet is acked ``pending`` after
``PENDING_S`` and ``no_reply`` after ``NO_REPLY_S``. Drops and refusals are counted per key. When the
link is lost no command arrives, so the last one goes stale and the loop stands (the teleop deadman),
like any other command source.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time

from . import FLEET_CMD, FleetError, key

log = logging.getLogger("spiderbot.fleet")


def _num(v, nd=3):
    return round(float(v), nd) if v is not None and math.isfinite(float(v)) else None


def _arr(a, nd=4):
    return None if a is None else [round(float(x), nd) for x in a]


def _command_json(c) -> dict | None:
    if c is None:
        return None
    return {"source": c.source, "fresh": c.fresh, "mode": c.mode, "vx": _num(c.vx), "vy": _num(c.vy),
            "wz": _num(c.wz), "estop": c.estop, "seq": c.sequence}


PENDING_S = 0.25     # no answer yet: one ack that says so
NO_REPLY_S = 2.0     # still none: the last ack for it (unauthenticated ones never get an answer)
ACK_BURST = 10       # acks that are not answers (drops, pending, no_reply): per key, 10 a second at most
ACK_RATE_HZ = 10.0
MAX_PENDING = 1024


class _KeyCounters:
    __slots__ = ("received", "forwarded", "accepted", "rejected", "dropped", "acks_suppressed", "tokens", "t")

    def __init__(self, now: float):
        self.received = self.forwarded = self.accepted = self.rejected = self.acks_suppressed = 0
        self.dropped = collections.Counter()
        self.tokens, self.t = float(ACK_BURST), now

    def json(self) -> dict:
        return {"received": self.received, "forwarded": self.forwarded, "accepted": self.accepted,
                "rejected": self.rejected, "dropped": dict(self.dropped), "acks_suppressed": self.acks_suppressed}


class FleetLink:

    def __init__(self, session, name: str, gate=None, *, status_hz: float = 5.0, tick_hz: float = 10.0,
                 clock_ns=time.monotonic_ns):
        self.session = None   # set once declared (``session`` may be a callable that opens one)
        self.name = name
        self.gate = gate
        self.status_period_ns = int(1e9 / status_hz)
        self.tick_period_ns = int(1e9 / tick_hz) if tick_hz > 0 else 0
        self.clock_ns = clock_ns
        self.session_info = None
        self._latest = None                              # the newest TickRecord (a reference)
        self._transitions = collections.deque(maxlen=64)  # state changes not yet published
        self._rates = collections.deque(maxlen=2)          # (tick, t_ns) at status times, for the rate
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._cmd_lock = threading.Lock()
        now = time.monotonic()
        self.keys = {"own": _KeyCounters(now), "fleet": _KeyCounters(now)}  # per zenoh key (door)
        self._pending: collections.OrderedDict = collections.OrderedDict()  # tag -> [door, kexpr, t, answers, told]
        self.published = collections.Counter()
        self._final: dict | None = None
        self._pub: dict = {}
        self._subs: list = []
        self._token = None
        self.connected = threading.Event()
        self._opener = session if callable(session) else None
        if self._opener is None:
            self._declare(session)
        self.observers: list = []  # TickObservers that ride on the link (attach's validation-only server)
        self._threads = [threading.Thread(target=self._publish_loop, name="fleet", daemon=True)]
        if gate is not None:
            gate.server.fleet_reply = self._on_reply

    @property
    def accepted(self) -> int:
        return sum(k.accepted for k in self.keys.values())

    @property
    def rejected(self) -> int:
        return sum(k.rejected for k in self.keys.values())

    @property
    def dropped(self) -> int:
        return sum(sum(k.dropped.values()) for k in self.keys.values())

    def _declare(self, session) -> None:
        try:
            pub = {leaf: session.declare_publisher(key(self.name, leaf)) for leaf in ("status", "tick", "ack")}
            import zenoh
            pub["event"] = session.declare_publisher(key(self.name, "event"),
                                                     priority=zenoh.Priority.INTERACTIVE_HIGH)
            self._token = session.liveliness().declare_token(key(self.name, "alive"))
            if self.gate is not None:
                for k in (key(self.name, "cmd"), FLEET_CMD):
                    self._subs.append(session.declare_subscriber(k, self._on_sample))
        except Exception as e:  # zenoh.ZError: a bad key, a closed session
            raise FleetError(f"fleet link {self.name!r}: {e}") from None
        self.session, self._pub = session, pub
        self.connected.set()

    def _open(self) -> bool:
        """Open the session in the fleet thread, retrying: the daemon never waits for the network."""
        warned = False
        while not self._stop.is_set():
            try:
                session = self._opener()
                try:
                    self._declare(session)
                except BaseException:
                    session.close()
                    raise
                log.info("fleet: %s connected", self.name)
                return True
            except FleetError as e:
                if not warned:
                    log.warning("fleet: %s (retrying every 2 s)", e)
                    warned = True
                self._stop.wait(2.0)
        return False

    def start(self) -> "FleetLink":
        for t in self._threads:
            t.start()
        return self

    # -- TickObserver: on the loop's thread, never blocks -------------------------------------------
    def on_start(self, session_info) -> None:
        self.session_info = session_info
        for o in self.observers:
            o.on_start(session_info)

    def on_tick(self, record) -> None:
        self._latest = record
        for o in self.observers:  # the validation-only teleop server: its status and latch see the loop
            o.on_tick(record)
        if record.transitions:
            self._transitions.extend(record.transitions)
            self._wake.set()

    def on_stop(self, summary: dict) -> None:
        self._final = {"final_state": summary.get("final_state"), "ticks": summary.get("ticks")}
        for o in self.observers:
            o.on_stop(summary)
        # transitions after the last tick record (the loop's shutdown) still become events
        self._transitions.extend(t for t in summary.get("unrecorded_transitions", ()) if hasattr(t, "new"))
        self._wake.set()

    # -- commands: zenoh's thread -> the gate's door; answers by tag --------------------------------
    def _on_sample(self, sample) -> None:
        now = time.monotonic()
        try:
            data, key_expr = sample.payload.to_bytes(), str(sample.key_expr)
            door = self.gate.door_for(key_expr)

            def expect(tag, going=True):  # registered before it goes in: the answer may beat submit()
                with self._cmd_lock:
                    if going:
                        self._pending[tag] = [door, key_expr, now, 0, False]
                        while len(self._pending) > MAX_PENDING:
                            self._pending.popitem(last=False)
                    else:
                        self._pending.pop(tag, None)
            tag, why = self.gate.submit(data, door, expect)
        except Exception:  # a bug in handling must not take zenoh's thread down
            log.exception("fleet: unexpected error taking a command")
            return
        with self._cmd_lock:
            k = self.keys[door]
            k.received += 1
            if tag is None:
                k.dropped[why] += 1
                ack = self._budgeted(k, now, {"accepted": False, "reason": why, "seq": None, "on": key_expr})
            else:
                k.forwarded += 1
                ack = None
        if ack is not None:
            self._ack(ack)

    def _budgeted(self, k: _KeyCounters, now: float, ack: dict) -> dict | None:
        """An ack that is not an answer from the robot, if that key's budget allows (junk must not be
        amplified into a stream of acks). Called under the lock."""
        k.tokens = min(float(ACK_BURST), k.tokens + (now - k.t) * ACK_RATE_HZ)
        k.t = now
        if k.tokens < 1.0:
            k.acks_suppressed += 1
            return None
        k.tokens -= 1.0
        return ack

    def _on_reply(self, tag, reply: dict) -> None:
        """The gate's NACK or the server's status for a door datagram (the server's thread)."""
        with self._cmd_lock:
            p = self._pending.get(tag)
            if p is None:
                return  # expired: acked no_reply already
            door, key_expr, _, answers, _ = p
            p[3] = answers + 1
            k = self.keys[door]
            seq = reply.get("ack") if reply.get("type") == "status" else reply.get("nack")
            ok = reply.get("type") == "status"
            taken = ok and seq is not None and seq in (reply.get("last_estop"), reply.get("last_reset"))
            if answers == 0:
                if ok:
                    k.accepted += 1
                else:
                    k.rejected += 1
            if not ok or taken or answers > 0:
                self._pending.pop(tag, None)  # nothing more will come for it
        ack = {"accepted": ok, "reason": None if ok else str(reply.get("reason"))[:32], "seq": seq,
               "id": reply.get("id"), "on": key_expr}
        if ok:
            ack.update(state=reply.get("state"), estop_latched=reply.get("estop_latched"), taken=taken)
        for extra in ("skew_s", "clock"):
            if extra in reply:
                ack[extra] = reply[extra]
        self._ack(ack)

    def _ack(self, ack: dict) -> None:
        ack["robot"] = self.name
        ack["accepted_total"], ack["rejected_total"], ack["dropped_total"] = \
            self.accepted, self.rejected, self.dropped
        self._put("ack", ack)

    def sweep(self, now: float | None = None) -> None:
        """Acks for commands that have no answer yet (pending) or will get none (no_reply)."""
        now = time.monotonic() if now is None else now
        out = []
        with self._cmd_lock:
            for tag, p in list(self._pending.items()):
                door, key_expr, t, answers, told = p
                age = now - t
                if age >= NO_REPLY_S:
                    del self._pending[tag]
                    if answers == 0:
                        ack = self._budgeted(self.keys[door], now, {"accepted": None, "reason": "no_reply",
                                                                    "seq": None, "on": key_expr})
                        if ack:
                            out.append(ack)
                elif age >= PENDING_S and answers == 0 and not told:
                    p[4] = True  # told once
                    ack = self._budgeted(self.keys[door], now, {"accepted": None, "reason": "pending",
                                                                "seq": None, "on": key_expr})
                    if ack:
                        out.append(ack)
                elif age < PENDING_S:
                    break  # in arrival order: the rest are younger
        for ack in out:
            self._ack(ack)

    # -- publishing: the fleet thread ------------------------------------------------------------------
    def _put(self, leaf: str, obj: dict) -> None:
        if leaf not in self._pub:
            return  # not connected yet
        try:
            self._pub[leaf].put(json.dumps(obj, separators=(",", ":")))
            self.published[leaf] += 1
        except Exception as e:  # a closed session at shutdown; the next status retries
            log.debug("fleet: publish %s failed: %s", leaf, e)

    def _publish_loop(self) -> None:
        if self._opener is not None and not self._open():
            return
        next_status = self.clock_ns()
        next_tick = next_status if self.tick_period_ns else float("inf")
        while not self._stop.is_set():
            now = self.clock_ns()
            self._wake.wait(min(0.05, max(0.0, (min(next_status, next_tick) - now) / 1e9)))
            self._wake.clear()
            self.publish_once()
            if self.gate is not None:
                self.sweep()
            now = self.clock_ns()
            if now >= next_status:
                next_status = now + self.status_period_ns
                self._put("status", self.status())
            if self.tick_period_ns and now >= next_tick:
                next_tick = now + self.tick_period_ns
                rec = self._latest
                if rec is not None:
                    self._put("tick", tick_json(rec))

    def publish_once(self) -> None:
        """Transitions the loop reported since the last call, one event each."""
        while self._transitions:
            tr = self._transitions.popleft()
            rec = self._latest
            self._put("event", {"robot": self.name, "tick": tr.tick, "t_ns": tr.t_ns, "old": tr.old,
                                "new": tr.new, "reason": tr.reason,
                                "wall_ns": rec.wall_ns if rec is not None else time.time_ns()})

    def status(self) -> dict:
        rec, info = self._latest, self.session_info
        st = {"robot": self.name, "wall_ns": time.time_ns(), "alive": self._final is None}
        if info is not None:
            st.update(software_version=info.software_version, policy_file=info.policy_file,
                      policy_sha256=info.policy_sha256, simulated=info.simulated, nominal_hz=info.rate_hz)
        if rec is None:
            st["state"] = "INIT"
            return st
        self._rates.append((rec.tick, rec.t_ns))
        rate = None
        if len(self._rates) == 2 and self._rates[1][1] > self._rates[0][1]:
            rate = (self._rates[1][0] - self._rates[0][0]) * 1e9 / (self._rates[1][1] - self._rates[0][1])
        joints = rec.joints
        st.update(state=rec.state, torque_on=rec.torque_on, tick=rec.tick, battery_v=_num(rec.battery_v, 2),
                  rate_hz=_num(rate, 1), faults=list(rec.faults)[-5:], overruns=rec.overruns,
                  command=_command_json(rec.command),
                  # measured by the servos (present position read over the bus), not the targets
                  position=_arr(getattr(joints, "position", None)),
                  link={"accepted": self.accepted, "rejected": self.rejected, "dropped": self.dropped,
                        "keys": {n: k.json() for n, k in self.keys.items()}})
        if self._final is not None:
            st.update(self._final)
        return st

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=1)
        self.publish_once()  # the shutdown's transitions, then the last word: the final state
        if self._final is not None:
            self._put("status", self.status())
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
        if self.gate is not None and self.gate.server.fleet_reply == self._on_reply:
            self.gate.server.fleet_reply = None
        if self._opener is not None and self.session is not None:
            self.session.close()
        for fn in getattr(self, "closers", ()):
            try:
                fn()
            except Exception:
                pass


def tick_json(rec) -> dict:
    j = rec.joints
    return {"tick": rec.tick, "t_ns": rec.t_ns, "wall_ns": rec.wall_ns, "state": rec.state,
            "torque_on": rec.torque_on, "battery_v": _num(rec.battery_v, 2),
            "position": _arr(getattr(j, "position", None)), "velocity": _arr(getattr(j, "velocity", None)),
            "targets": _arr(rec.targets), "action": _arr(rec.action), "command": _command_json(rec.command),
            "lateness_ns": rec.lateness_ns, "inference_ns": rec.inference_ns, "overruns": rec.overruns}


def attach(config, server, fallback, clock_ns):
    """The daemon's fleet wiring: returns ``(link, commands)``; ``commands`` is the source the loop reads
    (the UDP teleop server when there is one, else a validation-only one, else ``fallback``).

    Fleet commands need teleop keys (``teleop.keys_file``, or a shared ``key_file``): without them the link
    publishes status only, unless ``fleet.allow_unauthenticated`` says otherwise."""
    from .doors import TeleopGate, validation_only_server
    from .session import from_config
    fc = config.fleet
    signed = bool(config.teleop.key_file or getattr(config.teleop, "keys_file", ""))
    if not signed and not fc.allow_unauthenticated:
        log.warning("fleet %s: no teleop.keys_file (or key_file), so fleet commands are NOT accepted "
                    "(status only); set keys, or fleet.allow_unauthenticated: true", fc.name)
    elif not signed:
        log.warning("fleet %s accepts commands WITHOUT authentication", fc.name)
    commands_on = signed or fc.allow_unauthenticated
    created = commands_on and server is None
    if created:
        server = validation_only_server(config.teleop, config.safety.command_timeout_s, fallback=fallback,
                                        clock_ns=clock_ns, robot=fc.name).start()
    try:
        from_config(fc, check_only=True)  # a bad endpoint or zenoh config file stops the daemon here
    except BaseException:
        if created:
            server.stop()
        raise
    link = FleetLink(lambda: from_config(fc), fc.name, TeleopGate(server) if commands_on else None,
                     status_hz=fc.status_hz, tick_hz=fc.tick_hz).start()
    link.closers = [server.stop] if created else []
    if created:
        link.observers.append(server)  # the daemon registers only its UDP server as an observer
    log.info("fleet: %s on zenoh (%s), commands %s", fc.name, fc.mode, "on" if commands_on else "off")
    return link, server or fallback
