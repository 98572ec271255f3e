"""Clocks in integer nanoseconds.

Everything that waits or timestamps takes a clock, so the same code runs in real time on the robot and
on a simulated clock in tests and in ``run --sim --clock sim`` (``Clock.simulated`` says which). The
servo buses wait on the clock through the bus driver (``feetech.bus.drive``), not through threads.
``parallel`` runs independent I/O branches (the two servo buses) at the
same time: real threads on the real clock; on the simulated clock each branch gets its own time line
that starts at "now", and the clock then jumps to the latest branch end, which is exactly what two
buses driven in parallel cost.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Sequence, TypeVar

T = TypeVar("T")

NS_PER_S = 1_000_000_000


def reduce_timer_slack(ns: int = 1000) -> bool:
    """Linux rounds a SCHED_OTHER thread's sleeps up by its timer slack (50 us by default); a control
    loop and a bus emulator want wake-ups on time. Per thread and inherited by threads created later,
    so call it before starting any. Returns False where it is not available."""
    try:
        import ctypes
        return ctypes.CDLL(None, use_errno=True).prctl(29, ns, 0, 0, 0) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


class Clock:
    """Interface: a monotonic clock that can sleep and run branches in parallel."""

    simulated = False   # True: time moves only when something sleeps (no relation to the wall clock)

    def now_ns(self) -> int:
        raise NotImplementedError

    def sleep_until_ns(self, t_ns: int) -> None:
        raise NotImplementedError

    def sleep_ns(self, dt_ns: int) -> None:
        if dt_ns > 0:
            self.sleep_until_ns(self.now_ns() + dt_ns)

    def parallel(self, fns: Sequence[Callable[[], T]]) -> list[T]:
        raise NotImplementedError


def name_os_thread(name: str) -> None:
    """Give the calling thread its name in the kernel too (``/proc/PID/task/TID/comm``, top -H, perf),
    so per-thread CPU can be told apart from outside. Linux only; a no-op elsewhere."""
    try:
        with open(f"/proc/self/task/{threading.get_native_id()}/comm", "w") as f:
            f.write(name[:15])
    except OSError:
        pass


class _Branch(threading.Thread):
    """A persistent worker for ``RealClock.parallel``: one function at a time, handed over through two
    locks used as semaphores (C-level acquire/release, no Future, no queue, no Condition)."""

    def __init__(self, name: str, idle: list):
        super().__init__(name=name, daemon=True)
        self._idle = idle
        self._go = threading.Lock()
        self._go.acquire()
        self._done = threading.Lock()
        self._done.acquire()
        self._fn = None
        self.ns = 0  # how long the last function took
        self._result = None
        self._error: BaseException | None = None
        self.start()

    def run(self) -> None:
        name_os_thread(self.name)
        while True:
            self._go.acquire()
            t = time.monotonic_ns()
            try:
                self._result, self._error = self._fn(), None
            except BaseException as e:  # re-raised on the calling thread
                self._result, self._error = None, e
            self._fn = None
            self.ns = time.monotonic_ns() - t
            self._done.release()

    def submit(self, fn) -> None:
        self._fn = fn
        self._go.release()

    def result(self):
        """(the function's result, how long it ran in ns); re-raises its exception."""
        self._done.acquire()
        result, error, ns = self._result, self._error, self.ns
        self._result = self._error = None
        self._idle.append(self)  # reusable from here on; list.append/pop are atomic under the GIL
        if error is not None:
            raise error
        return result, ns


class RealClock(Clock):
    """CLOCK_MONOTONIC. ``time.sleep`` uses clock_nanosleep with an absolute deadline on Linux."""

    # Branches that took less than this last time run one after the other on the calling thread: a
    # hand-off (two wake-ups, the GIL passed twice) costs more than it could save. Two sync writes
    # (no reply to wait for) are such a case; reads that wait for servos are not.
    INLINE_BELOW_NS = 200_000

    def __init__(self) -> None:
        self._idle: list[_Branch] = []
        self._count = 0
        self._longest: dict[tuple, int] = {}  # per call site: the longest branch of its last call, ns

    # the builtin itself: called ~16 times a tick, a Python frame around it costs more than the call
    now_ns = staticmethod(time.monotonic_ns)

    def sleep_until_ns(self, t_ns: int) -> None:
        dt = t_ns - time.monotonic_ns()
        if dt > 0:
            time.sleep(dt / NS_PER_S)

    def _branch(self) -> _Branch:
        try:
            return self._idle.pop()
        except IndexError:
            self._count += 1
            return _Branch(f"bus-io-{self._count}", self._idle)

    def parallel(self, fns: Sequence[Callable[[], T]]) -> list[T]:
        if len(fns) <= 1:
            return [fn() for fn in fns]
        site = tuple(getattr(fn, "__code__", fn) for fn in fns)  # lambdas of one call site share code
        longest = self._longest.get(site)
        if len(self._longest) > 256:  # call sites that pass fresh callables (partials) every time
            self._longest.clear()
        if longest is not None and longest < self.INLINE_BELOW_NS:
            results, longest, error = [], 0, None
            for fn in fns:  # like the threaded path: every branch runs, the first error is raised
                t = time.monotonic_ns()
                try:
                    results.append(fn())
                except BaseException as e:
                    error = error or e
                longest = max(longest, time.monotonic_ns() - t)
            self._longest[site] = longest  # grown slow (a blocked write): threads again next time
            if error is not None:
                raise error
            return results
        results, self._longest[site] = self._threaded(fns)
        return results

    def _threaded(self, fns: Sequence[Callable[[], T]]) -> tuple[list[T], int]:
        # The first branch runs on the calling thread: one hand-off per extra branch. Workers persist
        # (as many as the deepest nesting needs, two for the loop) and are reused, never re-created.
        workers = [self._branch() for _ in fns[1:]]
        for w, fn in zip(workers, fns[1:]):
            w.submit(fn)
        t = time.monotonic_ns()
        try:
            first = fns[0]()
        finally:
            longest = time.monotonic_ns() - t
            rest = []
            error = None
            for w in workers:  # always collect every branch, so none is left running or lost
                try:
                    value, ns = w.result()
                    rest.append(value)
                    longest = max(longest, ns)
                except BaseException as e:
                    error = error or e
        if error is not None:
            raise error
        return [first] + rest, longest


class SimClock(Clock):
    """A simulated clock: time moves only when something sleeps. Deterministic and instant."""

    simulated = True

    def __init__(self, start_ns: int = 0) -> None:
        self._now = start_ns
        self._local = threading.local()
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        branch = getattr(self._local, "t", None)
        return self._now if branch is None else branch

    def sleep_until_ns(self, t_ns: int) -> None:
        if getattr(self._local, "t", None) is not None:
            if t_ns > self._local.t:
                self._local.t = t_ns
            return
        with self._lock:
            if t_ns > self._now:
                self._now = t_ns

    def advance_ns(self, dt_ns: int) -> None:
        self.sleep_ns(dt_ns)

    def parallel(self, fns: Sequence[Callable[[], T]]) -> list[T]:
        start = self.now_ns()
        outer = getattr(self._local, "t", None)
        results: list[T] = []
        ends: list[int] = []
        for fn in fns:  # sequential execution, parallel time lines
            self._local.t = start
            try:
                results.append(fn())
            finally:
                ends.append(self._local.t)
                self._local.t = outer
        end = max(ends, default=start)
        self.sleep_until_ns(end)
        return results
