"""``imu ...``: read and calibrate the MPU-6050."""

from __future__ import annotations

import json
import sys

import click

from .base import _confirm, _load, config_option, main



@main.group()
def imu():
    """The MPU-6050."""


@imu.command("read")
@config_option
@click.option("--sim", is_flag=True)
@click.option("--count", type=int, default=10)
@click.option("--json", "as_json", is_flag=True)
def imu_read(config_path, sim, count, as_json):
    """Print samples (gyro rad/s, accel m/s^2, projected gravity, temperature) at 10 Hz."""
    import math as _m
    from ..imu.mpu6050 import MPU6050
    from ..timebase import RealClock
    config = _load(config_path)
    clock = RealClock()
    world = None
    if sim:
        from ..sim.world import SimWorld
        world = SimWorld(config, clock, register=False)
        bus = world.imu
    else:
        from ..imu.transports import open_transport
        bus = open_transport(config.imu)
    dev = MPU6050(bus, config.imu, clock)
    dev.start()
    click.echo(f"# {dev.part} (WHO_AM_I 0x{dev.whoami:02X}) at 0x{config.imu.address:02X}", err=True)
    for _ in range(count):
        clock.sleep_ns(100_000_000)
        r = dev.read()
        row = {"gyro": [round(float(x), 4) for x in r.gyro], "accel": [round(float(x), 3) for x in r.accel],
               "projected_gravity": [round(float(x), 4) for x in r.projected_gravity],
               "temperature_c": None if _m.isnan(r.temperature_c) else round(r.temperature_c, 2),
               "samples": r.samples, "healthy": r.healthy, "reason": r.reason}
        if as_json:
            click.echo(json.dumps(row))
        else:
            click.echo(f"gyro {row['gyro']} accel {row['accel']} gravity {row['projected_gravity']} "
                       f"T {row['temperature_c']} C {r.reason}")


@imu.command("calibrate")
@config_option
@click.option("--sim", is_flag=True, help="rehearse on the simulated sensor (turned for you)")
@click.option("--seconds", type=float, default=2.0, help="averaging time per position")
@click.option("--yes", is_flag=True)
def imu_calibrate(config_path, sim, seconds, yes):
    """Six-position accelerometer calibration (offset and scale per axis) into imu.calibration_file."""
    import math as _m
    from ..imu import calibration as icl
    from ..imu.mpu6050 import MPU6050
    from ..timebase import RealClock, SimClock
    config = _load(config_path)
    path = config.resolve(config.imu.calibration_file)
    if not path:
        raise click.UsageError("the config has no imu.calibration_file")
    world = None
    if sim:
        from ..sim.world import SimWorld
        world = SimWorld(config, SimClock(), register=False)
        clock, bus = world.clock, world.imu
    else:
        from ..imu.transports import open_transport
        clock, bus = RealClock(), open_transport(config.imu)
    dev = MPU6050(bus, config.imu, clock)
    dev.start()
    poses = {"+X up": (0.0, -_m.pi / 2), "-X up": (0.0, _m.pi / 2), "+Y up": (_m.pi / 2, 0.0),
             "-Y up": (-_m.pi / 2, 0.0), "+Z up": (0.0, 0.0), "-Z up": (_m.pi, 0.0)}
    means = {}
    for label, _, _ in icl.FACES:
        if world:
            world.body.roll, world.body.pitch = poses[label]
            click.echo(f"sensor {label}")
        elif not yes:
            click.prompt(f"turn the robot so that the sensor's {label} (axes printed on the board) and hold "
                         "it still; press Enter", default="", show_default=False)
        with click.progressbar(length=100, label=f"  averaging {label}", file=sys.stderr) as bar:
            done = [0]

            def progress(frac):
                bar.update(int(frac * 100) - done[0])
                done[0] = int(frac * 100)
            means[label] = dev.mean_raw_accel(seconds, progress)
    offset, scale = icl.fit(means)
    lines = [f"  {'XYZ'[i]}: offset {offset[i]:+.3f} m/s^2, scale {scale[i]:.4f}" for i in range(3)]
    _confirm([f"accelerometer calibration -> {path}:"] + lines, yes)
    icl.save(path, offset, scale)
    click.echo(f"wrote {path}")
