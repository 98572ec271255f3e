"""``bench instructions``: the replica's time base, the per-tick arithmetic, the strace summary parser and
the A53 conversion. (The valgrind runs themselves take minutes: the benchmark reports, it is not run here.)"""

import math

import pytest
import yaml

from spiderbot_rt.bench import instructions as b
from spiderbot_rt.bench.common import BenchError
from spiderbot_rt.robot.config import load_config
from spiderbot_rt.sim.world import SimWorld
from spiderbot_rt.timebase import SimClock

STRACE = """% time     seconds  usecs/call     calls    errors syscall
------ ----------- ----------- --------- --------- ----------------
 40.10    0.010000          10      1000           read
 30.00    0.008000           8      1000           poll
 20.00    0.005000           5       500        20 ioctl
------ ----------- ----------- --------- --------- ----------------
100.00    0.023000          10      2500        20 total
"""


def test_strace_summary_parsed_with_and_without_errors(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text(STRACE)
    assert b._strace_counts(str(p)) == {"read": 1000, "poll": 1000, "ioctl": 500}


def test_replica_slows_every_input_by_the_scale(config, tmp_path):
    path = b.replica_config(config, str(tmp_path), 50.0, 10, 45678, 50, str(tmp_path / "r.sock"))
    raw = yaml.safe_load(open(path))
    assert raw["control"]["rate_hz"] == 5.0
    assert raw["imu"]["sample_rate_hz"] == config.imu.sample_rate_hz // 10
    assert raw["imu"]["bridge_period_ms"] == config.imu.bridge_period_ms * 10
    assert raw["safety"]["command_timeout_s"] == config.safety.command_timeout_s * 10
    assert raw["imu"]["transport"] == "bridge" and raw["teleop"]["port"] == 45678
    replica = load_config(path)  # a valid config
    # frames per batch and batches per tick as at the real rate
    frames = lambda c: c.imu.sample_rate_hz * c.imu.bridge_period_ms / 1000  # noqa: E731
    assert frames(replica) == frames(config)
    assert replica.imu.bridge_period_ms / 1000 * replica.control.rate_hz == \
        config.imu.bridge_period_ms / 1000 * config.control.rate_hz
    # the simulated sketch (in sim-bus) pushes at the replica's period
    world = SimWorld(replica, SimClock(), register=False)
    try:
        assert world.router.period_ns == int(replica.imu.bridge_period_ms * 1e6)
    finally:
        world.close()


def test_replica_refuses_a_fifo_rate_that_does_not_divide(config, tmp_path):
    with pytest.raises(BenchError, match="FIFO rate"):
        b.replica_config(config, str(tmp_path), 50.0, 7, 45678, 0, str(tmp_path / "r.sock"))


def test_per_tick_is_long_minus_short():
    pair = {"short": {"final_state": "SHUTDOWN", "ticks": 50, "overruns": 1, "instructions": 1_000_000_000},
            "long": {"final_state": "SHUTDOWN", "ticks": 150, "overruns": 1, "instructions": 1_250_000_000}}
    r = b._per_tick(pair)
    assert r["instructions_per_tick"] == 2_500_000 and r["ticks"] == 100 and r["overruns"] == 0
    pair["long"]["final_state"] = "FAULT"
    pair["long"]["warnings"] = ["WARNING x"]
    with pytest.raises(BenchError, match="FAULT"):
        b._per_tick(pair)


def test_a53_range_from_instructions_and_syscalls():
    a = b.a53_range(2.0e6, 20, 50.0)
    n = 2.0e6 * b.AARCH64_PER_X86
    lo = n / (b.A53_IPC[1] * b.A53_HZ) + 20 * b.SYSCALL_US[0] * 1e-6
    hi = n / (b.A53_IPC[0] * b.A53_HZ) + 20 * b.SYSCALL_US[1] * 1e-6
    assert math.isclose(a["ms_per_tick"][0], lo * 1e3) and math.isclose(a["ms_per_tick"][1], hi * 1e3)
    assert math.isclose(a["pct_of_core"][1], hi * 50 * 100)
    assert a["ms_per_tick"][0] < a["ms_per_tick"][1]


def test_bridge_limits_follow_the_period(config):
    from spiderbot_rt.imu.transports import bridge_limits
    assert bridge_limits(config.imu) == {"stale_ms": 100.0, "first_batch_ms": 200.0}  # the defaults at 20 ms
