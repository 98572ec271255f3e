"""The daemon's main: build the runtime, wire teleop, logging and systemd notification around the loop,
run it, and always leave the servos without torque."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
import sys

from . import runtime
from .errors import SetupRefused, SpiderbotError
from .control.loop import Command, FixedCommand
from .service.process import install_signal_handlers, setup_realtime

log = logging.getLogger("spiderbot")


def robot_name(config, in_fleet: bool) -> str:
    """The name teleop datagrams must be addressed to: fleet.name in a fleet, else the config's robot."""
    return config.fleet.name if in_fleet else getattr(config, "robot", "spiderbot")


@dataclass(frozen=True)
class RunOptions:
    """How one daemon run goes, besides the robot description: what ``spiderbot-rt run`` sets from its
    options (the service uses the defaults)."""

    sim: bool = False                  # the simulated counterpart of the config's robot
    policy_path: str | None = None     # over policy.file
    duration: float | None = None      # seconds, then a graceful shutdown; None: until a stop request
    log_dir: str | None = None         # over logging.dir
    record: bool = True                # an MCAP log (logging.enabled too)
    fixed: tuple[float, float, float] = (0.0, 0.0, 0.0)   # forward, left, turn when no teleop command
    teleop: bool = True                # the UDP teleop server (teleop.enabled too)
    fleet: bool = True                 # the Zenoh fleet link (fleet.enabled too)
    status: object = None              # a TickObserver for the terminal's status line
    clock: object = None               # None: the real clock; a SimClock: run --clock sim
    notifier: object = None            # None: sd_notify (a no-op outside systemd)
    inject: object = None              # a parsed fault scenario for the simulator (sim.scenario)
    latch_file: str | None = None      # where the state store lives (default: the state directory)
    live: tuple[str, int] | None = None   # (host, port) of the Foxglove live view
    watchdog: bool = True              # the loop-independent watchdog (real clock only)


