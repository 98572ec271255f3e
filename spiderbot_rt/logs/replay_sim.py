"""``replay sim``: drive the simulated robot with a log's commands through the real loop.

Commands are played back tick by tick (tick N of the replay gets the command of tick N of the log,
from ``start_offset`` seconds in), with their e-stops and resets: a logged command carries its
``estop``/``reset`` flags where the recorder wrote them; otherwise they are taken from the state
timeline (an ``ESTOP`` entered "e-stop from ...", a "reset from ..." out of ESTOP/FAULT) at the tick
they happened. ``rate`` is playback speed: with ``realtime`` the simulated robot's clock runs ``rate``
times as fast as the wall clock (``ros2 bag play -r``); without it the replay runs on a simulated clock
as fast as the machine allows. The replayed run can itself be recorded (a new, uniquely named file), so its
``/command`` and ``/state`` channels can be compared with the original's.

This module is the log's side (``LoggedCommands``, a command source, and ``ScaledClock``); the run that
plays them is composed above ``logs/``, in ``daemon.replay_sim``.
"""

from __future__ import annotations

import time

from ..control.loop import Command
from ..timebase import RealClock
from .replay import LogError, iter_json


class ScaledClock(RealClock):
    """The monotonic clock running ``rate`` times as fast (a real-time replay at another speed)."""

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = rate
        self._t0 = time.monotonic_ns()

    def now_ns(self) -> int:
        return self._t0 + int((time.monotonic_ns() - self._t0) * self.rate)

    def sleep_until_ns(self, t_ns: int) -> None:
        dt = (t_ns - self.now_ns()) / self.rate
        if dt > 0:
            time.sleep(dt / 1e9)


class LoggedCommands:
    """A command source that returns, at each tick, the command the original run had at that tick."""

    def __init__(self, path: str, start_offset_s: float = 0.0, progress=None, rate_hz: float = 50.0):
        by_tick: dict[int, Command] = {}
        estops: set[int] = set()
        resets: set[int] = set()
        shutdown = None
        overruns: dict[int, int] = {}   # tick -> missed deadlines so far (a tick is a deadline kept)
        for topic, t, msg in iter_json(path, ["/command", "/state", "/timing"]):
            if topic == "/timing":
                overruns[int(msg.get("tick", 0))] = int(msg.get("overruns") or 0)
                continue
            if topic == "/state":
                reason = msg.get("reason", "")
                if msg.get("to") == "SHUTDOWN" and shutdown is None:
                    shutdown = int(msg["tick"])  # the run asked to stop here; what follows is the stop itself
                if msg.get("to") == "ESTOP" and reason.startswith("e-stop"):
                    estops.add(int(msg["tick"]))
                elif msg.get("from") in ("ESTOP", "FAULT") and reason.startswith("reset"):
                    resets.add(int(msg["tick"]))
                continue
            tick = int(msg.get("tick", len(by_tick)))
            by_tick[tick] = Command(msg["vx"], msg["vy"], msg["wz"], msg.get("mode", "walk"),
                                    bool(msg.get("estop", False)), bool(msg.get("reset", False)),
                                    f"replay:{msg.get('source', '')}", msg.get("sequence", 0),
                                    msg.get("fresh", True))
        if not by_tick:
            raise LogError(f"{path}: no /command messages to replay")
        for tick in estops | resets:
            if tick in by_tick:
                c = by_tick[tick]
                c.estop = c.estop or tick in estops
                c.reset = c.reset or tick in resets
        first, last = min(by_tick), max(by_tick)
        skip = int(round(start_offset_s * rate_hz))
        if start_offset_s < 0 or first + skip > last:
            raise LogError(f"--start-offset {start_offset_s} s: the log has {(last - first) / rate_hz:.1f} s "
                           "of commands")
        self.commands: list[Command] = []
        held = by_tick[first]
        for tick in range(first + skip, last + 1):  # a tick without a logged command keeps the last one
            held = by_tick.get(tick, _held(held))
            self.commands.append(held)
        self.ticks = (shutdown - first - skip) if shutdown is not None and shutdown > first + skip \
            else len(self.commands)
        # the stop came after this many deadlines, kept or missed (a reset's verified torque-on can miss one)
        missed = overruns.get(first + skip + self.ticks, 0) - overruns.get(first + skip, 0) if overruns else 0
        self.deadlines = self.ticks + max(0, missed)
        self.estops = sum(1 for c in self.commands if c.estop)
        self.resets = sum(1 for c in self.commands if c.reset)
        self.rate_hz = rate_hz
        self.loop = None
        self.progress = progress

    def latest(self, now_ns: int) -> Command:
        tick = self.loop.tick if self.loop is not None else 0
        i = min(len(self.commands) - 1, tick)
        if self.progress and tick % 250 == 0:
            self.progress(i, len(self.commands))
        return self.commands[i]

    @property
    def duration_s(self) -> float:
        """How long the original ran before it was asked to stop (its shutdown is the replay's own)."""
        return self.deadlines / self.rate_hz


def _held(c: Command) -> Command:
    return Command(c.vx, c.vy, c.wz, c.mode, False, False, c.source, c.sequence, c.fresh)
