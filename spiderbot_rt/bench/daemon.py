"""``spiderbot-rt bench daemon``: what the whole daemon costs, measured from outside, as a user runs it.

The servos are served by ``spiderbot-rt sim-bus`` processes on pseudo-terminals (one per bus, so the
emulated firmware shares neither the daemon's interpreter nor its CPU accounting); the daemon is the real
CLI (``spiderbot-rt run``) on a copy of the config whose buses point at those ptys and whose IMU comes
over the UNO Q's path (``imu.transport: bridge``: msgpack-RPC on a unix socket, served by the first
``sim-bus`` process as arduino-router and the MCU sketch would be, so the emulated sensor's CPU is not
the daemon's), with teleop on (a client sends commands at 20 Hz) and logging on, then off. Everything is read from /proc over a window that starts once the robot walks:

* process CPU (% of one core) and CPU per tick: the sum of every thread's ``schedstat`` run time (ns);
  "p50" is the median over one-second windows;
* per-thread CPU (by thread name), voluntary / involuntary context switches per second;
* peak RSS (``VmHWM``), memory locked or not as the config says;
* lateness p50/p99 and overruns: the daemon's own summary, printed when it exits.

The baseline is a naive program on Feetech's official SDK (``scservo_sdk``) doing less work on the same
ptys: per tick, per bus, one SYNC_WRITE of the goal positions per family, a SYNC_READ of position and
speed for the STS servos, a READ for each SCS servo; no IMU, no policy, no logging, no teleop.

Two figures put the measurement in context: the cold-cache price of this machine (one policy inference
hot, and right after sleeping one control period: on a VM an idle vCPU's caches are refilled after each
wake-up, so all work after a sleep costs several times its hot price), and the same tick's work hot (on
the simulated clock, back to back, the emulator's CPU subtracted, logging and teleop off).

These are this machine's wall-clock and CPU-time figures. What the board will see comes from ``bench
instructions`` (instructions and syscalls per tick, which a loaded VM does not move, converted to a
Cortex-A53 range); the earlier x7 CPU-time ratio is gone: it multiplied this VM's wake-up price too.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from .common import BenchError, machine

SDK_RATE_HZ = 50.0


# -- /proc ------------------------------------------------------------------------------------------
def _read(path: str) -> str:
    with open(path) as f:
        return f.read()


def proc_snapshot(pid: int) -> dict:
    """Per thread: name, run time (ns), context switches; per process: RSS, peak RSS, threads."""
    threads = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        base = f"/proc/{pid}/task/{tid}"
        try:
            run_ns = int(_read(f"{base}/schedstat").split()[0])
            name = _read(f"{base}/comm").strip()
            status = _read(f"{base}/status")
        except (OSError, ValueError, IndexError):
            continue  # the thread ended meanwhile
        vol = int(re.search(r"^voluntary_ctxt_switches:\s+(\d+)", status, re.M).group(1))
        invol = int(re.search(r"^nonvoluntary_ctxt_switches:\s+(\d+)", status, re.M).group(1))
        threads[int(tid)] = {"name": name, "run_ns": run_ns, "vol": vol, "invol": invol}
    children = {}  # the daemon's child processes (MCAP writer, teleop gate): their CPU, counted apart
    for tid in threads:
        try:
            kids = _read(f"/proc/{pid}/task/{tid}/children").split()
        except OSError:
            continue
        for kid in kids:
            try:
                children[int(kid)] = sum(int(_read(f"/proc/{kid}/task/{t}/schedstat").split()[0])
                                         for t in os.listdir(f"/proc/{kid}/task"))
            except (OSError, ValueError, IndexError):
                pass
    status = _read(f"/proc/{pid}/status")
    kb = lambda key: int(re.search(rf"^{key}:\s+(\d+)", status, re.M).group(1))  # noqa: E731
    return {"t": time.monotonic(), "threads": threads, "children": children, "rss_kb": kb("VmRSS"), "hwm_kb": kb("VmHWM"),
            "locked_kb": kb("VmLck")}


def _run_ns(snap: dict) -> int:
    return sum(t["run_ns"] for t in snap["threads"].values())


def proc_delta(a: dict, b: dict, rate_hz: float, seconds_samples: list[float]) -> dict:
    """The window between two snapshots (threads alive at both ends; a thread that started inside
    the window counts from zero)."""
    dt = b["t"] - a["t"]
    per_thread: dict[str, float] = {}
    vol = invol = 0
    for tid, t in b["threads"].items():
        s = a["threads"].get(tid, {"run_ns": 0, "vol": 0, "invol": 0})
        name = t["name"]
        per_thread[name] = per_thread.get(name, 0.0) + (t["run_ns"] - s["run_ns"]) / 1e9 / dt * 100
        vol += t["vol"] - s["vol"]
        invol += t["invol"] - s["invol"]
    cpu_s = (_run_ns(b) - _run_ns(a)) / 1e9
    period_ms = 1e3 / rate_hz
    kids_s = sum(ns - a.get("children", {}).get(k, 0) for k, ns in b.get("children", {}).items()) / 1e9
    return {
        "window_s": dt, "cpu_pct": cpu_s / dt * 100, "cpu_ms_per_tick": cpu_s / dt * period_ms,
        # median over one-second windows: robust to a burst (a log flush, a GC pass)
        "cpu_ms_per_tick_p50": (float(np.median(seconds_samples)) * period_ms / 100
                                if seconds_samples else float("nan")),
        "children_cpu_pct": kids_s / dt * 100, "children_cpu_ms_per_tick": kids_s / dt * period_ms,
        "threads": len(b["threads"]), "thread_cpu_pct": dict(sorted(per_thread.items(), key=lambda x: -x[1])),
        "voluntary_cs_per_s": vol / dt, "involuntary_cs_per_s": invol / dt,
        "peak_rss_mb": b["hwm_kb"] / 1024, "rss_mb": b["rss_kb"] / 1024, "locked_mb": b["locked_kb"] / 1024,
    }


def watch(pid: int, seconds: float, rate_hz: float) -> dict:
    """Snapshot now, once a second, and after ``seconds``; the window's figures."""
    first = prev = proc_snapshot(pid)
    per_second = []
    end = first["t"] + seconds
    while True:
        time.sleep(max(0.0, min(1.0, end - time.monotonic())))
        snap = proc_snapshot(pid)
        per_second.append((_run_ns(snap) - _run_ns(prev)) / 1e9 / (snap["t"] - prev["t"]) * 100)
        prev = snap
        if snap["t"] >= end:
            break
    return proc_delta(first, prev, rate_hz, per_second)


