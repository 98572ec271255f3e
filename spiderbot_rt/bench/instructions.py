"""``spiderbot-rt bench instructions``: what one tick of the daemon costs in instructions, and in syscalls.

CPU time on a shared VM is mostly the VM's price for waking up and refilling caches (see ``bench
daemon``); an instruction count is not. This benchmark counts the instructions of the daemon's own
process (the real ``spiderbot-rt run`` on ``sim-bus`` ptys, the IMU over the simulated UNO Q bridge on
a unix socket, a teleop client, logging on and then off, as ``bench daemon`` sets it up) under
valgrind (cachegrind, no cache model: it counts every instruction the process executes, all threads
together; no PMU needed). The emulators run in their own processes, and the daemon's child processes
(the MCAP writer process, the teleop gate) are exec'd without valgrind, so neither is in the count.

**Start-up cancels**: two runs that differ only in ``--duration`` (a short one and one ``--ticks``
ticks longer); instructions per tick = (long - short) / (ticks long - ticks short).

**The time base is slowed with the daemon.** Under valgrind the daemon runs some 20x slower, so it
cannot keep the robot's rate against emulators that answer in real time: it would overrun, and every
late tick would find more IMU batches and teleop datagrams waiting (a figure that follows the load).
So the counted daemon runs a replica of the configured set-up at 1/``scale`` of its rate, with every
input slowed by the same factor: the loop at rate/scale, the UNO Q sketch's batch period
(``imu.bridge_period_ms``) and the IMU's FIFO rate (so a tick gets the frames a tick gets at the real
rate), the teleop client's rate and the command timeout. Each tick then does a real-rate tick's work.
What does not scale: the threads' idle wake-ups on fixed timeouts (the teleop thread's 0.1 s select)
are counted ``scale`` times per real-rate tick; the report says so. The daemon runs SCHED_FIFO from its
exec on (``--fifo``, by default 50 where permitted; valgrind's start-up one below), with one hash seed,
and the teleop client starts when it walks: a loaded machine stretches neither a tick nor the start-up,
so the short and the long run spend the same time in it (the threads' timed wake-ups included), and
the count does not depend on the load, which the report shows by repeating the pair (``--repeat``).

**Syscalls** are counted at the real rate in real time, natively: ``strace -f -c`` attached to every
thread of the running daemon (not its children) for ``--syscall-seconds``, per tick of that window.

**The A53 range** converts the x86-64 count: aarch64 needs 0.85x the instructions of x86-64 (the
project's ratio workload, measured under QEMU by the independent estimate of issue #25), at an IPC of
0.45-0.80 (an assumption: the in-order A53 running CPython) and the UNO Q's 2.0 GHz (Arduino's UNO Q
tech specs, docs-content ``content/hardware/02.uno/boards/uno-q/tech-specs.yml`` at 1351b35: "Quad-core
Arm Cortex-A53 @ 2.0 GHz"), plus 1-4 us per syscall. Left out: caches and memory stalls beyond what
the IPC range covers, the kernel's own work for the I/O (USB, tty, sockets), the child processes.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from .common import BenchError, machine

A53_HZ = 2.0e9                 # UNO Q tech specs (docs-content 1351b35): Cortex-A53 @ 2.0 GHz
A53_IPC = (0.45, 0.80)         # assumed range for CPython on the in-order A53
AARCH64_PER_X86 = 0.85         # instructions, aarch64 / x86-64 (issue #25's QEMU estimate)
SYSCALL_US = (1.0, 4.0)        # per syscall on the board (assumed)
DEFAULT_SCALE = 10
# safety keys counted in ticks and the longest time robot/config.py allows each (s)
TICK_BOUNDS_S = {"tilt_ticks": 1.0, "unresponsive_ticks": 1.0, "battery_ticks": 2.0, "imu_stale_ticks": 1.0,
                 "tracking_ticks": 1.0, "stuck_ticks": 2.0}


class _Teleop(threading.Thread):
    """A teleop client: walk forward, one command every ``period_s``."""

    def __init__(self, port: int, period_s: float):
        super().__init__(daemon=True)
        from ..teleop.client import Sender
        self.sender = Sender("127.0.0.1", port, sender="bench")
        self.period_s = period_s
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(self.period_s):
            try:
                self.sender.send(vx=0.3)
            except OSError:
                pass


def _yaml_edit(path: str, fn) -> None:
    import yaml
    with open(path) as f:
        raw = yaml.safe_load(f)
    fn(raw)
    with open(path, "w") as f:
        yaml.safe_dump(raw, f, sort_keys=False)


def replica_config(config, workdir: str, rate_hz: float, scale: float, teleop_port: int, fifo: int,
                   imu_socket: str) -> str:
    """The bench daemon's config (absolute paths, teleop on, overruns counted, IMU over the bridge) with
    its time base slowed by ``scale``; the sim-bus processes read it too (the sketch's batch period)."""
    from .daemon import _daemon_config
    path = _daemon_config(config, {}, workdir, rate_hz / scale, teleop_port, fifo, imu_socket=imu_socket)
    sample = config.imu.sample_rate_hz / scale
    if sample < 4 or sample != int(sample):
        raise BenchError(f"--scale {scale:g}: the IMU's FIFO rate {config.imu.sample_rate_hz} Hz / scale must be "
                         "a whole number of Hz, at least 4")

    def edit(raw):
        imu = raw.setdefault("imu", {})
        imu.update(sample_rate_hz=int(sample), bridge_period_ms=config.imu.bridge_period_ms * scale)
        safety = raw.setdefault("safety", {})
        safety["command_timeout_s"] = config.safety.command_timeout_s * scale
        # tick counts within the bounds the config allows at the replica's rate (at most 1-2 s): what a
        # check costs per tick does not depend on its count
        for key, seconds in TICK_BOUNDS_S.items():
            safety[key] = max(1, min(getattr(config.safety, key), int(seconds * rate_hz / scale)))
        # valgrind's address space is large; locking it changes no instruction of the daemon's
        raw.setdefault("control", {})["lock_memory"] = False
    _yaml_edit(path, edit)
    replica = os.path.join(workdir, "replica.yaml")
    os.replace(path, replica)
    return replica


def _with_ports(path: str, ports: dict, out: str) -> str:
    import yaml
    with open(path) as f:
        raw = yaml.safe_load(f)
    for name, port in ports.items():
        raw["buses"][name]["port"] = port
    with open(out, "w") as f:
        yaml.safe_dump(raw, f, sort_keys=False)
    return out


def _summary(text: str) -> dict:
    m = re.search(r"final state (\S+) after (\d+) ticks \(([\d.]+) s\), overruns (\d+)", text)
    if not m:
        return {}
    return {"final_state": m.group(1), "ticks": int(m.group(2)), "overruns": int(m.group(4))}


def _cachegrind_total(path: str) -> int:
    with open(path) as f:
        for line in f:
            if line.startswith(("summary:", "totals:")):   # cachegrind, callgrind
                return int(line.split()[1])
    raise BenchError(f"no summary line in {path}")


def _set_fifo(priority: int) -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        pass


def count_run(path: str, duration_s: float, log: bool, workdir: str, tool: str = "cachegrind",
              timeout_s: float = 900.0, fifo: int = 0, on_running=None) -> dict:
    """``spiderbot-rt run --duration`` under valgrind; the daemon process's instruction count."""
    out_dir = tempfile.mkdtemp(prefix="vg-", dir=workdir)
    if tool == "callgrind":
        vg = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_dir}/out.%p"]
    else:
        vg = ["valgrind", "--tool=cachegrind", "--cache-sim=no", "--branch-sim=no",
              f"--cachegrind-out-file={out_dir}/out.%p"]
    cmd = vg + [sys.executable, "-m", "spiderbot_rt.cli", "run", "--config", path, "--quiet", "--vx", "0.3",
                "--duration", f"{duration_s:g}", "--log-dir", os.path.join(workdir, "logs")] + \
        ([] if log else ["--no-log"])
    # one hash seed: the same dict and set layouts in both runs
    env = {**os.environ, "SPIDERBOT_STATE_DIR": tempfile.mkdtemp(prefix="state-", dir=workdir), "PYTHONHASHSEED": "0"}
    t0 = time.monotonic()
    # SCHED_FIFO from exec on (where permitted): a loaded machine then stretches no phase of the start-up
    # either, so the short and the long run spend the same time (and the threads' timed wake-ups) in it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=(lambda: _set_fifo(fifo)) if fifo > 0 else None)
    err_lines: list[str] = []
    started: list[int] = []

    def pump():
        for line in proc.stderr:
            err_lines.append(line)
            if "-> RUNNING" in line and on_running and not started:
                started.append(1)
                on_running()
    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        out = proc.stdout.read()
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise BenchError(f"the daemon under valgrind did not finish in {timeout_s:.0f} s") from None
    reader.join(timeout=10)
    err = "".join(err_lines)
    result = _summary(out)
    if not result:
        tail = " | ".join(line for line in err.strip().splitlines()[-4:])
        raise BenchError(f"the daemon under valgrind gave no summary (exit {proc.returncode}): {tail[-400:]}")
    out_file = os.path.join(out_dir, f"out.{proc.pid}")
    result.update(instructions=_cachegrind_total(out_file), wall_s=time.monotonic() - t0, profile=out_file,
                  warnings=[line for line in err.splitlines() if "WARNING" in line or "ERROR" in line][-5:])
    return result


