"""The shipped 100 Hz config is config/spiderbot.yaml with only its 100 Hz keys changed: the same time
constants in seconds (tick counts doubled, the per-tick step halved), one FIFO frame per tick and per
UNO Q bridge batch, the DEMO gait's 100 Hz variant."""

import os

import yaml

from conftest import CONFIG, REPO
from spiderbot_rt.robot.config import load_config

CONFIG_100 = os.path.join(REPO, "config", "spiderbot-100hz.yaml")
CHANGED = {("control", "rate_hz"), ("imu", "sample_rate_hz"), ("imu", "dlpf"), ("imu", "bridge_period_ms"),
           ("policy", "file"), ("safety", "tilt_ticks"), ("safety", "max_step_rad"),
           ("safety", "unresponsive_ticks"), ("safety", "battery_ticks"), ("safety", "overrun_limit"),
           ("safety", "imu_stale_ticks"), ("safety", "tracking_ticks"), ("safety", "stuck_ticks")}


def _flat(raw: dict) -> dict:
    return {(s, k): v for s, sec in raw.items() for k, v in (sec.items() if isinstance(sec, dict) else [(None, sec)])}


def test_only_the_100hz_keys_differ():
    base = _flat(yaml.safe_load(open(CONFIG)))
    fast = _flat(yaml.safe_load(open(CONFIG_100)))
    differ = {k for k in base.keys() | fast.keys() if base.get(k) != fast.get(k)}
    assert differ == CHANGED


def test_same_seconds_at_twice_the_rate():
    a, b = load_config(CONFIG), load_config(CONFIG_100)
    assert b.control.rate_hz == 2 * a.control.rate_hz
    per_s = lambda c, ticks: ticks / c.control.rate_hz  # noqa: E731
    for key in ("tilt_ticks", "unresponsive_ticks", "battery_ticks", "overrun_limit", "imu_stale_ticks",
                "tracking_ticks", "stuck_ticks"):
        assert per_s(b, getattr(b.safety, key)) == per_s(a, getattr(a.safety, key)), key
    assert b.safety.max_step_rad * b.control.rate_hz == a.safety.max_step_rad * a.control.rate_hz
    # one FIFO frame per tick, one bridge batch per tick
    assert b.imu.sample_rate_hz / b.control.rate_hz == 1
    assert b.imu.bridge_period_ms / 1000 * b.control.rate_hz == 1
    assert b.policy.file == "builtin:demo_tripod_100hz"
