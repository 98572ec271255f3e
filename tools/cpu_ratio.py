#!/usr/bin/env python3
"""Measure the CPU-speed ratio between two machines on the daemon's own kind of work.

Runs the whole control stack (IMU driver and filter, both servo buses with their emulated firmware,
observation, ONNX policy, safety, target shaping) on the simulated clock: no waits, no I/O, pure
CPython + numpy + onnxruntime work, one thread. Prints the median CPU per tick.

Run it on this machine and on the board (a Cortex-A53 UNO Q, a Raspberry Pi 3), with the same
Python minor version and package versions, machine otherwise idle:

    python tools/cpu_ratio.py                      # prints e.g. "cpu_ms_per_tick 0.61"
    python tools/cpu_ratio.py --reference 0.61     # on the board: prints the ratio to that figure

The ratio compares CPU time on the simulated clock (no wake-ups). The board's figure the project
quotes comes from ``spiderbot-rt bench instructions`` (instruction counts, not time).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def measure(ticks: int = 1500, repeats: int = 5) -> float:
    from spiderbot_rt import runtime
    from spiderbot_rt.control.loop import Command, FixedCommand
    from spiderbot_rt.robot.config import default_config_path
    from spiderbot_rt.robot.calibration import load_robot_config
    from spiderbot_rt.sim.worlds import create_world
    from spiderbot_rt.timebase import SimClock
    import dataclasses
    config = load_robot_config(default_config_path())
    config = dataclasses.replace(config, logging=dataclasses.replace(config.logging, enabled=False))
    clock = SimClock()
    world = create_world(config, clock)
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3)))
    loop = rt.loop
    try:
        loop.start()
        nxt = clock.now_ns()
        while loop.state.value != "RUNNING":  # stand up first: the figure is for the walking tick
            nxt = loop._wait(nxt)
            loop.step()
        results = []
        for _ in range(repeats):
            t0 = time.thread_time_ns()
            for _ in range(ticks // repeats):
                nxt = loop._wait(nxt)
                loop.step()
            results.append((time.thread_time_ns() - t0) / (ticks // repeats) / 1e6)
        return statistics.median(results)
    finally:
        rt.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=1500)
    ap.add_argument("--reference", type=float, default=None,
                    help="cpu_ms_per_tick measured on the other machine: prints this one's ratio to it")
    a = ap.parse_args()
    ms = measure(a.ticks)
    print(f"machine {platform.machine()} {platform.processor() or ''} Python {platform.python_version()}")
    print(f"cpu_ms_per_tick {ms:.3f}")
    if a.reference:
        print(f"ratio {ms / a.reference:.2f}  (this machine / reference)")


if __name__ == "__main__":
    main()
