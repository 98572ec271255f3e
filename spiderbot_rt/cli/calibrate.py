"""``calibrate ...``: joint zeros, ranges, directions."""

from __future__ import annotations

import sys

import click

from .base import _confirm, _load, config_option, main



@main.group()
def calibrate():
    """Joint calibration (written to the calibration file, not the robot description)."""


def _calibration_robot(config_path, sim):
    from ..robot.calibration import calibration_path, load_calibration
    from ..robot.hardware import Robot
    from ..timebase import RealClock
    config = _load(config_path)
    path = calibration_path(config)
    if not path:
        raise click.UsageError("the config has no calibration_file")
    world = None
    clock = RealClock()
    if sim:
        from ..sim.world import SimWorld
        from ..timebase import SimClock
        clock = SimClock()  # a rehearsal: waits (settling after a nudge) cost no real time
        world = SimWorld(config, clock)
        config = config.with_ports(world.port_urls())
    robot = Robot(config, clock)
    robot.configure()
    from ..robot.calibrate import merge
    # the calibration in force: the file where it has an entry, the robot description elsewhere
    return config, robot, world, path, merge(load_calibration(path), config)


def _finish(robot, world):
    robot.close()
    if world:
        world.close()


@calibrate.command("zero")
@config_option
@click.option("--sim", is_flag=True)
@click.option("--homing-offset", is_flag=True, help="ST3215: store the zero in the servo's EEPROM")
@click.option("--yes", is_flag=True)
def calibrate_zero(config_path, sim, homing_offset, yes):
    """With the robot in the reference pose, each joint's counts become its zero."""
    from ..robot import calibrate as cal
    from ..robot.calibration import save_calibration
    config, robot, world, path, old = _calibration_robot(config_path, sim)
    try:
        if not yes:
            click.confirm("Is the robot held in the reference pose (torque off)?", abort=True)
        robot.deactivate()
        if homing_offset:
            _confirm([f"  {j.name}: homing offset written to the servo's EEPROM" for j in robot.joints
                      if j.model.family.name == "sts"], yes, "Write homing offsets to the ST3215s?")
        zeros = cal.zero(robot, homing_offset)
        new = cal.merge(old, config, zero={n: c.zero for n, c in zeros.items()},
                        homing_offset={n: c.homing_offset for n, c in zeros.items()})
        _confirm(cal.diff(old, new), yes, header=f"calibration file {path}:")
        save_calibration(path, new)
        click.echo(f"wrote {path}")
    finally:
        _finish(robot, world)


@calibrate.command("range")
@config_option
@click.option("--sim", is_flag=True)
@click.option("--seconds", type=float, default=0.0, help="record this long instead of until Enter")
@click.option("--margin", type=float, default=0.05, help="rad kept inside the recorded extremes")
@click.option("--yes", is_flag=True)
def calibrate_range(config_path, sim, seconds, margin, yes):
    """Move every joint by hand through its range; propose limits with a margin; save after a diff."""
    import threading as _th
    import time as _t
    from ..robot import calibrate as cal
    from ..robot.calibration import save_calibration
    config, robot, world, path, old = _calibration_robot(config_path, sim)
    try:
        robot.deactivate()
        rec = cal.RangeRecorder(robot)
        stop = _th.Event()
        if seconds <= 0:
            click.echo("torque is off: move every joint through its full range, then press Enter")
            _th.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
        end = _t.monotonic() + seconds
        while not stop.is_set() and (seconds <= 0 or _t.monotonic() < end):
            rec.sample()
            _t.sleep(0.02)
        proposal = rec.proposal(margin)
        new = cal.merge(old, config, limits=proposal)
        _confirm(cal.diff(old, new), yes, header=f"calibration file {path}:")
        save_calibration(path, new)
        click.echo(f"wrote {path}")
    finally:
        _finish(robot, world)


@calibrate.command("direction")
@config_option
@click.option("--sim", is_flag=True)
@click.option("--step", type=float, default=0.1, help="rad")
@click.option("--yes", is_flag=True, help="do not ask: only checks that each joint moves (the encoder always "
              "agrees with the command, so only a person can see the sign is wrong)")
