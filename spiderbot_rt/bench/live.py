"""``spiderbot-rt bench live``: what the live view costs the control loop, in one run. The simulated robot
walks at 50 Hz in real time with the live server up and a WebSocket client (a separate process, as a
viewer on another machine would be) subscribed to every channel; the run alternates blocks with the
records handed to the server ("on") and not ("off": the server idles, nothing is encoded or sent), so
both sides see the same machine load. Per side: the loop's lateness, the loop thread's CPU per tick,
and the whole process's CPU per tick (loop + publisher thread + the SDK's threads), the simulator's CPU
subtracted from both.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from .. import runtime
from ..control.loop import Command, FixedCommand
from ..live.server import LiveServer
from ..sim.world import SimWorld
from ..timebase import RealClock, reduce_timer_slack
from .common import BenchError, SimCpuMeter, machine, pct

# a viewer: subscribes to every channel and counts what arrives, until the server goes away
CLIENT = r"""
import asyncio, json, sys, websockets
async def main(port):
    n = 0
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None,
                                  subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"]) as ws:
        chans = {}
        while len(chans) < 9:
            m = await ws.recv()
            if isinstance(m, str) and json.loads(m)["op"] == "advertise":
                chans.update({c["id"]: c for c in json.loads(m)["channels"]})
        subs = [{"id": i + 1, "channelId": c} for i, c in enumerate(chans)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        print("subscribed", flush=True)
        try:
            async for m in ws:
                n += isinstance(m, bytes)
        except websockets.ConnectionClosed:
            pass
    print(n, flush=True)
asyncio.run(main(int(sys.argv[1])))
"""


class _Gate:
    """Forwards records to the live server only while ``on``."""

    def __init__(self, target):
        self.target, self.on = target, False

    def on_start(self, session):
        self.target.on_start(session)

    def on_tick(self, record):
        if self.on:
            self.target.on_tick(record)

    def on_stop(self, summary):
        self.target.on_stop(summary)


def run(config, seconds: float = 40.0, blocks: int = 8) -> dict:
    reduce_timer_slack()
    clock = RealClock()
    world = SimWorld(config, clock)
    meter = SimCpuMeter(world)
    live = LiveServer("127.0.0.1", 0)
    live.listen()
    gate = _Gate(live)
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3, source="bench")),
                       observers=[gate], latch_file=os.path.join(tempfile.mkdtemp(), "latch"))
    client = subprocess.Popen([sys.executable, "-c", CLIENT, str(live.port)], stdout=subprocess.PIPE, text=True)
    subscribed = threading.Event()  # the channels appear when the loop starts: wait for it there
    threading.Thread(target=lambda: client.stdout.readline().strip() == "subscribed" and subscribed.set(),
                     daemon=True).start()
    rate = config.control.rate_hz
    block_ticks = max(10, int(seconds / blocks * rate))
    marks = []   # (tick, on, thread cpu, process cpu, sim cpu)
    state = {"t0": None}

    def on_tick(record):
        if record.state != "RUNNING" and state["t0"] is not None and len(marks) <= blocks:
            gate.on = False  # left RUNNING (a fault on an overloaded machine): the run is spoilt
            rt.loop.request_stop()
        if record.state != "RUNNING" or not subscribed.is_set():
            return
        done = record.tick + 1  # ticks finished so far
        if state["t0"] is None:
            state["t0"] = done
        k, phase = divmod(done - state["t0"], block_ticks)
        if phase == 0 and k <= blocks:
            marks.append((done, gate.on, time.thread_time_ns(), time.process_time_ns(), meter.ns,
                          live.publisher_cpu_ns))
            gate.on = k % 2 == 0  # on, off, on, off ... after the first mark
            if k == blocks:
                gate.on = False
                rt.loop.request_stop()
    try:
        rt.loop.run(duration_s=seconds + 30.0, on_tick=on_tick)
    finally:
        live.close()
        rt.close()
        world.close()
    if not subscribed.is_set():
        client.kill()
        raise BenchError("bench live: the WebSocket client did not subscribe")
    received = int(client.communicate(timeout=10)[0].strip() or 0)
    publisher_ms = live.publisher_cpu_ns / 1e6
    late = np.array(rt.loop.stats.lateness_ns) / 1e6
    work = np.array(rt.loop.stats.work_ns) / 1e6
    sides = {on: {"late": [], "work": [], "thread_ns": 0, "process_ns": 0, "publisher_ns": 0, "ticks": 0}
             for on in (True, False)}
    for (t_a, _, th_a, pr_a, sim_a, pub_a), (t_b, on, th_b, pr_b, sim_b, pub_b) in zip(marks, marks[1:]):
        side = sides[on]
        # stats entry i is tick i; a mark at T comes after tick T-1 finished
        side["late"] += list(late[t_a:t_b])
        side["work"] += list(work[t_a:t_b])
        side["thread_ns"] += (th_b - th_a) - (sim_b - sim_a)
        side["process_ns"] += (pr_b - pr_a) - (sim_b - sim_a)
        side["publisher_ns"] += pub_b - pub_a
        side["ticks"] += t_b - t_a
    out = {"machine": machine(), "blocks": len(marks) - 1, "block_s": block_ticks / rate,
           "client_messages": received, "published": dict(live.published), "publisher_thread_cpu_ms": publisher_ms}
    for on, name in ((False, "off"), (True, "on")):
        s = sides[on]
        n = max(1, s["ticks"])
        out[name] = {"ticks": s["ticks"], "lateness_ms_p50": pct(s["late"], 50), "lateness_ms_p99": pct(s["late"], 99),
                     "work_ms_p50": pct(s["work"], 50), "loop_thread_cpu_us_per_tick": s["thread_ns"] / n / 1e3,
                     "process_cpu_us_per_tick": s["process_ns"] / n / 1e3,
                     "publisher_thread_cpu_us_per_tick": s["publisher_ns"] / n / 1e3}
    if len(marks) < blocks + 1:
        raise BenchError(f"bench live: the run left RUNNING before the blocks were done "
                           f"(final state {rt.loop.state.value}; faults: {rt.loop.summary().get('faults')})")
    off, on = out["off"], out["on"]
    out["process_cpu_increase_pct"] = 100.0 * (on["process_cpu_us_per_tick"] / off["process_cpu_us_per_tick"] - 1)
    return out


def report(r: dict) -> str:
    lines = [f"bench live on {r['machine']}",
             f"  {r['blocks']} alternating blocks of {r['block_s']:.0f} s at 50 Hz, real time; a client subscribed to "
             f"every channel received {r['client_messages']} messages"]
    for name in ("off", "on"):
        s = r[name]
        lines.append(f"  live {name:3s}: lateness p50 {s['lateness_ms_p50']:.3f} ms, p99 {s['lateness_ms_p99']:.3f} ms; "
                     f"tick work p50 {s['work_ms_p50']:.3f} ms; CPU per tick: loop thread "
                     f"{s['loop_thread_cpu_us_per_tick']:.0f} us, process {s['process_cpu_us_per_tick']:.0f} us "
                     f"({s['ticks']} ticks)")
    lines.append(f"  process CPU per tick with the live view: {r['process_cpu_increase_pct']:+.1f} % "
                 f"(simulator CPU subtracted); the publisher thread (encoding, hand-off to the SDK) "
                 f"{r['on']['publisher_thread_cpu_us_per_tick']:.0f} us per tick on, "
                 f"{r['off']['publisher_thread_cpu_us_per_tick']:.0f} off")
    return "\n".join(lines)