def run(config, options: RunOptions = RunOptions()) -> dict:
    """Run the daemon. The summary's ``ended`` says how the run ended
    (clean, fault, estop), ``torque_off_verified`` whether the final torque off read back off on every
    servo; ``control.loop.exit_code`` maps them to the process exit code.

    ``clock``: a simulated one (``run --sim --clock sim``) runs the same loop, supervisor and recorder
    as fast as the CPU allows: no teleop, fleet or live view (they live in wall time), no real-time
    set-up, and a recorder that waits for its writer instead of dropping (``Recorder(lossless=True)``)."""
    # on a terminal the live status line is redrawn in place: each log line first clears it
    prefix = "\r\x1b[K" if sys.stderr.isatty() else ""
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=prefix + "%(levelname)s %(name)s: %(message)s")
    from .service.notify import SdNotifier
    from .timebase import RealClock
    import time
    wall0 = time.monotonic()
    o = options
    sim, policy_path, duration, log_dir, fixed, inject, latch_file = \
        o.sim, o.policy_path, o.duration, o.log_dir, o.fixed, o.inject, o.latch_file
    teleop, fleet, live, status = o.teleop, o.fleet, o.live, o.status
    clock = o.clock or RealClock()
    if clock.simulated:   # wall-time edges would see a session that runs many times faster than they do
        teleop = fleet = False
        if live is not None:
            raise SetupRefused("--live streams in wall time: not with a simulated clock (--clock sim)")
    notifier = o.notifier or SdNotifier()  # a no-op outside systemd
    commands = FixedCommand(Command(*fixed, source="cli"))
    server = None
    if teleop and config.teleop.enabled:
        from .teleop.server import TeleopServer
        in_fleet = bool(fleet and config.fleet.enabled)
        server = TeleopServer(config.teleop, config.safety.command_timeout_s, fallback=commands,
                              clock_ns=clock.now_ns, state_dir=config.resolve(config.teleop.state_dir) or None,
                              robot=robot_name(config, in_fleet), fleet=in_fleet)
        server.start()
        commands = server
    link = None
    if fleet and config.fleet.enabled:  # fleet commands go through the same teleop validation
        from .fleet.link import attach
        try:
            link, commands = attach(config, server, commands, clock.now_ns)
        except BaseException:
            if server:
                server.stop()
            raise
    recorder = None
    if o.record and config.logging.enabled:
        from .logs.recorder import Recorder
        recorder = Recorder(config, log_dir or config.resolve(config.logging.dir),
                            **({"clock_ns": clock.now_ns, "lossless": True} if clock.simulated else {}))
    if live is not None:  # (host, port): the Foxglove WebSocket live view, bound before the robot starts
        from .live.server import LiveServer
        from .logs.recorder import writer_cpus
        # the view's process off the CPUs the loop will pin itself to, like the log writer
        live = LiveServer(*live, cpus=writer_cpus(config.control.cpu_affinity), joint_names=tuple(config.joints))
        live.listen()
    rt = None
    dog = None
    crashed = False
    try:
        rt = runtime.build(config, sim=sim, clock=clock, policy_path=policy_path, commands=commands,
                           recorder=recorder, notifier=notifier, observers=[server, status, link, live],
                           latch_file=latch_file, scenario=[str(f) for f in inject] if inject else None)
        outside = rt.policy.contract.command_map.outside(*fixed)
        if outside:   # a fixed command the policy was never trained on: refused, not silently clamped
            refusal = SetupRefused(f"--vx/--vy/--wz: {outside}")
            refusal.before_start = True   # nothing has moved: a start-up refusal like any other
            raise refusal
        if inject:
            from .sim.scenario import apply as apply_scenario
            apply_scenario(rt, inject)
        if recorder:
            recorder.start(rt)
        # a simulated clock has no deadlines to keep: SCHED_FIFO would only starve the machine
        for w in ([] if clock.simulated else
                  setup_realtime(config.control.realtime_priority, config.control.cpu_affinity,
                                 config.control.lock_memory and not sim,
                                 None if sim else config.control.cpu_wakeup_latency_us)):
            log.warning("%s", w)
        for w in config.safety.triggers_off:
            log.warning("%s", w)
        install_signal_handlers(rt.loop)
        if o.watchdog and isinstance(rt.clock, RealClock):
            # a thread of its own: torque off when the loop's thread cannot (control/watchdog.py)
            from .control.watchdog import LoopWatchdog, chain_signals, watchdog_timeout_s
            dog = LoopWatchdog(rt.loop, timeout_s=watchdog_timeout_s(rt.config),
                               shutdown_s=rt.config.safety.shutdown_s, retries=rt.config.safety.torque_retries,
                               notifier=notifier)
            rt.loop.observers.add(dog)
            chain_signals(dog)
            dog.start()
        rt.loop.run(duration)
    except Exception as e:
        crashed = True
        if (rt is None or isinstance(e, SetupRefused) or getattr(e, "before_start", False)) \
                and isinstance(e, SpiderbotError):
            raise  # a start-up refusal (the state directory too): nothing moved; the CLI prints one line
        log.exception("the control loop crashed; torque is off")
        raise
    finally:
        if dog:
            dog.close()
        summary = rt.loop.summary() if rt else {"final_state": "INIT", "ticks": 0}
        summary["crashed"] = crashed
        if rt and summary.get("latched"):
            summary["to_clear"] = rt.loop.supervisor.latch.how_to_clear()
        summary["clock"] = "sim" if clock.simulated else "real"
        summary["wall_s"] = time.monotonic() - wall0
        if rt:
            summary["buses"] = rt.robot.bus_stats()   # the bus driver's counters (bytes, drives, time)
        if recorder:
            summary["log"] = recorder.close()
        if link:
            link.close()
        if server:
            summary["teleop"] = server.stop()
        if live:
            live.close()  # the loop's on_stop closed it already, unless the robot never started
        if rt:
            rt.close()
        summary["next_steps"] = next_steps(summary, config, rt.simulated if rt else bool(sim),
                                           rt.loop.supervisor.latch if rt else None)
    return summary


def next_steps(s: dict, config, simulated: bool, store=None) -> str | None:
    """The one line a latched run ends with, built here from the summary alone: the exact commands
    (pasteable: quoted, no backticks a shell would run) to inspect it and to reset or clear it; the reset and
    clear commands are the state store's own (``control.persist.commands_for``). None when not latched."""
    import shlex
    if not s.get("latched"):
        return None
    from .robot.config import default_config_path
    path = getattr(config, "path", None)
    cfg = ["--config", os.path.abspath(path)] if path and os.path.realpath(path) != os.path.realpath(
        default_config_path()) else []
    sim = ["--sim"] if simulated else []
    exe = "spiderbot-rt"
    inspect = ([shlex.join([exe, "replay", "info", s["log"]])] if s.get("log") else []) + \
        [shlex.join([exe, "safety", "latch", *sim, *cfg])]
    reset = getattr(store, "reset_command", None) or shlex.join([exe, "teleop", *cfg, "send", "--reset"])
    clear = getattr(store, "clear_command", None) or shlex.join([exe, "safety", "latch", "--clear", *sim, *cfg])
    return (f"latched in {s.get('final_state', 'FAULT')}: inspect with {' and '.join(inspect)}; once the cause "
            f"is fixed, reset a running daemon with {reset} or, with the daemon stopped, clear the latch with {clear}")


