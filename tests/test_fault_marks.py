"""Faults in `replay info` and the plots: a jammed joint on the simulated robot (the simulated servo's horn
blocked, the loop's own jam trigger fires), read back from the log: the joint, the value and the threshold
listed; in every figure a vertical line at the fault's tick; the joint's trace highlighted."""

from __future__ import annotations

import pytest

from conftest import faulted_run
from spiderbot_rt.logs import replay
from spiderbot_rt.logs.faults import parse_cause

SAFETY = {"unresponsive_ticks": 5, "max_tilt_deg": 45.0, "tilt_ticks": 5, "battery_cutoff_v": 6.6,
          "battery_ticks": 50, "overrun_limit": 10, "imu_stale_ticks": 5, "max_abs_action": 10.0,
          "stuck_fraction": 0.25, "fault_bits": ["voltage", "overheat", "overload", "overcurrent"]}


@pytest.fixture(scope="module")
def jam(tmp_path_factory):
    d = tmp_path_factory.mktemp("jam")
    summary, path = faulted_run(d, ["6s ML_femur jam"])
    assert summary["ended"] == "fault", summary
    return summary, path


def test_replay_info_lists_the_fault_with_joint_value_and_threshold(jam):
    summary, path = jam
    r = replay.info(path)
    (e,) = r["fault_events"]
    tick = next(t[0] for t in summary["transitions"] if t[2] == "FAULT")
    assert e["tick"] == tick and e["state"] == "FAULT" and e["kind"] == "jam" and e["joint"] == "ML_femur"
    assert e["t_s"] == pytest.approx(tick / 50, abs=0.05)   # seconds since the first tick, at 50 Hz
    assert e["value"].startswith("moved ") and e["value"].endswith(" rad sweep")
    assert "safety.stuck_fraction" in e["threshold"] and e["reason"] == summary["faults"][0]
    text = replay.format_info(r)
    block = text.split("Faults:", 1)[1].splitlines()
    assert block[0].strip() == "1"
    assert block[1].split() == ["time", "tick", "latched", "kind", "joint", "value", "threshold"]
    assert f"{e['t_s']:.3f} s" in block[2] and f" {tick} " in block[2] and "ML_femur" in block[2]
    assert e["value"] in block[2] and e["threshold"] in block[2]
    assert block[3].strip() == f"cause: {e['reason']}"


def test_plots_mark_the_fault_and_highlight_the_joint(jam):
    import matplotlib.pyplot as plt
    from spiderbot_rt.logs.plots import FAULT_COLOR, figures
    _, path = jam
    (e,) = replay.info(path)["fault_events"]
    figs = figures(path)
    try:
        def vlines(ax):  # the axvlines in fault red at x = the fault's time (log times are tick times here)
            return [ln for ln in ax.get_lines() if ln.get_color() == FAULT_COLOR and len(set(ln.get_xdata())) == 1]
        for name, fig in figs.items():
            main_axes = [a for a in fig.axes if a.get_lines() and a.get_ylabel() and "|error|" not in a.get_ylabel()
                         and "coxa vel" not in a.get_ylabel() and "current" not in a.get_ylabel()]
            assert main_axes, name
            for ax in main_axes:
                if ax.get_xlabel() == "lateness (ms)":
                    continue  # the histogram has no time axis
                xs = [ln.get_xdata()[0] for ln in vlines(ax)]
                assert xs and xs[0] == pytest.approx(e["t_s"], abs=0.011), (name, ax.get_title(), xs)  # as replay info
            assert "FAULT: jam ML_femur" in (fig._suptitle.get_text() if fig._suptitle else "") + \
                "".join(a.get_title() for a in fig.axes), name
            legend = [t.get_text() for t in fig.legends[0].get_texts()]
            assert "fault (its tick)" in legend, name
        joints = figs["joints.png"].axes
        hit = next(a for a in joints if a.get_title().startswith("ML_femur"))
        assert hit.get_title() == "ML_femur: FAULT (jam)"
        measured = next(ln for ln in hit.get_lines() if ln.get_label() == "measured")
        assert measured.get_color() == FAULT_COLOR and measured.get_linewidth() >= 2
        notes = [t.get_text() for t in hit.texts]
        assert any(n.startswith("jam: " + e["value"]) for n in notes), notes
        other = next(a for a in joints if a.get_title() == "FL_coxa")
        plain = next(ln for ln in other.get_lines() if ln.get_label() == "measured")
        assert plain.get_color() != FAULT_COLOR and plain.get_linewidth() < 2 and not other.texts
        assert vlines(other) and vlines(other)[0].get_linestyle() == "--"  # the moment, on every joint
    finally:
        for f in figs.values():
            plt.close(f)


