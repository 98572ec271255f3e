"""``spiderbot-rt bench live``: what the live view costs the control loop, in one run. The simulated robot
walks at 50 Hz in real time with the live server up (its own process, ``live.child``) and a WebSocket
client (a separate process) subscribed to every channel. After one warm-up block (fed, not counted: the
walk and the viewer settle) the run alternates blocks with the records handed to the server ("on") and
not ("off": the live process idles, nothing is packed, sent or encoded), in the order on, off, off, on,
... (a drift of the machine's load over the run falls on both sides alike), so both sides see the same
machine. Per side: the loop's lateness; the loop thread's CPU per tick; the daemon process's CPU per
tick (the simulator's CPU subtracted); the thread CPU of the live view's ``on_tick`` itself (all the view
adds to the daemon's process: the decision, the packing, the pipe write); the live process's own CPU per
tick (encoding, the SDK's threads, the sockets: off the loop's interpreter, but still CPU on the board);
the client's; and what the client received per channel. The client runs SCHED_IDLE: it stands for a
viewer on another machine, so it should not be what the loop competes with on this one. No recorder
runs: the live view packs every record itself (under ``run`` it reuses the recorder's blob).
"""

from __future__ import annotations

import json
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
from ..sim.worlds import create_world
from ..timebase import RealClock, reduce_timer_slack
from .common import BenchError, SimCpuMeter, machine, pct, wakeup_latency

# a viewer: subscribes to every channel and counts what arrives per topic, until the server goes away
CLIENT = r"""
import asyncio, collections, json, os, sys, websockets
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # a viewer on another machine in use: not a rival here
async def main(port):
    n = collections.Counter()
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None,
                                  subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"]) as ws:
        chans = {}
        while "/robot_description" not in {c["topic"] for c in chans.values()} or len(chans) < 10:
            m = await ws.recv()
            if isinstance(m, str) and json.loads(m)["op"] == "advertise":
                chans.update({c["id"]: c for c in json.loads(m)["channels"]})
        subs = [{"id": i + 1, "channelId": c} for i, c in enumerate(chans)]
        topic = {i + 1: chans[c]["topic"] for i, c in enumerate(chans)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        print("subscribed", flush=True)
        try:
            async for m in ws:
                if isinstance(m, bytes) and m[0] == 1:
                    n[topic.get(int.from_bytes(m[1:5], "little"), "?")] += 1
        except websockets.ConnectionClosed:
            pass
    print(json.dumps(n), flush=True)
asyncio.run(main(int(sys.argv[1])))
"""


def _threads_cpu_ns() -> dict:
    """This process's CPU per thread name (ns, from /proc: 10 ms resolution), summed over same-named threads."""
    out: dict = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[name] = out.get(name, 0) + (int(fields[11]) + int(fields[12])) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    return out


