"""The loop watchdog: a thread of its own that turns torque off when the control loop's thread cannot.

The loop's own safety (triggers, the supervisor's table, the stop request a signal handler sets) all
runs on the loop's thread. When that thread is blocked (a driver call that never returns, a deadlock,
a stall) nothing of it runs: a signal handler only sets a flag, and torque stays on. This watchdog
watches from outside:

* **ticks**: once the loop has completed its first tick, no tick completing for ``timeout_s``
  (``safety.watchdog_periods`` control periods, default 12: 0.24 s at 50 Hz) fires it;
* **stops**: a SIGINT/SIGTERM not honoured within ``safety.shutdown_s`` + ``stop_grace_s`` (the
  shutdown ramp, then the final torque off) fires it, whether or not ticks still complete;
* **latched and the end**: in FAULT or ESTOP, while the loop's thread is in a verified torque-off round
  of its own (``loop.torque_off_in_progress``: a SHUTDOWN row's, ``run()``'s final one, in any state),
  and once the loop has left its tick loop (an EXIT), the loop's own thread is turning torque off
  (broadcast first, then verified rounds that take up to ~1 s with every servo silent): its ticks and
  the final torque off get ``latched_s`` (2 s) instead.

Firing, once: (1) the loop's buses are **fenced**: their send and read are replaced by a wait that never
returns, so a loop thread that wakes up (or the next request of an exchange in flight) can never put a
goal position or a torque-on on the wire after this; (2) a **shadow** ``Robot`` with bus objects of its
own, over the same open ports, broadcasts torque off on every bus, reads every servo back and repeats
unicast for those still on (``Robot.deactivate``, the same verified path as every other exit), in a
helper thread bounded by ``takeover_s``; (3) the latch (FAULT, the cause naming where the loop's thread
is stuck) is written, with a lock timeout; the session marker stays, so the next start also knows the
run was unclean; (4) one line on stderr (written with ``os.write``: the loop's thread may hold the
logging lock) and the process exits with ``WATCHDOG_EXIT`` (5), or ``UNVERIFIED_EXIT`` (6) when its
torque off did not read back off on every servo (as on every exit path: 6 outranks how the run ended).

Why the same port and not a second file descriptor: a real adapter is opened exclusively (TIOCEXCL), so
a second ``open`` fails, and ``dup`` would share the file description anyway. Why no lock held around the
loop's I/O: a thread blocked inside the driver would hold it, and the watchdog could never take it. The
same port used from a second thread is sound here: the shadow bus drains whatever the line still holds
before its first request, the loop's in-flight exchange parks at its next send, wait or read (each step
uses the bus's line as it is then, and the fd poll path checks the fence before it reads), so at worst a
read already under way swallows one read-back reply (the read-back retries cover it), and a half-duplex collision with a reply still on the wire costs a frame
that the read-back sees and the unicast rounds repeat. A loop thread blocked inside a ``write`` of the
same tty (the adapter hung with its buffer full) would block the shadow's write too: the helper thread
is then abandoned after ``takeover_s`` and the exit says torque off is unverified; systemd's
ExecStopPost (``servo torque off --all``) tries again from a new process.

Limits: the watchdog is a Python thread, so it needs the GIL; a C extension that hangs holding it
stops every thread (systemd's WatchdogSec, which the loop pings only on time, and ExecStopPost cover
that). Under SCHED_FIFO it runs one priority above the loop's, on the same CPUs, so a spinning loop
thread cannot starve it. It is armed by ``daemon.run`` (the real clock); tests on the simulated clock
drive the loop without it.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
import traceback

log = logging.getLogger("spiderbot.watchdog")

WATCHDOG_EXIT = 5          # the process exit code when the watchdog ended the run
UNVERIFIED_EXIT = 6        # ... and its torque off did not read back off (loop.EXIT_CODES["torque_unverified"])
DEFAULT_PERIODS = 12       # ~0.25 s at 50 Hz


class LoopWatchdog:
    """Watches a ``ControlLoop`` from its own thread. An observer of the loop (``on_tick`` is its
    heartbeat, ``on_stop`` its all-clear: the final torque off is done); ``stop_requested()`` from the
    signal handler; ``start()`` / ``close()``."""

    def __init__(self, loop, *, timeout_s: float, shutdown_s: float, stop_grace_s: float | None = None,
                 latched_s: float = 2.0, takeover_s: float = 1.0, retries: int = 3, exit_fn=os._exit,
                 notifier=None):
        self.loop = loop
        self.robot = loop.robot
        self.timeout_s = float(timeout_s)
        self.shutdown_s = float(shutdown_s)
        self.stop_grace_s = max(0.5, 2 * self.timeout_s) if stop_grace_s is None else float(stop_grace_s)
        self.takeover_s = float(takeover_s)
        # latched (FAULT/ESTOP) or after the tick loop: the loop's own thread is turning torque off (the
        # broadcast first); with silent servos its verified rounds take up to ~1 s of retries
        self.latched_s = max(float(latched_s), self.stop_grace_s)
        self.retries = retries
        self.exit_fn = exit_fn
        self.notifier = notifier
        self.fired: str | None = None          # why it fired (None: it did not)
        self.torque_problems: list[str] | None = None
        self.latch_problem: str | None = None
        self.fired_at: float | None = None     # time.monotonic() of the firing, and of torque off done
        self.torque_off_at: float | None = None
        self._last_beat: float | None = None
        self._loop_thread: int | None = None
        self._stop_t: float | None = None
        self._exit_t: float | None = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._interval = max(0.005, min(0.05, self.timeout_s / 5))
        self._priority: int | None = None
        self._starved = False

    # -- the loop's side (observer) and the signal path -------------------------------------------------
    def on_start(self, session) -> None:
        pass

    def on_tick(self, record) -> None:
        self._last_beat = time.monotonic()
        if self._loop_thread is None:
            self._loop_thread = threading.get_ident()

    def on_stop(self, summary) -> None:
        self._done.set()   # the final torque off is done: nothing left to watch

    def stop_requested(self) -> None:
        """A SIGINT/SIGTERM arrived (safe in a signal handler: one assignment)."""
        if self._stop_t is None:
            self._stop_t = time.monotonic()

    # -- the watching thread ------------------------------------------------------------------------------
    def start(self) -> "LoopWatchdog":
        try:   # under SCHED_FIFO: one above the loop's priority, or a spinning loop starves this thread
            if os.sched_getscheduler(0) == os.SCHED_FIFO:
                self._priority = min(99, os.sched_getparam(0).sched_priority + 1)
        except (AttributeError, OSError):
            pass
        self._thread = threading.Thread(target=self._run, name="sb-watchdog", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._done.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=self.takeover_s + 2.0)

    def _run(self) -> None:
        if self._priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._priority))
            except (AttributeError, OSError):
                pass
        expected = time.monotonic() + self._interval
        while not self._done.wait(max(0.0, expected - time.monotonic())):
            now = time.monotonic()
            why = self.round(now, now - expected)
            expected = now + self._interval
            if why:
                self.fire(why)
                return

    def round(self, now: float, late_s: float) -> str | None:
        """One look. When this thread itself woke more than half the timeout late, the whole process was
        starved (an overloaded machine, a suspended VM), not the loop's thread blocked: the loop gets one
        more interval to complete a tick before the gap counts (never two such rounds in a row)."""
        if late_s > self.timeout_s / 2 and not self._starved:
            self._starved = True
            return None
        self._starved = False
        return self.check(now)

    def check(self, now: float) -> str | None:
        """Why the watchdog must fire now, or None."""
        if self._stop_t is not None and now - self._stop_t > self.shutdown_s + self.stop_grace_s:
            return (f"a stop request was not honoured within {self.shutdown_s + self.stop_grace_s:.2f} s "
                    f"(safety.shutdown_s {self.shutdown_s:g} s + {self.stop_grace_s:g} s for the final torque off)")
        if self._last_beat is None:
            return None   # not ticking yet: the start-up has torque off (verified at START)
        if getattr(self.loop, "exiting", False):
            if self._exit_t is None:
                self._exit_t = now
            if now - self._exit_t > self.latched_s:
                return f"the final torque off did not finish within {self.latched_s:g} s"
            return None
        state = getattr(getattr(self.loop, "state", None), "value", "")
        # latched, or the loop's thread in its own verified torque off (a SHUTDOWN row's, the final one)
        latched = state in ("FAULT", "ESTOP")
        off = getattr(self.loop, "torque_off_in_progress", False)
        limit = self.latched_s if latched or off else self.timeout_s
        if now - self._last_beat > limit:
            why = " while latched" if latched else " while turning torque off" if off else ""
            return f"no control tick completed for {(now - self._last_beat) * 1000:.0f} ms " \
                   f"(limit {limit * 1000:.0f} ms{why})"
        return None

    # -- taking over -----------------------------------------------------------------------------------
    def where(self) -> str:
        """Where the loop's thread is now (its innermost frame in this package)."""
        frames = sys._current_frames()
        return _frame_text(frames.get(self._loop_thread or threading.main_thread().ident))

    def fence(self) -> None:
        """The loop's buses can no longer send or read: whatever its thread does next waits for ever."""
        for bus in self.robot.buses.values():
            bus.fence()

    def _shadow_torque_off(self) -> list[str]:
        """Torque off, verified, on bus objects of its own over the loop's open ports."""
        from ..feetech.bus import FeetechBus
        from ..robot.hardware import Robot
        shadow = Robot(self.robot.config, self.robot.clock)
        for name, bus in self.robot.buses.items():
            own = FeetechBus(bus.port, bus.servos, name=bus.name, retries=bus.retries,
                             reply_allowance_s=bus.reply_allowance_s)
            own.stale = True   # the loop's exchange may have left replies on the line: drain first
            shadow.buses[name] = own
        return shadow.deactivate(self.retries)

    def fire(self, why: str) -> None:
        if self.fired:
            return
        self.fired = why
        self.fired_at = time.monotonic()
        where = self.where()
        _say(f"watchdog: {why}; the loop's thread is at {where}: taking the buses, torque off")
        self.fence()
        time.sleep(0.005)   # replies of an exchange in flight end on the wire before the broadcast
        result: list = []
        helper = threading.Thread(target=lambda: result.append(self._guarded(self._shadow_torque_off)),
                                  name="sb-takeover", daemon=True)
        helper.start()
        helper.join(self.takeover_s)
        if result and isinstance(result[0], list):
            self.torque_problems = result[0]
        else:
            why_not = result[0] if result else f"did not finish within {self.takeover_s:g} s (a bus write blocked?)"
            self.torque_problems = [f"torque off by the watchdog: {why_not}"]
        self.torque_off_at = time.monotonic()
        cause = f"watchdog: {why} (loop thread at {where})"
        store = self.loop.supervisor.latch
        state = self.loop.supervisor.state
        from .safety import State
        latched_as = State.ESTOP if state == State.ESTOP else State.FAULT
        self.latch_problem = store.save(latched_as, [*list(self.loop.supervisor.causes), cause], timeout_s=1.0)
        verified = "verified on every servo" if not self.torque_problems else \
            "NOT verified: " + "; ".join(self.torque_problems)
        latch = f"{latched_as.value} latched in {store.path}" if not self.latch_problem else \
            f"latch not written ({self.latch_problem}); the session marker makes the next start latched"
        # an unverified torque off outranks how the run ended, here as on every exit path: a servo may
        # still hold torque
        code = UNVERIFIED_EXIT if self.torque_problems else WATCHDOG_EXIT
        _say(f"watchdog: torque off {verified}; {latch}; exit {code}. {store.how_to_clear()}")
        if self.notifier is not None:
            try:
                self.notifier.status(f"watchdog: {why}")
            except Exception:
                pass
        self.exit_fn(code)

    @staticmethod
    def _guarded(fn):
        try:
            return fn()
        except BaseException as e:   # whatever the ports raise: reported, never a silent end
            return f"{type(e).__name__}: {e}"


def _frame_text(frame) -> str:
    if frame is None:
        return "(no such thread)"
    stack = traceback.extract_stack(frame)
    ours = [f for f in stack if f"{os.sep}spiderbot_rt{os.sep}" in f.filename] or stack
    f = ours[-1]
    return f"{f.filename.split(f'{os.sep}spiderbot_rt{os.sep}')[-1]}:{f.lineno} in {f.name}"


def chain_signals(dog: LoopWatchdog) -> None:
    """SIGINT/SIGTERM also tell the watchdog (which then holds the loop to the stop's deadline), before
    the handler already installed (the loop's stop request)."""
    import signal
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous = signal.getsignal(sig)

        def handler(signum, frame, previous=previous):
            dog.stop_requested()
            if callable(previous):
                previous(signum, frame)
        signal.signal(sig, handler)


def _say(line: str) -> None:
    try:
        os.write(2, (line + "\n").encode("utf-8", "replace"))
    except OSError:
        pass


def watchdog_timeout_s(config) -> float:
    return config.safety.watchdog_periods / config.control.rate_hz