# -- the pieces ---------------------------------------------------------------------------------------
def _daemon_config(config, ports: dict, workdir: str, rate_hz: float, teleop_port: int, fifo: int = 0,
                   imu_socket: str | None = None, cpus: tuple[int, ...] = ()) -> str:
    """A copy of the config for the benchmark: buses on the ptys, the IMU over the simulated UNO Q bridge
    on ``imu_socket`` (else simulated in the daemon's process), paths absolute, the overrun fault off
    (overruns are counted, not faulted on), teleop on a free loopback port."""
    import yaml
    raw = yaml.safe_load(_read(config.path))
    for name, port in ports.items():
        raw["buses"][name]["port"] = port
    raw["calibration_file"] = config.resolve(config.calibration_file) if config.calibration_file else ""
    imu = raw.setdefault("imu", {})
    if imu_socket:
        imu.update(transport="bridge", bridge_socket=imu_socket)
    else:
        imu["transport"] = "sim"
    if config.imu.calibration_file:
        imu["calibration_file"] = config.resolve(config.imu.calibration_file)
    raw.setdefault("policy", {})["file"] = config.resolve(config.policy.file)
    raw.setdefault("control", {}).update(rate_hz=rate_hz, realtime_priority=max(0, fifo))
    if cpus:
        raw["control"]["cpu_affinity"] = list(cpus)
    # measure overruns, don't fault on them (null: the trigger off); the watchdog at its widest (1 s)
    raw.setdefault("safety", {}).update(overrun_limit=None, watchdog_periods=int(rate_hz))
    raw.setdefault("teleop", {}).update(enabled=True, bind="", port=teleop_port, key_file="",
                                        console_socket=os.path.join(workdir, CONSOLE))
    raw.setdefault("logging", {}).update(enabled=True, dir=os.path.join(workdir, "logs"))
    path = os.path.join(workdir, "bench-daemon.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(raw, f, sort_keys=False)
    return path


CONSOLE = "teleop.sock"   # the bench daemon's console socket, in the work directory


def _free_udp_port() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Teleop(threading.Thread):
    """A teleop client at 20 Hz: walk forward."""

    def __init__(self, port: int, console: str):
        super().__init__(daemon=True)
        from ..teleop.client import Sender
        # unkeyed: the console drives (unkeyed UDP takes only e-stops)
        self.sender = Sender("127.0.0.1", port, sender="bench", console=console)
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.05):
            try:
                self.sender.send(vx=0.3)
            except OSError:
                pass