def _cpu_ns(pid: int) -> int:
    """A process's user + system CPU (ns) from /proc (clock ticks: 10 ms resolution at 100 Hz)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0


class _Gate:
    """Forwards records to the live server only while ``on``, metering the thread CPU its ``on_tick``
    takes (what the live view adds to the loop's thread: the decision, packing, the pipe write)."""

    def __init__(self, target, feed: bool = True):
        self.target, self.on, self.ns, self.feed = target, False, 0, feed

    def on_start(self, session):
        self.target.on_start(session)

    def on_tick(self, record):
        if self.on and self.feed:
            t = time.thread_time_ns()
            self.target.on_tick(record)
            self.ns += time.thread_time_ns() - t

    def on_stop(self, summary):
        self.target.on_stop(summary)


def run(config, seconds: float = 40.0, blocks: int = 8, feed: bool = True, record: bool = False) -> dict:
    """``feed=False``: an A/A run (the "on" blocks feed nothing either): the spread of its on-vs-off
    differences is the benchmark's own noise on this machine. ``record``: the MCAP recorder (writer
    process) runs too, on both sides, as under ``run``: the live view then reuses its packed blobs."""
    reduce_timer_slack()
    wakeup_latency(config)  # and the PM QoS request the daemon holds (control.cpu_wakeup_latency_us)
    clock = RealClock()
    world = create_world(config, clock)
    meter = SimCpuMeter(world)
    live = LiveServer("127.0.0.1", 0)
    live.listen()
    gate = _Gate(live, feed)
    recorder = None
    if record:
        from ..logs.recorder import Recorder
        recorder = Recorder(config, tempfile.mkdtemp(), writer="process")
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3, source="bench")),
                       recorder=recorder, observers=[gate], latch_file=os.path.join(tempfile.mkdtemp(), "latch"))
    if recorder:
        recorder.start(rt)
    client = subprocess.Popen([sys.executable, "-c", CLIENT, str(live.port)], stdout=subprocess.PIPE, text=True)
    subscribed = threading.Event()  # the channels appear when the loop starts: wait for it there
    threading.Thread(target=lambda: client.stdout.readline().strip() == "subscribed" and subscribed.set(),
                     daemon=True).start()
    rate = config.control.rate_hz
    block_ticks = max(10, int(seconds / blocks * rate))
    marks = []   # (tick, on, thread cpu, process cpu, sim cpu, live process cpu, client cpu, live on_tick cpu,
    #              per-thread cpu)
    state = {"t0": None}

    def on_tick(record):
        if record.state != "RUNNING" and state["t0"] is not None and len(marks) <= blocks + 1:
            gate.on = False  # left RUNNING (a fault on an overloaded machine): the run is spoilt
            rt.loop.request_stop()
        if record.state != "RUNNING" or not subscribed.is_set():
            return
        if state["t0"] is None and not live.subscribed:
            live.on_tick(record)  # polls the live process until it says the client is subscribed
            return
        done = record.tick + 1  # ticks finished so far
        if state["t0"] is None:
            state["t0"] = done
        k, phase = divmod(done - state["t0"], block_ticks)
        if phase == 0 and k <= blocks + 1:
            marks.append((done, gate.on, time.thread_time_ns(), time.process_time_ns(), meter.ns,
                          _cpu_ns(live.pid), _cpu_ns(client.pid), gate.ns, _threads_cpu_ns()))
            # block k starts: 0 warms up (fed, not counted: the walk and the viewer settle), then on, off,
            # off, on, ... (ABBA: a drift of the machine's load over the run falls on both sides alike)
            gate.on = k == 0 or (k - 1) % 4 in (0, 3)
            if k == blocks + 1:
                gate.on = False
                rt.loop.request_stop()
    try:
        rt.loop.run(duration_s=seconds + 30.0, on_tick=on_tick)
    finally:
        live.close()
        if recorder:
            recorder.close()
        rt.close()
        world.close()
    if not subscribed.is_set():
        client.kill()
        raise BenchError("bench live: the WebSocket client did not subscribe")
    received = json.loads(client.communicate(timeout=10)[0].strip().splitlines()[-1] or "{}")
    late = np.array(rt.loop.stats.lateness_ns) / 1e6
    work = np.array(rt.loop.stats.work_ns) / 1e6
    sides = {on: {"late": [], "work": [], "thread_ns": 0, "process_ns": 0, "child_ns": 0, "client_ns": 0, "gate_ns": 0,
                  "threads_ns": {}, "ticks": 0}
             for on in (True, False)}
    for (t_a, _, th_a, pr_a, sim_a, ch_a, cl_a, g_a, thr_a), (t_b, on, th_b, pr_b, sim_b, ch_b, cl_b, g_b, thr_b) in \
            zip(marks[1:], marks[2:]):  # marks[0] -> marks[1]: the warm-up
        side = sides[on]
        # stats entry i is tick i; a mark at T comes after tick T-1 finished
        side["late"] += list(late[t_a:t_b])
        side["work"] += list(work[t_a:t_b])
        side["thread_ns"] += (th_b - th_a) - (sim_b - sim_a)
        side["process_ns"] += (pr_b - pr_a) - (sim_b - sim_a)
        side["child_ns"] += ch_b - ch_a
        side["client_ns"] += cl_b - cl_a
        side["gate_ns"] += g_b - g_a
        for name, ns in thr_b.items():
            side["threads_ns"][name] = side["threads_ns"].get(name, 0) + ns - thr_a.get(name, 0)
        side["ticks"] += t_b - t_a
    out = {"machine": machine(), "load_average": os.getloadavg(), "blocks": max(0, len(marks) - 2),
           "block_s": block_ticks / rate, "client_received": received, "published": dict(live.published),
           "sent": live.sent, "dropped": live.dropped, "live_process_cpu_ms_total": live.child_cpu_ns / 1e6}
    for on, name in ((False, "off"), (True, "on")):
        s = sides[on]
        n = max(1, s["ticks"])
        out[name] = {"ticks": s["ticks"], "lateness_ms_p50": pct(s["late"], 50), "lateness_ms_p99": pct(s["late"], 99),
                     "work_ms_p50": pct(s["work"], 50), "loop_thread_cpu_us_per_tick": s["thread_ns"] / n / 1e3,
                     "process_cpu_us_per_tick": s["process_ns"] / n / 1e3,
                     "live_process_cpu_us_per_tick": s["child_ns"] / n / 1e3,
                     "client_cpu_us_per_tick": s["client_ns"] / n / 1e3,
                     "live_on_tick_cpu_us_per_tick": s["gate_ns"] / n / 1e3,
                     # per thread name, simulator included (not subtracted): where a difference lives
                     "threads_cpu_us_per_tick": {k: v / n / 1e3 for k, v in sorted(s["threads_ns"].items())}}
    if len(marks) < blocks + 2:
        raise BenchError(f"bench live: the run left RUNNING before the blocks were done "
                           f"(final state {rt.loop.state.value}; faults: {rt.loop.summary().get('faults')})")
    off, on = out["off"], out["on"]
    out["process_cpu_increase_pct"] = 100.0 * (on["process_cpu_us_per_tick"] / off["process_cpu_us_per_tick"] - 1)
    out["on_tick_cpu_pct"] = 100.0 * on["live_on_tick_cpu_us_per_tick"] / off["process_cpu_us_per_tick"]
    return out


