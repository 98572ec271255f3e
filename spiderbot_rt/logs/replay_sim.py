"""``replay sim``: drive the simulated robot with a log's commands through the real loop.

Commands are played back by tick (the loop runs at the logged rate), starting ``start_offset`` seconds
into the log; ``rate`` scales playback speed when replaying in real time. The replayed run can itself
be recorded, so its ``/command`` channel can be compared with the original's.
"""

from __future__ import annotations

from ..control.loop import Command
from .replay import iter_json


class LoggedCommands:
    """A command source that returns, at each tick, the command the original run had at that tick."""

    def __init__(self, path: str, start_offset_s: float = 0.0, rate: float = 1.0, progress=None):
        self.commands: list[Command] = []
        first_t = None
        for _, t, msg in iter_json(path, ["/command"]):
            first_t = t if first_t is None else first_t
            if (t - first_t) / 1e9 < start_offset_s:
                continue
            self.commands.append(Command(msg["vx"], msg["vy"], msg["wz"], msg["mode"], False, False,
                                         f"replay:{msg.get('source', '')}", msg.get("sequence", 0),
                                         msg.get("fresh", True)))
        if not self.commands:
            raise ValueError(f"{path}: no /command messages after {start_offset_s} s")
        self.rate = rate
        self.loop = None
        self.progress = progress

    def latest(self, now_ns: int) -> Command:
        tick = self.loop.tick if self.loop is not None else 0
        i = min(len(self.commands) - 1, int(tick * self.rate))
        if self.progress and tick % 250 == 0:
            self.progress(i, len(self.commands))
        return self.commands[i]

    @property
    def duration_s(self) -> float:
        return len(self.commands) / 50.0 / self.rate


def replay_sim(config, path: str, *, start_offset_s: float = 0.0, rate: float = 1.0, realtime: bool = False,
               record_dir: str | None = None, progress=None) -> dict:
    from .. import runtime
    from ..sim.world import SimWorld
    from ..timebase import RealClock, SimClock
    from .recorder import Recorder
    source = LoggedCommands(path, start_offset_s, rate, progress)
    clock = RealClock() if realtime else SimClock()
    world = SimWorld(config, clock)
    recorder = Recorder(config, record_dir, clock_ns=clock.now_ns) if record_dir else None
    rt = runtime.build(config, clock=clock, world=world, commands=source, recorder=recorder)
    source.loop = rt.loop
    try:
        if recorder:
            recorder.start(rt)
        rt.loop.run(duration_s=source.duration_s)
    finally:
        out = rt.loop.summary()
        if recorder:
            out["log"] = recorder.close()
        rt.close()
    return out
