"""``calibrate ...``: joint zeros, ranges, directions (procedures in ``robot.calibrate``)."""

from __future__ import annotations

import contextlib
import json
import sys

import click

from .base import _confirm, _load, config_option, json_option, main, sim_option

REFERENCE_POSE = r"""
reference pose (every joint at 0 rad, the policy's zero):

  seen from above (front up)            one leg, seen from behind it

     FL  \       /  FR                  body ===o=========o
          \ ___ /                           coxa   femur  |   femur: thigh horizontal
   ML -----|   |----- MR                                  |   tibia: vertical
          /|___|\                                         |   (the 4-bar keeps it so)
     RL  /       \  RR                                   _|_  foot

  coxa: middle legs straight out, front and rear legs 45 degrees forward / back
"""


@main.group()
def calibrate():
    """Joint calibration (written to the calibration file, not the robot description)."""


@contextlib.contextmanager
def _calibration_session(config_path, sim):
    """(io, config, robot, calibration path, the calibration in force). A simulated robot runs on a
    simulated clock: a rehearsal's waits (settling after a nudge) cost no real time."""
    from .. import runtime
    from ..robot.calibrate import merge
    from ..robot.calibration import calibration_path, load_calibration
    config = _load(config_path)
    path = calibration_path(config)
    if not path:
        raise click.UsageError("the config has no calibration_file")
    with runtime.open_io(config, sim=sim, imu=False, sim_clock=True) as io:
        robot = io.robot()
        # the calibration in force: the file where it has an entry, the robot description elsewhere
        yield io, io.config, robot, path, merge(load_calibration(path, config), config)


def _save(path, old, new, yes):
    from ..robot import calibrate as cal
    from ..robot.calibration import save_calibration
    _confirm(cal.diff(old, new), yes, header=f"calibration file {path}:")
    save_calibration(path, new)
    click.echo(f"wrote {path}")


@calibrate.command("zero")
@config_option
@sim_option
@click.option("--homing-offset", is_flag=True, help="ST3215: store the zero in the servo's EEPROM")
@click.option("--yes", is_flag=True, help="do not ask for confirmation")
def calibrate_zero(config_path, sim, homing_offset, yes):
    """With the robot held in the reference pose (see below), each joint's counts become its zero.

    \b
    Reference pose: every joint at 0 rad in the policy's convention. Coxa: middle legs straight out,
    front and rear legs 45 degrees forward / back; femur: the thigh horizontal; tibia vertical."""
    from ..robot import calibrate as cal
    with _calibration_session(config_path, sim) as (io, config, robot, path, old):
        click.echo(REFERENCE_POSE.lstrip("\n"))
        if not yes:
            click.confirm("Is the robot held in the reference pose (torque off)?", abort=True)
        robot.deactivate()
        if homing_offset:
            _confirm([f"  {j.name}: homing offset written to the servo's EEPROM" for j in robot.joints
                      if j.model.family.name == "sts"], yes, "Write homing offsets to the ST3215s?")
        zeros = cal.zero(robot, homing_offset)
        new = cal.merge(old, config, zero={n: c.zero for n, c in zeros.items()},
                        homing_offset={n: c.homing_offset for n, c in zeros.items()})
        _save(path, old, new, yes)


def _range_table(rec, robot, now) -> str:
    import numpy as np
    lines = [f"{'joint':9s} {'min':>7} {'now':>7} {'max':>7}  (rad)"]
    for i, name in enumerate(robot.names):
        lo, hi = rec.lo[i], rec.hi[i]
        lines.append(f"{name:9s} {lo if np.isfinite(lo) else float('nan'):+7.3f} {now[i]:+7.3f} "
                     f"{hi if np.isfinite(hi) else float('nan'):+7.3f}")
    return "\n".join(lines)


@calibrate.command("range")
@config_option
@click.option("--sim", is_flag=True, help="rehearse on the simulated robot: a simulated hand moves every joint")
@click.option("--seconds", type=click.FloatRange(0), default=0.0,
              help="record this long instead of until Enter (a --sim rehearsal: 4 s when 0)")
