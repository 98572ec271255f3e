"""The Robot over both simulated buses: lifecycle, units, and parallel bus I/O on the simulated clock."""

import math

import numpy as np
import pytest

from spiderbot_rt.robot.hardware import HEALTH_EVERY, Robot, RobotError


def test_read_reports_radians_in_policy_convention(world, robot):
    world.servos["FR_femur"].actual = 2048 - 326  # right side: direction -1
    world.servos["FL_coxa"].actual = 512 + 136.5
    s = robot.read()
    assert s.responded.all()
    assert s.position[robot.index["FR_femur"]] == pytest.approx(326 / 651.9, abs=2e-3)
    assert s.position[robot.index["FL_coxa"]] == pytest.approx(0.5, abs=5e-3)


def test_buses_run_in_parallel_on_the_simulated_clock(world, config, clock):
    single = {}
    for bus in config.buses:
        r = Robot(config.with_ports(world.port_urls()), clock)
        r.configure()
        r.buses = {bus: r.buses[bus]}
        clock.advance_ns(10**8)
        single[bus] = r.read().io_ns
        r.close()
    r = Robot(config.with_ports(world.port_urls()), clock)
    r.configure()
    clock.advance_ns(10**8)
    both = r.read().io_ns
    assert both == max(single.values())
    assert both < 0.6 * sum(single.values())


def test_activate_holds_pose_and_write_moves(world, robot, clock):
    world.servos["ML_femur"].actual = 2300
    robot.activate(torque_limit=0.5)
    clock.advance_ns(5 * 10**8)
    assert world.servos["ML_femur"].actual == pytest.approx(2300, abs=1)  # no jump on torque-on
    assert world.servos["ML_femur"].get("torque_limit") == 500
    targets = np.zeros(len(robot.names))
    robot.write(targets)
    clock.advance_ns(10**9)
    s = robot.read()
    assert np.allclose(s.position, 0.0, atol=0.01)
    robot.deactivate()
    assert all(sv.get("torque_enable") == 0 for sv in world.servos.values())


def test_missing_servo_is_named_at_configure(world, config, clock):
    world.wires["right"].servos.remove(world.servos["MR_coxa"])
    r = Robot(config.with_ports(world.port_urls()), clock)
    with pytest.raises(RobotError) as e:
        r.configure()
    assert "MR_coxa (bus right, ID 9, sc15): no answer" in str(e.value)


def test_wrong_model_is_named(world, config, clock):
    from spiderbot_rt.feetech.tables import ST3215
    from spiderbot_rt.sim.servo import SimServo
    wire = world.wires["left"]
    wire.servos.remove(world.servos["FL_coxa"])
    wire.add(SimServo(ST3215, 1))
    r = Robot(config.with_ports(world.port_urls()), clock)
    with pytest.raises(RobotError, match=r"FL_coxa \(bus left, ID 1\): found a st3215, expected sc15"):
        r.configure()


def test_activate_never_moves_to_a_stale_goal(world, robot, clock):
    """A goal left from an earlier run must not be what torque-on moves to, even if a goal packet is lost."""
    servo = world.servos["RL_femur"]
    servo.set("goal_position", 3500)  # the last target of a previous session
    servo._target_actual = servo._goal_to_actual(3500)
    original = servo.handle
    dropped = {"n": 0}

    def lose_the_sync_write(frame, t):
        if frame.code == 0x83 and dropped["n"] == 0:
            dropped["n"] += 1
            return None  # the SYNC_WRITE of goal := present is corrupted on the wire for this servo
        return original(frame, t)
    servo.handle = lose_the_sync_write
    robot.activate(0.3)
    clock.advance_ns(10**9)
    assert dropped["n"] == 1
    assert servo.actual == pytest.approx(2048, abs=1)  # it held its pose
    assert servo.get("goal_position") == 2048


def test_activate_refuses_without_every_position(world, robot):
    world.servos["FR_coxa"].faults.no_reply = -1
    with pytest.raises(RobotError, match="cannot enable torque: no position from FR_coxa"):
        robot.activate()
    assert all(s.get("torque_enable") == 0 for s in world.servos.values())


def test_sc15_variant_model_number_is_a_warning_not_a_refusal(world, config, clock):
    world.servos["FL_coxa"].mem[3:5] = bytes((9, 15))      # SCS15-2
    world.servos["ML_coxa"].mem[3:5] = bytes((5, 77))      # unknown SCS number: protocol still matches
    r = Robot(config.with_ports(world.port_urls()), clock)
    try:
        r.configure()
        assert any("FL_coxa" in w and "SCS15-2" in w for w in r.identity_warnings)
        assert any("ML_coxa" in w and "protocol matches" in w for w in r.identity_warnings)
    finally:
        r.close()


def test_rotating_health_read_covers_every_servo_with_current_and_torque_enable(world, robot, config):
    """Issue 14 item 5: on buses that mix both models, the femurs (ST3215) report too."""
    world.servos["FL_femur"].mem[40] = 1          # torque on, set behind the daemon's back
    per_bus = max(len(config.joints_on(b)) for b in config.buses)
    ticks = max(HEALTH_EVERY, per_bus) + 1
    for _ in range(ticks):
        state = robot.read()
    for name, servo in world.servos.items():
        h = state.health[name]
        assert h.tick >= 1, name
        assert h.voltage == pytest.approx(servo.get("present_voltage") / 10, abs=0.2), name
        assert h.torque_enable == servo.mem[40], name
        if servo.family.name == "sts":
            assert math.isfinite(h.current_a) and h.current_a >= 0, name
        else:
            assert math.isnan(h.current_a), name
    i = robot.index["FL_femur"]
    assert state.torque_enabled[i] and state.torque_enabled.sum() == 1
    # a joint not read this tick carries its last value forward
    world.servos["FL_femur"].mem[40] = 0
    state = robot.read()
    if state.health["FL_femur"].tick != state.tick:
        assert state.torque_enabled[i]
    for _ in range(ticks):
        state = robot.read()
    assert not state.torque_enabled[i]


def test_health_read_adds_no_exchange_on_the_sc15s(world, robot):
    """The SCS health rides on the READ the servo needs anyway: a tick costs the same number of packets."""
    wire = world.wires["left"]
    robot.read()  # tick 0 of the rotation widens the STS SYNC_READ too
    before = wire.bytes_from_host
    robot.read()
    one = wire.bytes_from_host - before
    before = wire.bytes_from_host
    robot.read()
    assert wire.bytes_from_host - before == one  # same requests, only the reply lengths differ


def test_reply_allowance_is_measured_at_start_up(world, config, clock):
    """At a 3 ms USB round trip the fixed 3 ms allowance times out every READ; the measured one does not."""
    for wire in world.wires.values():
        wire.timing.usb_latency_us = 1500.0

    def timeouts_after_reads(measure):
        r = Robot(config.with_ports(world.port_urls()), clock)
        r.configure(measure_rtt=measure)
        try:
            for _ in range(10):
                r.read()
            return r, sum(s.timeouts for b in r.buses.values() for s in b.stats.values())
        finally:
            r.close()
    fixed, lost_fixed = timeouts_after_reads(False)
    measured, lost_measured = timeouts_after_reads(True)
    assert lost_fixed > 0 and lost_measured == 0
    for name, rt in measured.round_trips.items():
        assert rt.p50_ms == pytest.approx(3.1, abs=0.3) and rt.allowance_ms >= rt.p99_ms + 0.5, name