def _parse_summary(text: str) -> dict:
    out = {}
    m = re.search(r"final state (\S+) after (\d+) ticks \(([\d.]+) s\), overruns (\d+)", text)
    if m:
        out.update(final_state=m.group(1), ticks=int(m.group(2)), overruns=int(m.group(4)))
    m = re.search(r"lateness p50 ([\d.]+) ms, p99 ([\d.]+) ms", text)
    if m:
        out.update(lateness_ms_p50=float(m.group(1)), lateness_ms_p99=float(m.group(2)))
    return out


def run_daemon(config_path: str, seconds: float, rate_hz: float, log: bool, workdir: str,
               startup_timeout_s: float = 60.0) -> dict:
    """``spiderbot-rt run`` on the bench config; /proc figures over ``seconds`` once it walks."""
    cmd = [sys.executable, "-m", "spiderbot_rt.cli", "run", "--config", config_path, "--quiet", "--vx", "0.3",
           "--log-dir", os.path.join(workdir, "logs")] + ([] if log else ["--no-log"])
    # each run its own state directory: a latch from an earlier (or another user's) run must not stop it
    env = {**os.environ, "SPIDERBOT_STATE_DIR": tempfile.mkdtemp(prefix="state-", dir=workdir)}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    walking = threading.Event()
    err_lines: list[str] = []

    def pump():
        for line in proc.stderr:
            err_lines.append(line)
            if "-> RUNNING" in line:
                walking.set()
    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + startup_timeout_s
        while not walking.wait(0.2):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise BenchError("the daemon did not start walking: " + "".join(err_lines[-5:]).strip())
        time.sleep(min(1.0, seconds / 4))  # the first RUNNING ticks load the policy's kernels
        figures = watch(proc.pid, seconds, rate_hz)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=5)
    figures.update(_parse_summary(out))
    figures["exit_code"] = proc.returncode
    # a run that did not end clean says why (the summary's faults line, else the daemon's last words)
    faults = [ln for ln in out.splitlines() if ln.startswith("faults:")]
    if proc.returncode != 0:
        figures["faults"] = faults[0][len("faults:"):].strip() if faults else "".join(err_lines[-3:]).strip()
    return figures


def run_sdk_baseline(ports: dict, config_path: str, seconds: float, fifo: int = 0,
                     cpus: tuple[int, ...] = ()) -> dict:
    from .loop import set_fifo
    proc = subprocess.Popen([sys.executable, "-m", "spiderbot_rt.bench.daemon", "sdk-baseline", config_path,
                             *[f"{b}={p}" for b, p in ports.items()]],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=(lambda: set_fifo(fifo)) if fifo > 0 else None)
    if cpus:  # on the daemon's CPU, as the daemon is
        try:
            os.sched_setaffinity(proc.pid, set(cpus))
        except OSError:
            pass
    try:
        if proc.stdout.readline().strip() != "ready":
            raise BenchError("the scservo_sdk baseline did not start: " + proc.stderr.read()[-500:])
        time.sleep(1.0)
        figures = watch(proc.pid, seconds, SDK_RATE_HZ)
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
    return figures


def sdk_baseline_main(config_path: str, port_args: list[str]) -> None:
    """The naive baseline: Feetech's SDK as its examples use it, one thread, both buses in turn."""
    import scservo_sdk as sdk
    from ..robot.calibration import load_robot_config
    from .common import sdk_bus_tick
    config = load_robot_config(config_path)
    ports = dict(a.split("=", 1) for a in port_args)
    handlers = {}
    for bus, path in ports.items():
        ph = sdk.PortHandler(path)
        if not ph.openPort() or not ph.setBaudRate(config.buses[bus].baud):
            raise SystemExit(f"cannot open {path}")
        handlers[bus] = ph
    print("ready", flush=True)
    period = 1.0 / SDK_RATE_HZ
    nxt = time.monotonic()
    while True:
        for bus, ph in handlers.items():
            sdk_bus_tick(sdk, ph, config.joints_on(bus))
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))


