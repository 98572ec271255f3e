"""The robot's side of the fleet: a ``TickObserver`` that publishes status, decimated tick records and
state transitions over zenoh, declares a liveliness token, and hands received commands to the gate.

Nothing here runs on the loop's thread except ``on_tick``, which stores a reference (and, on a state
change, appends to a bounded deque). Publishing runs in the ``fleet`` thread; commands arrive on zenoh's
threads, go into a bounded queue and are validated in the ``fleet-cmd`` thread. When the link is lost no
command arrives, so the last one goes stale and the loop stands (the teleop deadman), like any other
command source.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import queue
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


class FleetLink:
    QUEUE = 64   # commands waiting for validation; more are dropped (and counted)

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
        self._commands: queue.Queue = queue.Queue(self.QUEUE)
        self.dropped = 0
        self.accepted = 0
        self.rejected = 0
        self.published = collections.Counter()
        self._final: dict | None = None
        self._pub: dict = {}
        self._subs: list = []
        self._token = None
        self.connected = threading.Event()
        self._opener = session if callable(session) else None
        if self._opener is None:
            self._declare(session)
        self._threads = [threading.Thread(target=self._publish_loop, name="fleet", daemon=True)]
        if gate is not None:
            self._threads.append(threading.Thread(target=self._command_loop, name="fleet-cmd", daemon=True))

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

    def on_tick(self, record) -> None:
        self._latest = record
        if record.transitions:
            self._transitions.extend(record.transitions)
            self._wake.set()

    def on_stop(self, summary: dict) -> None:
        self._final = {"final_state": summary.get("final_state"), "ticks": summary.get("ticks")}
        # transitions after the last tick record (the loop's shutdown) still become events
        self._transitions.extend(t for t in summary.get("unrecorded_transitions", ()) if hasattr(t, "new"))
        self._wake.set()

    # -- commands: zenoh's thread -> bounded queue -> validation -------------------------------------
    def _on_sample(self, sample) -> None:
        try:
            self._commands.put_nowait((sample.payload.to_bytes(), str(sample.key_expr)))
        except queue.Full:
            self.dropped += 1

    def _command_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, key_expr = self._commands.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                ok = self.gate.submit(data, key_expr)
            except Exception:  # a bug in handling must not take the link down
                log.exception("fleet: unexpected error validating a command")
                ok = False
            if ok:
                self.accepted += 1
            else:
                self.rejected += 1
            self._put("ack", {"robot": self.name, "accepted": ok, "on": key_expr,
                              "reason": None if ok else getattr(self.gate, "last_reason", None),
                              "accepted_total": self.accepted, "rejected_total": self.rejected})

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
            self._wake.wait(max(0.0, (min(next_status, next_tick) - now) / 1e9))
            self._wake.clear()
            self.publish_once()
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
                  link={"accepted": self.accepted, "rejected": self.rejected, "dropped": self.dropped})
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

    Fleet commands need the teleop key (``teleop.key_file``): without one the link publishes status only,
    unless ``fleet.allow_unauthenticated`` says otherwise."""
    from .gate import TeleopGate, validation_only_server
    from .session import from_config
    fc = config.fleet
    signed = bool(config.teleop.key_file)
    if not signed and not fc.allow_unauthenticated:
        log.warning("fleet %s: no teleop.key_file, so fleet commands are NOT accepted (status only); "
                    "set a key, or fleet.allow_unauthenticated: true", fc.name)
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
    log.info("fleet: %s on zenoh (%s), commands %s", fc.name, fc.mode, "on" if commands_on else "off")
    return link, server or fallback