@click.option("--margin", type=click.FloatRange(0, 0.5), default=0.05, help="rad kept inside the recorded extremes")
@click.option("--yes", is_flag=True, help="do not ask for confirmation")
def calibrate_range(config_path, sim, seconds, margin, yes):
    """Move every joint by hand through its range (live min/now/max table); propose limits; save after a diff."""
    import threading as _th
    from ..robot import calibrate as cal
    with _calibration_session(config_path, sim) as (io, config, robot, path, old):
        robot.deactivate()
        rec = cal.RangeRecorder(robot)
        stop = _th.Event()
        hand = None
        if io.world is not None:
            from ..sim.rehearsal import simulated_hand
            hand = simulated_hand(io.world, config)
        if hand and seconds <= 0:
            seconds = 4.0
        if seconds <= 0:
            click.echo("torque is off: move every joint through its full range, then press Enter")
            _th.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
        live = sys.stdout.isatty()
        t0 = io.clock.now_ns()
        n = 0
        while not stop.is_set() and (seconds <= 0 or io.clock.now_ns() - t0 < seconds * 1e9):
            if hand:
                hand((io.clock.now_ns() - t0) / 1e9)
            now = rec.sample()
            if live and n % 10 == 0:
                table = _range_table(rec, robot, now)
                click.echo(("\x1b[%dA" % (table.count("\n") + 1) if n else "") + table)
            n += 1
            io.clock.sleep_ns(20_000_000)
        if not live:
            click.echo(_range_table(rec, robot, rec.last))
        _save(path, old, cal.merge(old, config, limits=rec.proposal(margin)), yes)


@calibrate.command("direction")
@config_option
@sim_option
@click.option("--step", type=click.FloatRange(0.02, 0.5), default=0.1, help="nudge size, rad")
@click.option("--yes", is_flag=True, help="do not ask: only checks that each joint moves (the encoder always "
              "agrees with the command, so only a person can see the sign is wrong)")
def calibrate_direction(config_path, sim, step, yes):
    """Nudge each joint +step (low torque) and confirm it moved the policy's positive way."""
    from ..robot import calibrate as cal
    with _calibration_session(config_path, sim) as (io, config, robot, path, old):
        flips = {}
        try:
            for j in robot.joints:
                moved = cal.check_moves(robot, j.name, step, settle=lambda: robot.clock.sleep_ns(400_000_000))
                ok = yes or click.confirm(f"{j.name} moved {moved:+.3f} rad. Was that the positive direction? "
                                          f"({cal.positive_direction_hint(j.name)})", default=True)
                if not ok:
                    flips[j.name] = -j.direction
        finally:
            robot.deactivate()
        _save(path, old, cal.merge(old, config, direction=flips), yes)


@calibrate.command("scale")
@config_option
@click.argument("joint")
@click.option("--angle-deg", type=float, default=90.0, show_default=True,
              help="the known angle between the two marks (a jig, a protractor, a printed template)")
@click.option("--sim", is_flag=True, help="rehearse: the simulated joint is moved between the marks for you")
@click.option("--yes", is_flag=True, help="do not ask (scripts)")
def calibrate_scale(config_path, joint, angle_deg, sim, yes):
    """Measure a joint's counts per radian: torque off, the joint at mark A, then at mark B a known angle
    away. The SC15's degrees per count is unsettled (215 or 180 per 1024 by the sources: a 16 %
    difference in angle that the direction check cannot see); the ST3215's 4096/rev is not."""
    import math as _m
    from ..robot import calibrate as cal
    from ..robot.calibration import save_calibration
    with _calibration_session(config_path, sim) as (io, config, robot, path, old):
        world = io.world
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


@calibrate.command("verify")
@config_option
@sim_option
@json_option
def calibrate_verify(config_path, sim, as_json):
    """Compare the servos' EEPROM settings and the calibration with the files."""
    from ..robot import calibrate as cal
    from ..robot.provisioning import read_settings, wanted_settings
    with _calibration_session(config_path, sim) as (io, config, robot, path, old):
        problems = cal.verify(robot, config, old)
        for j in robot.joints:  # the settings `servo prepare` writes (voltage limits, return delay, multi-turn)
            want = wanted_settings(j.model, read_settings(robot.buses[j.bus], j.id, j.model),
                                   config.safety.battery_cutoff_v)
            problems += [f"{j.name}: {reg} should be {v} (fix: spiderbot-rt servo prepare)" for reg, v in want.items()]
    names = [j.name for j in robot.joints]
    # a mismatch line starts with its joint's name (robot.verify's and ours): count servos, not lines
    off = [n for n in names if any(p.split(":", 1)[0].split(" ", 1)[0] == n for p in problems)]
    if as_json:
        click.echo(json.dumps({"calibration_file": path, "mismatches": problems, "servos": len(names),
                               "servos_mismatched": off}, indent=2))
    else:
        for p in problems:
            click.echo(f"MISMATCH {p}")
        click.echo(f"{len(names)} servos checked: {len(names) - len(off)} match, {len(off)} do not"
                   + (f" ({', '.join(off)}; {len(problems)} mismatch{'' if len(problems) == 1 else 'es'})"
                      if off else f"; {len(problems)} other mismatch{'' if len(problems) == 1 else 'es'}"
                      if problems else ": the servos match the files"))
    sys.exit(1 if problems else 0)