def wakeup_cpu_us(seconds: float = 2.0, per_tick: int = 25) -> float:
    """CPU this machine charges per sleep/wake-up of a thread (short sleeps, as a bus exchange does).
    On a VM an idle vCPU's wake-up costs exits; the daemon wakes some 20-30 times a tick, so this
    floor is part of its CPU on such a machine and much smaller on a board."""
    ticks = max(1, int(seconds * 50))
    c0 = time.process_time()
    nxt = time.monotonic()
    for _ in range(ticks):
        for _ in range(per_tick):
            time.sleep(0.0004)
        nxt += 0.02
        time.sleep(max(0.0, nxt - time.monotonic()))
    return (time.process_time() - c0) / (ticks * (per_tick + 1)) * 1e6


def cold_start_us(config, period_s: float, n: int = 60) -> dict:
    """The same work (one policy inference) hot, and right after sleeping one control period, in this
    process. On a VM an idle vCPU is descheduled and its caches refill from memory after each wake-up,
    so work after every sleep costs several times its hot price: much of the daemon's CPU per tick on
    such a machine is this, not the work. Run on the board to see its own factor."""
    import statistics
    from .. import runtime
    policy = runtime.load_policy(config)
    obs = np.zeros(policy.contract.obs_dim, dtype=np.float32)
    for _ in range(200):
        policy.act(obs)
    hot = []
    for _ in range(n):
        t = time.thread_time_ns()
        policy.act(obs)
        hot.append(time.thread_time_ns() - t)
    def after_sleeps() -> float:
        cold = []
        for _ in range(n):
            time.sleep(period_s)
            t = time.thread_time_ns()
            policy.act(obs)
            cold.append(time.thread_time_ns() - t)
        return statistics.median(cold) / 1e3
    h, c = statistics.median(hot) / 1e3, after_sleeps()
    out = {"policy_hot_us": h, "policy_after_sleep_us": c, "factor": c / h if h else float("nan")}
    # the same with the daemon's PM QoS request held (control.cpu_wakeup_latency_us), then released
    from .common import held_cpu_wakeup_latency
    us = config.control.cpu_wakeup_latency_us
    if us is not None:
        with held_cpu_wakeup_latency(us) as held:
            if held:
                out["policy_after_sleep_with_request_us"] = after_sleeps()
    return out


# -- the benchmark ------------------------------------------------------------------------------------
def _stats(values: list[float]) -> dict:
    v = [x for x in values if x == x]
    if not v:
        return {"min": float("nan"), "median": float("nan"), "max": float("nan")}
    return {"min": min(v), "median": float(np.median(v)), "max": max(v)}


SUMMARY_KEYS = ("cpu_pct", "cpu_ms_per_tick", "cpu_ms_per_tick_p50", "voluntary_cs_per_s", "involuntary_cs_per_s",
                "peak_rss_mb", "lateness_ms_p50", "lateness_ms_p99", "overruns", "threads",
                "wakeup_floor_ms_per_tick", "children_cpu_pct", "children_cpu_ms_per_tick")


def period_budget(config, rate_hz: float, profile: str | None = None, return_delay_us: float = 0.0) -> dict:
    """The bus side of one tick against the period, per bus (the buses run in parallel; the slower sets
    it), from the timing model: the bytes on the wire (the loop's SYNC_READ of the STS servos, a READ per
    SCS servo, the health registers, the SYNC_WRITE), the USB round trips (one per exchange: 2 x the
    latency, plus the jitter of ``sim.profile: worst``), the servos' turnaround and their return delays
    (0 after ``servo prepare``; the ST3215's factory 500 us otherwise)."""
    from ..feetech.tables import STS
    t = config.sim
    lat = t.usb_latency_us
    jitter = 0.0
    if profile == "worst":  # sim/world.py _worst_profile
        lat, jitter = 500.0, 500.0
    per_bus = {}
    for name, bus in config.buses.items():
        joints = config.joints_on(name)
        n_sts = sum(1 for j in joints if j.model.family is STS)
        n_scs = len(joints) - n_sts
        exchanges = (1 if n_sts else 0) + n_scs
        wire_bytes = ((8 + n_sts + n_sts * 10) if n_sts else 0) + n_scs * 18 + (4 if n_scs else 0) + 8 + 3 * len(joints)
        wire = wire_bytes * 10 / bus.baud * 1e3
        usb = (exchanges * 2 * lat / 1e3, exchanges * 2 * (lat + jitter) / 1e3)
        turn = len(joints) * t.turnaround_us / 1e3
        delay = n_sts * return_delay_us / 1e3
        per_bus[name] = {"exchanges": exchanges, "wire_bytes": wire_bytes, "wire_ms": wire, "usb_ms": usb,
                         "turnaround_ms": turn, "return_delay_ms": delay,
                         "factory_return_delay_ms": n_sts * 0.5,
                         "total_ms": (wire + usb[0] + turn + delay, wire + usb[1] + turn + delay)}
    worst = max(per_bus.values(), key=lambda b: b["total_ms"][1])
    return {"period_ms": 1e3 / rate_hz, "per_bus": per_bus, "slowest_ms": worst["total_ms"],
            "profile": profile or t.profile}