def syscall_run(path: str, seconds: float, rate_hz: float, log: bool, workdir: str,
                startup_timeout_s: float = 90.0) -> dict:
    """The daemon natively in real time at its rate; ``strace -f -c`` on every thread of it for
    ``seconds`` once it walks (its child processes are not attached). Syscalls per tick of the window."""
    if not shutil.which("strace"):
        raise BenchError("strace is not installed (apt install strace): no syscall count")
    cmd = [sys.executable, "-m", "spiderbot_rt.cli", "run", "--config", path, "--quiet", "--vx", "0.3",
           "--log-dir", os.path.join(workdir, "logs")] + ([] if log else ["--no-log"])
    env = {**os.environ, "SPIDERBOT_STATE_DIR": tempfile.mkdtemp(prefix="state-", dir=workdir)}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    walking = threading.Event()

    def pump():
        for line in proc.stderr:
            if "-> RUNNING" in line:
                walking.set()
    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    out_file = os.path.join(workdir, f"strace-{proc.pid}.txt")
    try:
        deadline = time.monotonic() + startup_timeout_s
        while not walking.wait(0.2):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise BenchError("the daemon did not start walking (syscall run)")
        time.sleep(1.0)
        tids = os.listdir(f"/proc/{proc.pid}/task")
        st = subprocess.Popen(["strace", "-f", "-c", "-o", out_file, *sum((["-p", t] for t in tids), [])],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(0.5)  # attached
        t0 = time.monotonic()
        time.sleep(seconds)
        st.send_signal(signal.SIGINT)
        window = time.monotonic() - t0
        st.wait(timeout=30)
        proc.send_signal(signal.SIGINT)
        out = proc.stdout.read()   # stderr stays the pump's
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    calls = _strace_counts(out_file)
    summary = _summary(out)
    # ticks of the window: a missed deadline is a tick that did not run (the run's overruns, all of
    # them counted against the window: a lower bound on its ticks, so an upper bound per tick)
    ticks = max(1.0, window * rate_hz - (summary.get("overruns") or 0))
    return {"window_s": window, "ticks": ticks, "calls": calls, "total": sum(calls.values()),
            "per_tick": sum(calls.values()) / ticks,
            "per_tick_by_call": {k: v / ticks for k, v in sorted(calls.items(), key=lambda x: -x[1])},
            "overruns": summary.get("overruns"), "final_state": summary.get("final_state")}


def _strace_counts(path: str) -> dict:
    calls = {}
    with open(path) as f:
        for line in f:
            parts = line.split()
            # "% time  seconds  usecs/call  calls  [errors]  syscall"
            if len(parts) >= 5 and re.match(r"^[\d.]+$", parts[0]) and parts[-1] != "total":
                calls[parts[-1]] = int(parts[3])
    return calls


def a53_range(instructions_per_tick: float, syscalls_per_tick: float, rate_hz: float) -> dict:
    n = instructions_per_tick * AARCH64_PER_X86
    lo = n / (A53_IPC[1] * A53_HZ) + syscalls_per_tick * SYSCALL_US[0] * 1e-6
    hi = n / (A53_IPC[0] * A53_HZ) + syscalls_per_tick * SYSCALL_US[1] * 1e-6
    return {"ms_per_tick": (lo * 1e3, hi * 1e3), "pct_of_core": (lo * rate_hz * 100, hi * rate_hz * 100)}


def run(config, rate_hz: float = 50.0, scale: float = DEFAULT_SCALE, ticks: int = 300, repeat: int = 1,
        fifo: int = 50, logging_off: bool = True, syscall_seconds: float = 10.0, tool: str = "cachegrind") -> dict:
    from .daemon import _daemon_config, _free_udp_port, _port_of
    from .loop import PtyBuses
    if not shutil.which("valgrind"):
        raise BenchError("valgrind is not installed (apt install valgrind): no instruction count")
    if fifo > 0 and not _fifo_permitted(fifo):
        fifo = 0
    out = {"machine": machine(), "load_average_before": os.getloadavg(), "rate_hz": rate_hz, "scale": scale,
           "replica_rate_hz": rate_hz / scale, "ticks": ticks, "repeat": repeat, "sched_fifo": fifo, "tool": tool,
           "a53": {"hz": A53_HZ, "ipc": A53_IPC, "aarch64_per_x86": AARCH64_PER_X86, "syscall_us": SYSCALL_US}}
    cases = [("logging_on", True)] + ([("logging_off", False)] if logging_off else [])
    short_s = config.safety.standup_s + 2.0 * scale / 10 + 4.0   # through stand-up, a few RUNNING ticks
    long_s = short_s + ticks / (rate_hz / scale)
    with tempfile.TemporaryDirectory(prefix="spiderbot-insn-") as workdir:
        # the replica: the sim-bus processes read it too (the sketch's batch period)
        base = replica_config(config, workdir, rate_hz, scale, _free_udp_port(), fifo,
                              os.path.join(workdir, "arduino-router.sock"))
        buses = PtyBuses(base, list(config.buses), fifo + 10 if fifo > 0 else 0,
                         imu_socket=os.path.join(workdir, "arduino-router.sock"))
        try:
            if len(buses.ports) != len(config.buses) or not buses.imu_socket:
                raise BenchError("sim-bus did not serve every bus and the IMU bridge")
            path = _with_ports(base, buses.ports, os.path.join(workdir, "replica-daemon.yaml"))
            teleop_port = _port_of(path)
            for key, log in cases:
                pairs = []
                for _ in range(repeat):
                    pair = {}
                    for which, duration in (("short", short_s), ("long", long_s)):
                        # the teleop client starts with the walk: the same datagrams in both runs' start-up
                        tel = _Teleop(teleop_port, 0.05 * scale)
                        try:
                            pair[which] = count_run(path, duration, log, workdir, tool, fifo=max(0, fifo - 1),
                                                    on_running=tel.start)
                        finally:
                            tel.stop.set()
                    pairs.append(_per_tick(pair))
                out[key] = {"pairs": pairs, **_spread([p["instructions_per_tick"] for p in pairs])}
        finally:
            buses.close()
        # syscalls at the real rate, in real time, natively
        out["syscalls"] = {}
        buses = PtyBuses(config.path, list(config.buses), fifo + 10 if fifo > 0 else 0,
                         imu_socket=os.path.join(workdir, "arduino-router-rt.sock"))
        try:
            rt_dir = os.path.join(workdir, "rt")
            os.makedirs(rt_dir)
            path = _daemon_config(config, buses.ports, rt_dir, rate_hz, _free_udp_port(), fifo,
                                  imu_socket=buses.imu_socket)
            for key, log in cases:
                runs = []
                for _ in range(repeat):
                    tel = _Teleop(_port_of(path), 0.05)
                    tel.start()
                    try:
                        runs.append(syscall_run(path, syscall_seconds, rate_hz, log, rt_dir))
                    finally:
                        tel.stop.set()
                out["syscalls"][key] = {"runs": runs, **_spread([r["per_tick"] for r in runs])}
        finally:
            buses.close()
    out["load_average_after"] = os.getloadavg()
    on = out["logging_on"]["median"]
    out["a53_logging_on"] = a53_range(on, out["syscalls"]["logging_on"]["median"], rate_hz)
    if "logging_off" in out:
        out["a53_logging_off"] = a53_range(out["logging_off"]["median"], out["syscalls"]["logging_off"]["median"],
                                           rate_hz)
    return out


def _fifo_permitted(priority: int) -> bool:
    try:
        pid = os.fork()
    except OSError:
        return False
    if pid == 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            os._exit(0)
        except OSError:
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status) == 0