def report(r: dict) -> str:
    la = r["load_average"]
    lines = [f"bench live on {r['machine']}, load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} at the end",
             f"  {r['blocks']} alternating blocks of {r['block_s']:.0f} s at 50 Hz, real time; a client subscribed to "
             f"every channel received: " + ", ".join(f"{t} {n}" for t, n in sorted(r["client_received"].items())),
             f"  records sent to the live process {r['sent']}, dropped {r['dropped']}"]
    for name in ("off", "on"):
        s = r[name]
        lines.append(f"  live {name:3s}: lateness p50 {s['lateness_ms_p50']:.3f} ms, p99 {s['lateness_ms_p99']:.3f} ms; "
                     f"tick work p50 {s['work_ms_p50']:.3f} ms; CPU per tick: loop thread "
                     f"{s['loop_thread_cpu_us_per_tick']:.0f} us, daemon process {s['process_cpu_us_per_tick']:.0f} us, "
                     f"live process {s['live_process_cpu_us_per_tick']:.0f} us ({s['ticks']} ticks)")
    lines.append(f"  daemon process CPU per tick with the live view: {r['process_cpu_increase_pct']:+.1f} % "
                 f"(simulator CPU subtracted; the daemon's other threads make this noisy); the live view's own "
                 f"on_tick on the loop's thread {r['on']['live_on_tick_cpu_us_per_tick']:.1f} us per tick "
                 f"({r['on_tick_cpu_pct']:+.2f} %)")
    lines.append(f"  the live process (encoding, the SDK's server) adds "
                 f"{r['on']['live_process_cpu_us_per_tick']:.0f} us per tick on the board "
                 f"({r['off']['live_process_cpu_us_per_tick']:.0f} while idle); the client (SCHED_IDLE, a stand-in for a "
                 f"viewer on another machine) {r['on']['client_cpu_us_per_tick']:.0f} us per tick on, "
                 f"{r['off']['client_cpu_us_per_tick']:.0f} off")
    return "\n".join(lines)
