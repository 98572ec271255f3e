"""``spiderbot-rt bench log``: the recorder's cost in the loop thread (the hand-off, the loop's "log"
phase) at 50 Hz in real time on the simulated robot, and the bytes per hour it writes."""

from __future__ import annotations

import os
import tempfile

import numpy as np

from .. import runtime
from ..control.loop import Command, FixedCommand
from ..logs.recorder import Recorder
from ..sim.worlds import create_world
from ..timebase import RealClock
from .common import machine, pct


def run(config, seconds: float = 20.0) -> dict:
    clock = RealClock()
    world = create_world(config, clock)
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(config, d, clock_ns=clock.now_ns)
        rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3)),
                           recorder=rec)
        rec.start(rt)
        try:
            rt.loop.run(duration_s=seconds)
        finally:
            rec.close()
            rt.close()
        size = sum(os.path.getsize(f) for f in rec.files)
        ticks = rt.loop.tick
    handoff = np.array(rt.loop.stats.phase_ns["log"]) / 1e3
    return {"machine": machine(), "ticks": ticks, "dropped": rec.dropped, "error": rec.error,
            "writer": getattr(rec, "mode", "thread"), "load_average": os.getloadavg(),
            "writer_cpu_ms_per_tick": getattr(rec, "writer_cpu_ns", 0) / 1e6 / max(1, ticks),
            "handoff_us_p50": pct(handoff, 50), "handoff_us_p99": pct(handoff, 99),
            "bytes": size, "bytes_per_hour": size / (ticks / 50.0) * 3600}


def report(r: dict) -> str:
    return (f"bench log on {r['machine']}\n  loop-thread cost per tick (50 Hz, real time) p50 "
            f"{r['handoff_us_p50']:.1f} us, p99 {r['handoff_us_p99']:.1f} us; {r['dropped']} dropped\n"
            f"  writer ({r.get('writer', 'thread')}): {r.get('writer_cpu_ms_per_tick', 0):.3f} ms of CPU per tick, "
            f"off the loop's thread; load average {r.get('load_average', (0,))[0]:.2f}\n"
            f"  {r['bytes'] / 1e6:.2f} MB for {r['ticks']} ticks -> {r['bytes_per_hour'] / 1e6:.0f} MB per "
            f"hour at 50 Hz (zstd)")