def _sim_config(config, workdir: str, profile: str) -> str:
    """A copy of the config for the sim-bus processes with ``sim.profile`` set (paths made absolute)."""
    import yaml
    raw = yaml.safe_load(_read(config.path))
    raw["calibration_file"] = config.resolve(config.calibration_file) if config.calibration_file else ""
    if config.imu.calibration_file:
        raw.setdefault("imu", {})["calibration_file"] = config.resolve(config.imu.calibration_file)
    raw.setdefault("policy", {})["file"] = config.resolve(config.policy.file)
    raw.setdefault("sim", {})["profile"] = profile
    path = os.path.join(workdir, "bench-sim.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(raw, f, sort_keys=False)
    return path


def _servo_prepare(config_path: str) -> str:
    """``servo prepare --yes`` on the emulated servos (the worst profile's factory settings: run refuses
    them until then), as a user does before the first run."""
    p = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "servo", "prepare", "--yes", "--config", config_path],
                       capture_output=True, text=True, timeout=120)
    if p.returncode != 0:
        raise BenchError("servo prepare failed on the emulated servos: " + (p.stderr or p.stdout).strip()[-300:])
    return p.stdout.strip().splitlines()[-1] if p.stdout.strip() else ""


def run(config, seconds: float = 10.0, rate_hz: float = 50.0, repeat: int = 1, baseline: bool = True,
        fifo: int = 0, pin: bool | None = None, profile: str | None = None) -> dict:
    """``pin``: the daemon (and the SDK baseline) on the last CPU, the emulators, the bench and the
    daemon's child processes on the others, as on the robot the servos are hardware and the unit keeps
    the daemon's cores for it (CPUAffinity=2 3). None: pinned where there are 4 CPUs or more (on two, the
    emulators share one CPU with everything else and answer late: overruns that are not the daemon's)."""
    from .loop import PtyBuses
    mine = sorted(os.sched_getaffinity(0))
    if pin is None:
        pin = len(mine) >= 4
    daemon_cpus = (mine[-1],) if pin and len(mine) >= 2 else ()
    out = {"machine": machine(), "load_average_before": os.getloadavg(), "rate_hz": rate_hz,
           "seconds": seconds, "repeat": repeat, "sched_fifo": max(0, fifo),
           "failed_starts": [], "daemon_cpus": list(daemon_cpus),
           "bus_budget": period_budget(config, rate_hz, profile)}
    runs: dict[str, list[dict]] = {"logging_on": [], "logging_off": [], "sdk_baseline": []}
    if daemon_cpus:
        os.sched_setaffinity(0, set(mine[:-1]))   # what this process starts inherits it
    with tempfile.TemporaryDirectory(prefix="spiderbot-bench-") as workdir:
        sim_path = _sim_config(config, workdir, profile) if profile else config.path
        buses = PtyBuses(sim_path, list(config.buses), fifo + 10 if fifo > 0 else 0,
                         imu_socket=os.path.join(workdir, "arduino-router.sock"))
        try:
            if len(buses.ports) != len(config.buses) or not buses.imu_socket:
                raise BenchError("sim-bus did not serve every bus and the IMU bridge")
            path = _daemon_config(config, buses.ports, workdir, rate_hz, _free_udp_port(), fifo,
                                  imu_socket=buses.imu_socket, cpus=daemon_cpus)
            if profile == "worst":
                out["servo_prepare"] = _servo_prepare(path)
            for _ in range(repeat):
                for key, log in (("logging_on", True), ("logging_off", False)):
                    for attempt in range(2):  # a loaded machine can make start-up fail: once more, counted
                        teleop = _Teleop(_port_of(path), os.path.join(workdir, CONSOLE))
                        teleop.start()
                        try:
                            runs[key].append(run_daemon(path, seconds, rate_hz, log, workdir))
                            break
                        except BenchError as e:
                            out["failed_starts"].append(str(e)[-300:])
                            if attempt:
                                raise
                        finally:
                            teleop.stop.set()
                if baseline:
                    try:
                        runs["sdk_baseline"].append(run_sdk_baseline(buses.ports, config.path, seconds, fifo,
                                                                     daemon_cpus))
                    except (ImportError, BenchError) as e:
                        out["sdk_baseline_error"] = str(e)
                        baseline = False
        finally:
            buses.close()
            if daemon_cpus:
                os.sched_setaffinity(0, set(mine))
    out["load_average_after"] = os.getloadavg()
    out["wakeup_cpu_us"] = wakeup_cpu_us()
    out["cold_start"] = cold_start_us(config, 1.0 / rate_hz)
    # the same tick's work hot: on the simulated clock, back to back, the emulator's CPU subtracted
    import dataclasses
    from .loop import _cpu_by_phase
    quiet = dataclasses.replace(config, logging=dataclasses.replace(config.logging, enabled=False))
    # in this process: a state directory of its own (a latch left by another run must not stop it)
    saved = os.environ.get("SPIDERBOT_STATE_DIR")
    with tempfile.TemporaryDirectory(prefix="spiderbot-bench-state-") as state:
        os.environ["SPIDERBOT_STATE_DIR"] = state
        try:
            out["hot_tick_cpu_ms_p50"] = _cpu_by_phase(quiet, 3.0)["tick_cpu_ms_p50"]
        finally:
            if saved is None:
                os.environ.pop("SPIDERBOT_STATE_DIR", None)
            else:
                os.environ["SPIDERBOT_STATE_DIR"] = saved
    for r in runs["logging_on"] + runs["logging_off"]:
        # the share of the CPU per tick that is only the machine's price of waking up
        r["wakeup_floor_ms_per_tick"] = r["voluntary_cs_per_s"] / rate_hz * out["wakeup_cpu_us"] / 1e3
    out["runs"] = runs
    out["summary"] = {k: {f: _stats([r.get(f, float("nan")) for r in v]) for f in SUMMARY_KEYS}
                      for k, v in runs.items() if v}
    if runs["sdk_baseline"]:
        ours = [r["cpu_ms_per_tick"] for r in runs["logging_on"]]
        sdk = [r["cpu_ms_per_tick"] for r in runs["sdk_baseline"]]
        out["cpu_over_sdk"] = _stats([a / b for a, b in zip(ours, sdk)])
    return out