def _per_tick(pair: dict) -> dict:
    s, lg = pair["short"], pair["long"]
    for r in (s, lg):
        if r.get("final_state") in ("FAULT", "ESTOP"):
            raise BenchError(f"the counted daemon ended in {r['final_state']}: {'; '.join(r['warnings'])[-300:]}")
    dt = lg["ticks"] - s["ticks"]
    if dt <= 0:
        raise BenchError("the long run had no more ticks than the short one")
    return {"instructions_per_tick": (lg["instructions"] - s["instructions"]) / dt, "ticks": dt,
            "short": s, "long": lg, "overruns": lg["overruns"] - s["overruns"]}


def _spread(values: list[float]) -> dict:
    lo, hi = min(values), max(values)
    med = sorted(values)[len(values) // 2]
    return {"values": values, "median": med, "min": lo, "max": hi,
            "spread_pct": (hi - lo) / med * 100 if med else float("nan")}


def report(r: dict) -> str:
    M = 1e6
    lines = [f"bench instructions on {r['machine']}",
             f"  load average before {r['load_average_before'][0]:.2f}, after {r['load_average_after'][0]:.2f} "
             "(instruction counts do not depend on it; wall-clock figures would)",
             f"  method: valgrind --tool={r['tool']} on the daemon's process (emulators and the daemon's child "
             f"processes outside the count), long minus short run ({r['ticks']} ticks apart); the set-up of bench "
             f"daemon replicated at 1/{r['scale']:g} of its time base ({r['replica_rate_hz']:g} Hz loop, the "
             f"sketch's batches and the IMU's FIFO rate, teleop and its timeout slowed alike: each tick does a "
             f"{r['rate_hz']:g} Hz tick's work); "
             + (f"SCHED_FIFO {r['sched_fifo']}" if r["sched_fifo"] else "SCHED_OTHER (FIFO not permitted)")]
    for key, title in (("logging_on", "logging + teleop on"), ("logging_off", "logging off")):
        if key not in r:
            continue
        d = r[key]
        runs = ", ".join(f"{v / M:.3f}" for v in d["values"])
        ov = sum(p["overruns"] for p in d["pairs"])
        lines.append(f"  daemon alone, {title}: {d['median'] / M:.3f} M instructions per tick (x86-64; runs {runs} M, "
                     f"spread {d['spread_pct']:.2f} %; counted ticks overran {ov} times)")
        s = r["syscalls"][key]
        last = s["runs"][-1]
        top = ", ".join(f"{k} {v:.1f}" for k, v in list(last["per_tick_by_call"].items())[:8])
        ov = ", ".join(str(x.get("overruns")) for x in s["runs"])
        lines.append(f"    syscalls per tick: {s['median']:.1f} (strace -f -c on the daemon's threads, {r['rate_hz']:g} Hz "
                     f"real time, {last['window_s']:.0f} s; runs {', '.join(f'{v:.1f}' for v in s['values'])}; overruns "
                     f"{ov}, taken out of the window's ticks): {top}")
        a = r[f"a53_{key}"]
        lines.append(f"    Cortex-A53 @ {A53_HZ / 1e9:.1f} GHz (UNO Q tech specs), x{AARCH64_PER_X86} instructions for "
                     f"aarch64, IPC {A53_IPC[0]}-{A53_IPC[1]}, {SYSCALL_US[0]:g}-{SYSCALL_US[1]:g} us per syscall: "
                     f"{a['ms_per_tick'][0]:.2f}-{a['ms_per_tick'][1]:.2f} ms per tick, "
                     f"{a['pct_of_core'][0]:.0f}-{a['pct_of_core'][1]:.0f} % of one core at {r['rate_hz']:g} Hz")
    lines.append(f"  left out: the child processes (MCAP writer, teleop gate), the kernel's work, cache and memory "
                 f"stalls beyond the IPC range; counted {r['scale']:g}x too often per tick: idle wake-ups on fixed "
                 "timeouts (the teleop thread's 0.1 s select)")
    return "\n".join(lines)
