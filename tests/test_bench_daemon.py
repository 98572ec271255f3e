"""``bench daemon`` runs end to end (sim-bus ptys, the real CLI, the SDK baseline) and reports every
figure. No timing is asserted: the benchmark reports, the test checks that it can. On the wall clock (the
emulators on ptys in processes of their own): marked ``realtime``."""

import json
import math
import os
import subprocess
import sys

import pytest

from conftest import REPO, load_tolerant_config

pytestmark = pytest.mark.realtime
# A loaded 2-core machine (two CPU hogs and the rest) starves the sim-bus emulators past the shipped
# 3 ms reply allowance: configure's pings found no servo, in both of the bench's start attempts. The
# allowance is what a bus adds to each exchange's wire time before it calls a reply missing; 25 ms
# tolerates the starvation and costs nothing when replies come (the bench's figures are CPU, not
# lateness). The bench itself turns the overrun trigger off and the watchdog to 1 s.
# Starved emulators also answer in bursts: the silence triggers (a servo, the bridged IMU) at their widest
# bounds, 1 s, so a stall of the emulators' processes is not a fault of the daemon the bench measures. The
# triggers are pinned on the simulated clock (tests/test_faults.py, test_faults_sim.py).
TOLERANT_BUSES = {"buses": {"left": {"reply_allowance_ms": 25.0}, "right": {"reply_allowance_ms": 25.0}},
                  "safety": {"unresponsive_ticks": 50, "imu_stale_ticks": 50,
                             "unresponsive_window_limit_ms": 1000.0, "imu_window_limit_ms": 500.0,
                             "imu_stale_window_limit_ms": 1000.0}}

FIELDS = ("cpu_pct", "cpu_ms_per_tick", "cpu_ms_per_tick_p50", "voluntary_cs_per_s", "involuntary_cs_per_s",
          "peak_rss_mb", "threads", "thread_cpu_pct")


@pytest.mark.timeout(200)   # the subprocess's own 180 s first: 84 s measured under two CPU hogs
def test_bench_daemon_reports_every_field(tmp_path):
    env = dict(os.environ, PYTHONPATH=REPO)
    config = load_tolerant_config(tmp_path, TOLERANT_BUSES)
    p = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "bench", "daemon", "--config", config,
                        "--seconds", "2", "--json"], capture_output=True, text=True, timeout=180, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout)
    for case in ("logging_on", "logging_off", "sdk_baseline"):
        (run,) = r["runs"][case]
        for f in FIELDS:
            assert f in run, (case, f)
        assert run["cpu_pct"] > 0 and run["peak_rss_mb"] > 0 and run["window_s"] >= 2
        assert sum(run["thread_cpu_pct"].values()) > 0
    for case in ("logging_on", "logging_off"):
        run = r["runs"][case][0]
        assert run["exit_code"] == 0 and run["final_state"] == "SHUTDOWN", {k: run.get(k) for k in (
            "exit_code", "final_state", "ended", "faults", "reason") if k in run}
        assert math.isfinite(run["lateness_ms_p50"]) and math.isfinite(run["lateness_ms_p99"])
        assert run["overruns"] >= 0 and run["wakeup_floor_ms_per_tick"] > 0
    assert r["cpu_over_sdk"]["median"] > 0 and r["wakeup_cpu_us"] > 0
    assert 0 < r["hot_tick_cpu_ms_p50"]
    assert "a53_ratio" not in r and "a53_estimate_pct_of_core" not in r  # the x7 constant is gone
    assert 0 < r["cold_start"]["policy_hot_us"] and 0 < r["cold_start"]["policy_after_sleep_us"]
    # the daemon's threads: the loop (everything on the tick path, both buses included) and teleop
    assert not [t for t in r["runs"]["logging_on"][0]["thread_cpu_pct"] if t.startswith("bus-io")]
    assert r["machine"] and len(r["load_average_before"]) == 3
