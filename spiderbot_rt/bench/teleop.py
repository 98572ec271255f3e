"""``spiderbot-rt bench teleop``: the control loop at 50 Hz while a datagram storm hits the teleop port.

The daemon as ``run --sim`` builds it (simulated servos in-process, real clock, the teleop server with
a key and its gate process), an authenticated operator in its own process sending at 25 Hz, and flood
processes sending as fast as they can from 1 or from 2,048 loopback source addresses (127.x.y.z, all
loopback on Linux): a mix of forged signatures, unsigned commands and random bytes. Per phase: the
loop's lateness p50/p90/p99 and overruns, the flood rate sent and what the gate read, and the share of
the operator's commands acknowledged. Everything is loopback and bounded in time.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

from .common import machine, pct, wakeup_latency

OPERATOR_HZ = 25.0
TARGETS = {"overruns_points": 0.5, "p90_ms": 1.0, "acked_pct": 95.0}


def _helper(role: str, settings: dict) -> subprocess.Popen:
    """A helper process of this module (operator or flood); settings (the key too) on stdin."""
    p = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.bench.teleop", role], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, preexec_fn=_ordinary)
    p.stdin.write(json.dumps(settings) + "\n")
    p.stdin.flush()
    return p


def _ordinary() -> None:
    """In a helper before exec: SCHED_OTHER (the bench's loop may be SCHED_FIFO), and its nice value."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.nice(_HELPER_NICE[0])


_HELPER_NICE = [0]


def _result(p: subprocess.Popen, timeout: float) -> dict:
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {}


def _addresses(n: int, offset: int = 0) -> list[str]:
    """n distinct loopback addresses 127.1.0.0 upwards (127.0.0.1 is the operator's)."""
    return [f"127.{1 + i // 62500}.{(i // 250) % 250}.{i % 250 + 1}" for i in range(offset, offset + n)]


def run(config, seconds: float = 6.0, flood_processes: int = 2, fifo: int = 0, flood_nice: int = 0) -> dict:
    """``fifo``: run the loop's thread SCHED_FIFO at this priority, as the systemd unit does (0: no);
    ``flood_nice``: the flood processes' nice value (0: as hard as this machine can)."""
    from .. import runtime
    from ..teleop.server import TeleopServer
    from ..timebase import RealClock, reduce_timer_slack
    reduce_timer_slack()
    wakeup_latency(config)  # and the PM QoS request the daemon holds (control.cpu_wakeup_latency_us)
    from ..teleop.keys import add_to_table, write_operator_key
    tmp = tempfile.mkdtemp(prefix="spiderbot-bench-teleop-")
    # per-operator keys, as the hardware config: the operator signs with Ed25519, the robot has the table
    key_file, table = os.path.join(tmp, "operator.key"), os.path.join(tmp, "teleop-keys")
    add_to_table(table, "operator", "operator", write_operator_key(key_file, "operator"))
    config = dataclasses.replace(
        config, logging=dataclasses.replace(config.logging, enabled=False),
        safety=dataclasses.replace(config.safety, overrun_limit=10**9),  # measure overruns, don't fault
        teleop=dataclasses.replace(config.teleop, port=0, bind="127.0.0.1", key_file="", keys_file=table,
                                   state_dir=tmp))
    clock = RealClock()
    server = TeleopServer(config.teleop, config.safety.command_timeout_s, clock_ns=clock.now_ns,
                          robot=config.robot).start()
    port = server.address[1]
    rt = runtime.build(config, sim=True, clock=clock, commands=server)
    loop = rt.loop
    scheduling = "SCHED_OTHER"
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
            scheduling = f"SCHED_FIFO {fifo}"
        except (OSError, AttributeError) as e:
            scheduling = f"SCHED_OTHER (SCHED_FIFO refused: {e})"
    nxt = [0]

    def tick_for(s: float) -> None:
        end = clock.now_ns() + int(s * 1e9)
        while clock.now_ns() < end:
            loop.next_tick()

    out = {"machine": machine(), "load_average": os.getloadavg(), "seconds_per_phase": seconds,
           "flood_processes": flood_processes, "loop_scheduling": scheduling, "flood_nice": flood_nice,
           "phases": []}
    try:
        loop.start()
        nxt[0] = clock.now_ns()
        warmup = config.safety.standup_s + 1.5
        operator = _helper("operator", {"port": port, "key_file": key_file, "robot": config.robot, "seconds": warmup})
        tick_for(warmup)  # standing up, the operator's commands arriving
        _result(operator, 5)  # each phase gets its own operator
        for name, sources in (("no flood", 0), ("CPU hogs, no datagrams", -1), ("flood from 1 address", 1),
                              ("flood from 2048 addresses", 2048)):
            procs = []
            _HELPER_NICE[0] = flood_nice
            for _ in range(flood_processes if sources < 0 else 0):  # the control: CPU load alone
                procs.append(_helper("spin", {"seconds": seconds + 3}))
            for i in range(flood_processes if sources > 0 else 0):
                n = max(1, sources // flood_processes)
                addrs = ["127.0.0.2"] if sources == 1 else _addresses(n, i * n)
                procs.append(_helper("flood", {"port": port, "addresses": addrs, "seconds": seconds + 3,
                                               "seed": i}))
            _HELPER_NICE[0] = 0
            tick_for(1.0)  # the flood builds up (its sockets bind) before the measurement starts
            op = _helper("operator", {"port": port, "key_file": key_file, "robot": config.robot, "seconds": seconds})
            before = dict(server.gate_stats)
            loop.stats = type(loop.stats)()
            t0 = time.monotonic()
            tick_for(seconds)
            elapsed = time.monotonic() - t0
            st = loop.stats
            late = np.array(st.lateness_ns) / 1e6
            opr = _result(op, 10)
            floods = [_result(p, seconds + 10) for p in procs]
            after = server.gate_stats
            sent = sum(f.get("sent", 0) for f in floods)
            flood_s = max([f.get("seconds", 0) for f in floods] or [1]) or 1
            out["phases"].append({
                "phase": name, "sources": sources, "ticks": st.ticks, "overruns": st.overruns,
                "overruns_pct": 100.0 * st.overruns / max(1, st.ticks + st.overruns),
                "lateness_ms_p50": pct(late, 50), "lateness_ms_p90": pct(late, 90),
                "lateness_ms_p99": pct(late, 99), "state": loop.state.value,
                "flood_sent_per_s": sent / flood_s,
                "gate_read_per_s": (after.get("received", 0) - before.get("received", 0)) / elapsed,
                "operator_sent": opr.get("sent", 0), "operator_acked": opr.get("acked", 0),
                "operator_acked_pct": 100.0 * opr.get("acked", 0) / max(1, opr.get("sent", 0)),
                "operator_first_acked": opr.get("first_acked"),  # commands sent before the first ack
                "operator_acked_after_first_pct": 100.0 * opr.get("acked_after_first", 0)
                / max(1, opr.get("sent_after_first", 0)),
            })
        out["rejects"] = dict(server.gate_stats.get("rejects", {}))
    finally:
        if fifo:
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        rt.close()
        server.stop()
        for f in os.listdir(tmp):
            os.unlink(os.path.join(tmp, f))
        os.rmdir(tmp)
    base = out["phases"][0]
    for ph in out["phases"][1:]:
        ph["overruns_points_over_base"] = ph["overruns_pct"] - base["overruns_pct"]
        ph["p90_ms_over_base"] = ph["lateness_ms_p90"] - base["lateness_ms_p90"]
        ph["meets_targets"] = (ph["overruns_points_over_base"] <= TARGETS["overruns_points"]
                               and ph["p90_ms_over_base"] <= TARGETS["p90_ms"]
                               and ph["operator_acked_pct"] >= TARGETS["acked_pct"])
    return out


def report(r: dict) -> str:
    lines = [f"bench teleop on {r['machine']} (load average {', '.join(f'{x:.1f}' for x in r['load_average'])}"
             f" at the start), {r['seconds_per_phase']:g} s per phase, 50 Hz loop, operator at "
             f"{OPERATOR_HZ:g} Hz with a key, {r['flood_processes']} flood processes at nice {r['flood_nice']}, "
             f"loop thread {r['loop_scheduling']}"]
    for ph in r["phases"]:
        line = (f"  {ph['phase']:26s} lateness p50 {ph['lateness_ms_p50']:.3f} p90 {ph['lateness_ms_p90']:.3f} "
                f"p99 {ph['lateness_ms_p99']:.3f} ms, overruns {ph['overruns']}/{ph['ticks']} "
                f"({ph['overruns_pct']:.2f} %), operator acked {ph['operator_acked']}/{ph['operator_sent']} "
                f"({ph['operator_acked_pct']:.1f} %; first ack after {ph['operator_first_acked']} commands, "
                f"{ph['operator_acked_after_first_pct']:.1f} % from there)")
        if ph["sources"] < 0:
            line += (f"; vs no flood: overruns {ph['overruns_points_over_base']:+.2f} points, "
                     f"p90 {ph['p90_ms_over_base']:+.3f} ms (busy loops at the flood's nice, no network)")
        if ph["sources"] > 0:
            line += (f"; flood sent {ph['flood_sent_per_s'] / 1e3:.0f}k/s, gate read "
                     f"{ph['gate_read_per_s'] / 1e3:.0f}k/s; vs no flood: overruns "
                     f"{ph['overruns_points_over_base']:+.2f} points, p90 {ph['p90_ms_over_base']:+.3f} ms -> "
                     f"{'meets' if ph['meets_targets'] else 'MISSES'} the targets")
        lines.append(line)
    lines.append(f"  targets: overruns +{TARGETS['overruns_points']} points, p90 +{TARGETS['p90_ms']} ms at most, "
                 f">= {TARGETS['acked_pct']:g} % acknowledged; gate rejects: "
                 + ", ".join(f"{k} {v}" for k, v in r.get("rejects", {}).items()))
    lines.append("  the flood's and the operator's processes share this machine's CPUs with the daemon: on a "
                 "robot an attacker's CPU is elsewhere")
    return "\n".join(lines)


# -- the helper processes -------------------------------------------------------------------------------
def _operator(s: dict) -> dict:
    from ..teleop.client import Sender
    from ..teleop.wire import load_key
    snd = Sender("127.0.0.1", s["port"], load_key(s["key_file"]), "operator", s["robot"])
    sent, acked = [], set()
    snd.on_reply = lambda r: acked.add(r.get("ack")) if r.get("type") == "status" else None
    period = 1.0 / OPERATOR_HZ
    t0 = nxt = time.monotonic()
    while time.monotonic() - t0 < s["seconds"]:
        sent.append(snd.send(vx=0.2, mode="walk"))
        nxt += period
        while True:
            wait = nxt - time.monotonic()
            snd.poll_status(max(0.0, wait))
            if wait <= 0:
                break
    snd.poll_status(0.5)
    got = [seq in acked for seq in sent]
    first = got.index(True) if True in got else len(got)
    return {"sent": len(sent), "acked": sum(got), "first_acked": first,
            "acked_after_first": sum(got[first:]), "sent_after_first": len(got) - first}


def _flood(s: dict) -> dict:
    rng = random.Random(s["seed"])
    socks = []
    for a in s["addresses"]:
        sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sk.bind((a, 0))
        sk.setblocking(False)
        socks.append(sk)
    target = ("127.0.0.1", s["port"])
    # shaped like a signed command of the robot's real key: each costs the gate a signature check
    forged = b'{"v":2,"id":"operator","kid":"operator","to":"spiderbot","seq":%d,"vx":0.5}\n' + b"0" * 128
    samples = [forged % int(time.time() * 1e6), b'{"v":2,"seq":1,"vx":0.5}', os.urandom(48), b"[" * 400,
               b'{"v":2,"id":"operator","seq":1,"estop":true}\n' + os.urandom(32).hex().encode()]
    sent, i = 0, 0
    n = len(socks)
    t0 = time.monotonic()
    end = t0 + s["seconds"]
    while True:
        for _ in range(1000):
            try:
                socks[i % n].sendto(samples[i % len(samples)], target)
                sent += 1
            except OSError:
                pass
            i += 1
        if time.monotonic() >= end:
            break
        if rng.random() < 0.01:
            samples[0] = forged % int(time.time() * 1e6)
    for sk in socks:
        sk.close()
    return {"sent": sent, "seconds": time.monotonic() - t0}


def _spin(s: dict) -> dict:
    end = time.monotonic() + s["seconds"]
    n = 0
    while time.monotonic() < end:
        n += 1
    return {"sent": 0, "seconds": s["seconds"], "spins": n}


if __name__ == "__main__":
    settings = json.loads(sys.stdin.readline())
    role = sys.argv[1]
    result = {"operator": _operator, "flood": _flood, "spin": _spin}[role](settings)
    print(json.dumps(result), flush=True)