def format_summary(s: dict) -> str:
    lines = [f"final state {s['final_state']} after {s.get('ticks', 0)} ticks"
             f" ({s.get('seconds', 0):.1f} s), overruns {s.get('overruns', 0)}"]
    if "lateness_ms_p50" in s:
        lines.append(f"lateness p50 {s['lateness_ms_p50']:.3f} ms, p99 {s['lateness_ms_p99']:.3f} ms; "
                     f"tick work p50 {s['work_ms_p50']:.3f} ms, p99 {s['work_ms_p99']:.3f} ms")
        lines.append("phases p50 (ms): " + ", ".join(f"{k} {v:.3f}" for k, v in s["phase_ms_p50"].items()))
    if s.get("clock") == "sim":
        lines.append(f"simulated clock: {s.get('seconds', 0):.1f} s simulated in {s.get('wall_s', 0):.1f} s of wall time")
    if s.get("policy"):
        p = s["policy"]
        rate = f"{p['rate_hz']:g} Hz ({p['rate_source']})" if p.get("rate_hz") else "rate not declared"
        lines.append(f"policy: trained at {rate}; {p['command']}")
    for t in s.get("transitions", []):
        lines.append(f"  tick {t[0]:6d}: {t[1]} -> {t[2]} ({t[3]})")
    if s.get("faults"):
        lines.append("faults: " + "; ".join(s["faults"]))
    if s.get("torque_off_verified") is False:
        lines.append("final torque off NOT verified (exit 6): " + "; ".join(s.get("torque_off_problems", [])))
    if s.get("teleop"):
        t = s["teleop"]
        lines.append(f"teleop: {t['received']} datagrams, {t['accepted']} accepted, rejected: "
                     + (", ".join(f"{k} {v}" for k, v in t["rejects"].items()) or "none"))
    if s.get("log"):
        lines.append(f"log: {s['log']}")
    if s.get("next_steps"):   # the latched run's one line (to_clear, the store's sentence, stays in --json)
        lines.append(s["next_steps"])
    elif s.get("to_clear"):
        lines.append(f"latched ({s.get('ended', 'fault').upper()}). {s['to_clear']}")
    return "\n".join(lines)


def replay_sim(config, path: str, *, start_offset_s: float = 0.0, rate: float = 1.0, realtime: bool = False,
               record_dir: str | None = None, progress=None) -> dict:
    """``replay sim``: the simulated robot driven by the log at ``path`` through the real loop (see
    ``logs.replay_sim``); the summary carries the replayed e-stops and resets."""
    from .logs.recorder import Recorder
    from .logs.replay import LogError
    from .logs.replay_sim import LoggedCommands, ScaledClock
    from .timebase import Clock, RealClock, SimClock
    if rate <= 0:
        raise LogError(f"--rate {rate}: playback speed must be > 0")
    source = LoggedCommands(path, start_offset_s, progress, config.control.rate_hz)
    clock: Clock = (ScaledClock(rate) if rate != 1.0 else RealClock()) if realtime else SimClock()
    # on the simulated clock the replay runs as fast as the CPU allows: its recorder waits for its writer
    # rather than drop, so the replayed log is complete and the same every time
    recorder = Recorder(config, record_dir, clock_ns=clock.now_ns, lossless=clock.simulated) if record_dir else None
    rt = runtime.build(config, sim=True, clock=clock, commands=source, recorder=recorder)
    source.loop = rt.loop
    try:
        if recorder:
            recorder.start(rt)
        rt.loop.run(duration_s=source.duration_s)
    finally:
        out = rt.loop.summary()
        out["replayed_estops"], out["replayed_resets"] = source.estops, source.resets
        if recorder:
            out["log"] = recorder.close()
        rt.close()
    return out