def calibrate_direction(config_path, sim, step, yes):
    """Nudge each joint +step (low torque) and confirm it moved the policy's positive way."""
    from ..robot import calibrate as cal
    from ..robot.calibration import save_calibration
    config, robot, world, path, old = _calibration_robot(config_path, sim)
    flips = {}
    try:
        for j in robot.joints:
            moved = cal.nudge(robot, j.name, step, settle=lambda: robot.clock.sleep_ns(400_000_000))
            if abs(moved) < step / 4:
                raise cal.CalibrationError(f"{j.name} moved only {moved:+.3f} rad of {step} (blocked? torque "
                                           "limit too low? not powered?)")
            if yes:
                ok = True
            else:
                hint = "coxa: positive = leg swings forward (counter-clockwise seen from above)" \
                    if "coxa" in j.name else "femur: positive = foot lifts"
                ok = click.confirm(f"{j.name} moved {moved:+.3f} rad. Was that the positive direction? ({hint})",
                                   default=True)
            if not ok:
                flips[j.name] = -j.direction
        new = cal.merge(old, config, direction=flips)
        _confirm(cal.diff(old, new), yes, header=f"calibration file {path}:")
        save_calibration(path, new)
        click.echo(f"wrote {path}")
    finally:
        robot.deactivate()
        _finish(robot, world)


@calibrate.command("scale")
@config_option
@click.argument("joint")
@click.option("--angle-deg", type=float, default=90.0, show_default=True,
              help="the known angle between the two marks (a jig, a protractor, a printed template)")
@click.option("--sim", is_flag=True, help="rehearse: the simulated joint is moved between the marks for you")
@click.option("--yes", is_flag=True)
def calibrate_scale(config_path, joint, angle_deg, sim, yes):
    """Measure a joint's counts per radian: torque off, the joint at mark A, then at mark B a known angle
    away. The SC15's degrees per count is unsettled (215 or 180 per 1024 by the sources: a 16 %
    difference in angle that the direction check cannot see); the ST3215's 4096/rev is not."""
    import math as _m
    from ..robot import calibrate as cal
    from ..robot.calibration import save_calibration
    config, robot, world, path, old = _calibration_robot(config_path, sim)
    try:
        if joint not in robot.index:
            raise click.BadParameter(f"no joint {joint!r} (joints: {', '.join(robot.names)})", param_hint="JOINT")
        i = robot.index[joint]
        j = robot.joints[i]
        robot.deactivate()

        def counts_at(mark):
            if sim:  # the rehearsal moves the simulated horn (at the simulator's true scale)
                servo = world.servos[joint]
                servo.actual = servo.actual + (servo.model.counts_per_rev * angle_deg / 360.0 if mark == "B" else 0)
                robot.clock.sleep_ns(50_000_000)
            elif not yes:
                click.prompt(f"move {joint} to mark {mark}, then press Enter", default="", show_default=False)
            state = robot.read()
            if not state.responded[i]:
                raise cal.CalibrationError(f"no reply from {joint}")
            return float(state.counts[i])
        a = counts_at("A")
        b = counts_at("B")
        cpr, text = cal.scale_from_marks(j, a, b, _m.radians(angle_deg))
        click.echo(text)
        new = cal.merge(old, config, counts_per_rad={joint: cpr})
        _confirm(cal.diff(old, new), yes or sim, header=f"calibration file {path}:")
        save_calibration(path, new)
        click.echo(f"wrote {path}")
    finally:
        _finish(robot, world)


@calibrate.command("verify")
@config_option
@click.option("--sim", is_flag=True)
def calibrate_verify(config_path, sim):
    """Compare the servos' EEPROM settings and the calibration with the files."""
    from ..robot import calibrate as cal
    from ..robot.setup import read_settings, wanted_settings
    config, robot, world, path, old = _calibration_robot(config_path, sim)
    try:
        problems = cal.verify(robot, config, old)
        for j in robot.joints:  # the settings `servo prepare` writes (voltage limits, return delay, multi-turn)
            want = wanted_settings(j.model, read_settings(robot.buses[j.bus], j.id, j.model),
                                   config.safety.battery_cutoff_v)
            problems += [f"{j.name}: {reg} should be {v} (fix: spiderbot-rt servo prepare)" for reg, v in want.items()]
    finally:
        _finish(robot, world)
    for p in problems:
        click.echo(f"MISMATCH {p}")
    click.echo(f"{len(problems)} mismatch(es)" if problems else "servos match the files")
    sys.exit(1 if problems else 0)