def _port_of(config_path: str) -> int:
    import yaml
    return int(yaml.safe_load(_read(config_path))["teleop"]["port"])


def report(r: dict) -> str:
    s = r["summary"]
    f = lambda d, fmt: "/".join(fmt.format(d[k]) for k in ("min", "median", "max"))  # noqa: E731
    lines = [f"bench daemon on {r['machine']}",
             f"  load average before {r['load_average_before'][0]:.2f}, after {r['load_average_after'][0]:.2f} "
             f"(other work on this machine shares its cores)",
             f"  {r['rate_hz']:.0f} Hz, {r['seconds']:.0f} s windows once walking, {r['repeat']} run(s); "
             "figures min/median/max; " + (f"SCHED_FIFO {r['sched_fifo']} (emulators +10)" if r["sched_fifo"]
                                           else "SCHED_OTHER")
             + (f"; the daemon (and the SDK baseline) pinned to CPU {r['daemon_cpus'][0]}, the emulators and the "
                "daemon's child processes on the others" if r.get("daemon_cpus") else "; not pinned")]
    if r["failed_starts"]:
        lines.append(f"  {len(r['failed_starts'])} start(s) failed and were retried: {r['failed_starts'][-1]}")
    bb = r.get("bus_budget")
    if bb:
        parts = []
        for name, b in bb["per_bus"].items():
            parts.append(f"{name}: wire {b['wire_ms']:.2f} ms ({b['wire_bytes']} bytes), USB {b['exchanges']} round trips "
                         f"{b['usb_ms'][0]:.1f}-{b['usb_ms'][1]:.1f} ms, turnaround {b['turnaround_ms']:.2f} ms, return "
                         f"delays {b['return_delay_ms']:.1f} ms (factory {b['factory_return_delay_ms']:.1f}): "
                         f"{b['total_ms'][0]:.1f}-{b['total_ms'][1]:.1f} ms")
        lines.append(f"  bus period budget ({bb['profile']} profile; the buses in parallel) against the "
                     f"{bb['period_ms']:.1f} ms period: " + "; ".join(parts))
    if r.get("servo_prepare"):
        lines.append(f"  servo prepare on the emulated servos first: {r['servo_prepare']}")
    for key, title in (("logging_on", "daemon, logging + teleop on"), ("logging_off", "daemon, logging off"),
                       ("sdk_baseline", "scservo_sdk baseline (bus work only)")):
        if key not in s:
            continue
        d = s[key]
        lines.append(f"  {title}:")
        lines.append(f"    CPU {f(d['cpu_pct'], '{:.1f}')} % of a core; per tick {f(d['cpu_ms_per_tick'], '{:.2f}')} ms "
                     f"(p50 of 1 s windows {f(d['cpu_ms_per_tick_p50'], '{:.2f}')} ms)")
        lines.append(f"    context switches/s voluntary {f(d['voluntary_cs_per_s'], '{:.0f}')}, involuntary "
                     f"{f(d['involuntary_cs_per_s'], '{:.0f}')}; threads {f(d['threads'], '{:.0f}')}; "
                     f"peak RSS {f(d['peak_rss_mb'], '{:.0f}')} MB")
        if key != "sdk_baseline" and d["children_cpu_pct"]["max"] > 0:
            lines.append(f"    not included above, its child processes (the log writer process, on other cores where "
                         f"there are any; the teleop gate): {f(d['children_cpu_pct'], '{:.1f}')} % of a core, "
                         f"{f(d['children_cpu_ms_per_tick'], '{:.2f}')} ms per tick")
        if key != "sdk_baseline":
            lines.append(f"    of the CPU per tick, wake-ups alone ({d['voluntary_cs_per_s']['median'] / r['rate_hz']:.0f} a tick "
                         f"at {r['wakeup_cpu_us']:.0f} us each on this machine): {f(d['wakeup_floor_ms_per_tick'], '{:.2f}')} ms")
            lines.append(f"    lateness p50 {f(d['lateness_ms_p50'], '{:.3f}')} ms, p99 {f(d['lateness_ms_p99'], '{:.3f}')} ms;"
                         f" overruns {f(d['overruns'], '{:.0f}')}")
            last = r["runs"][key][-1]
            lines.append("    per thread (last run, % of a core): " + ", ".join(
                f"{n} {v:.1f}" for n, v in last["thread_cpu_pct"].items()))
    if "cpu_over_sdk" in r:
        lines.append(f"  CPU per tick over the SDK baseline's: {f(r['cpu_over_sdk'], '{:.2f}')}x")
    elif "sdk_baseline_error" in r:
        lines.append(f"  no SDK baseline: {r['sdk_baseline_error']}")
    c = r.get("cold_start")
    if c:
        lines.append(f"  cold caches: one policy inference costs {c['policy_hot_us']:.0f} us hot and "
                     f"{c['policy_after_sleep_us']:.0f} us right after a {1e3 / r['rate_hz']:.0f} ms sleep on this machine "
                     f"({c['factor']:.1f}x); the daemon's work after each of its wake-ups pays such a price here"
                     + (f"; {c['policy_after_sleep_with_request_us']:.0f} us with the daemon's CPU wake-up latency "
                        f"request held (control.cpu_wakeup_latency_us, which the daemon runs above ask for)"
                        if "policy_after_sleep_with_request_us" in c else ""))
    if "hot_tick_cpu_ms_p50" in r:
        lines.append(f"  the same tick's work hot (simulated clock, back to back, emulator subtracted, logging and "
                     f"teleop off): {r['hot_tick_cpu_ms_p50']:.2f} ms")
    lines.append("  these are this machine's figures (CPU time on a VM, its wake-up price included); for the board: "
                 "spiderbot-rt bench instructions (instructions and syscalls per tick, a Cortex-A53 range)")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "sdk-baseline":
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        sdk_baseline_main(sys.argv[2], sys.argv[3:])
