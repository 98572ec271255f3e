"""RealClock.parallel: branches really overlap, results keep their order, an error in any branch reaches
the caller after every branch has finished, and the workers are reused (no thread per call)."""

import threading
import time

import pytest

from spiderbot_rt.timebase import RealClock

pytestmark = pytest.mark.realtime   # RealClock's threads


def test_branches_overlap_and_keep_order():
    clock = RealClock()
    barrier = threading.Barrier(3, timeout=5)  # only passes if all three run at once

    def branch(i):
        barrier.wait()
        return i
    assert clock.parallel([lambda i=i: branch(i) for i in range(3)]) == [0, 1, 2]


def test_workers_are_reused_and_nesting_works():
    clock = RealClock()
    before = threading.active_count()
    for _ in range(50):
        assert clock.parallel([lambda: 1, lambda: clock.parallel([lambda: 2, lambda: 3])]) == [1, [2, 3]]
    assert threading.active_count() - before <= 2


def test_an_error_in_a_branch_is_raised_after_all_branches_finish():
    clock = RealClock()
    done = []

    def slow():
        time.sleep(0.05)
        done.append(True)

    def bad():
        raise ValueError("boom")
    with pytest.raises(ValueError, match="boom"):
        clock.parallel([lambda: None, bad, slow])
    assert done == [True]
    with pytest.raises(KeyError):
        clock.parallel([lambda: {}["x"], slow])
    assert clock.parallel([lambda: 4, lambda: 5]) == [4, 5]  # the workers survived


def test_short_branches_run_on_the_calling_thread_long_ones_in_parallel():
    clock = RealClock()
    me = threading.get_ident()

    def site(fns):  # one call site: the same code objects every call
        return clock.parallel(fns)
    cheap = [lambda: threading.get_ident(), lambda: threading.get_ident()]
    site(cheap)                           # first call: measured on threads
    assert site(cheap) == [me, me]        # then inline: no hand-off buys anything
    barrier = threading.Barrier(2, timeout=5)
    slow = [lambda: (time.sleep(0.005), barrier.wait()), lambda: (time.sleep(0.005), barrier.wait())]
    for _ in range(3):
        clock.parallel(slow)              # would deadlock on the barrier if run one after the other