@pytest.mark.parametrize("reason, kind, joint, value, threshold", [
    ("servo FL_coxa unresponsive for 5 ticks", "silent", "FL_coxa", "silent 5 ticks",
     "5 ticks (safety.unresponsive_ticks)"),
    ("servo FL_coxa unresponsive for 5 ticks (300 ms)", "silent", "FL_coxa", "silent 5 ticks",
     "5 ticks (safety.unresponsive_ticks)"),
    ("servo ML_femur tracking error 0.52 rad > 0.35 for 25 ticks (jammed or limp)", "tracking", "ML_femur",
     "0.52 rad", "0.35 rad for 25 ticks (safety.max_tracking_error_rad, tracking_ticks)"),
    ("servo ML_femur does not follow its target: moved 0.02 rad while the target swept 0.40 rad over 50 ticks "
     "(jammed?)", "jam", "ML_femur", "moved 0.02 rad of a 0.40 rad sweep",
     "0.10 rad (0.25 of the sweep, safety.stuck_fraction)"),
    ("servo ML_femur reports overload", "bits", "ML_femur", "error bits overload",
     "any of voltage, overheat, overload, overcurrent (safety.fault_bits)"),
    ("servo RR_coxa lost torque (reset or brown-out?)", "torque", "RR_coxa", "torque off (read back)",
     "torque on while it should hold"),
    ("bus right: port failed for 5 ticks (device disappeared)", "bus", None, "port failed 5 ticks",
     "5 ticks (safety.unresponsive_ticks)"),
    ("tilt 61 deg > 45 for 5 ticks", "tilt", None, "61 deg", "45 deg for 5 ticks (safety.max_tilt_deg, tilt_ticks)"),
    ("battery 6.20 V below 6.6 V for 50 ticks", "battery", None, "6.20 V",
     "6.6 V for 50 ticks (safety.battery_cutoff_v, battery_ticks)"),
    ("12 consecutive overruns", "overruns", None, "12 late ticks in a row", "10 ticks (safety.overrun_limit)"),
    ("stall of 1500 ms at tick 300: 75 deadlines missed", "stall", None, "1500 ms, 75 deadlines missed",
     "10 deadlines (safety.overrun_limit)"),
    ("21 deadlines missed within the last second (repeated stalls)", "stall", None, "21 deadlines missed in 1 s",
     "20 (2 x safety.overrun_limit)"),
    ("policy output 12.50 exceeds |action| <= 10", "policy", None, "|action| 12.50", "10 (safety.max_abs_action)"),
    ("non-finite policy output at action index [0, 3]", "policy", None, "non-finite at action index [0, 3]", "finite"),
    ("IMU stale: no new sample for 5 ticks", "imu_stale", None, "no new sample 5 ticks",
     "5 ticks (safety.imu_stale_ticks)"),
    ("IMU unhealthy: I2C error EIO", "imu", None, "I2C error EIO", "healthy"),
    ("e-stop from udp:op", "estop", None, "e-stop from udp:op", None),
    ("latched from an earlier run: servo FL_coxa unresponsive for 5 ticks (send a reset once the cause is fixed)",
     "silent", "FL_coxa", "silent 5 ticks", "5 ticks (safety.unresponsive_ticks)"),
    ("latched by an earlier run (FAULT since 2026-12-19 21:00:00, restart 2): servo FL_coxa unresponsive for 5 "
     "ticks (+1 more: spiderbot-rt safety latch). To clear it, fix the cause, then ...", "silent", "FL_coxa",
     "silent 5 ticks", "5 ticks (safety.unresponsive_ticks)"),
    ("something new", "other", None, None, None),
])
def test_each_cause_sentence_gives_its_joint_value_and_threshold(reason, kind, joint, value, threshold):
    got = parse_cause(reason, SAFETY)
    assert (got["kind"], got["joint"], got["value"], got["threshold"]) == (kind, joint, value, threshold)
    if reason.startswith("bus "):
        assert got["bus"] == "right"


def test_a_structured_cause_in_the_log_wins_over_the_sentence():
    from spiderbot_rt.logs.faults import event
    e = event({"tick": 7, "from": "RUNNING", "to": "FAULT", "reason": "servo FL_coxa unresponsive for 5 ticks",
               "cause": {"kind": "silent", "joint": "FL_coxa", "value": 6, "threshold": 5, "unit": "ticks"}}, 0.14)
    assert (e.kind, e.joint, e.value, e.threshold, e.t_s) == ("silent", "FL_coxa", "6 ticks", "5 ticks", 0.14)
