"""``imu ...``: read and calibrate the MPU-6050 (the procedure lives in ``imu.calibration``)."""

from __future__ import annotations

import json
import math

import click

from ..display import num

from .base import _confirm, _load, config_option, json_option, main, sim_option


@main.group()
def imu():
    """The MPU-6050."""


@imu.command("read")
@config_option
@sim_option
@click.option("--count", type=click.IntRange(1), default=10, help="samples to print")
@json_option
def imu_read(config_path, sim, count, as_json):
    """Print samples (gyro rad/s, accel m/s^2, projected gravity, temperature) at 10 Hz."""
    from .. import runtime
    config = _load(config_path)
    with runtime.open_io(config, sim=sim) as io:
        dev = io.imu()  # with imu.calibration_file applied: what the control loop sees
        click.echo(f"# {dev.part} (WHO_AM_I 0x{dev.whoami:02X}) at 0x{io.config.imu.address:02X}", err=True)
        for _ in range(count):
            io.clock.sleep_ns(100_000_000)
            r = dev.read()
            def rounded(v, n):  # null for a value that is not a finite number (strict JSON)
                return [round(float(x), n) if math.isfinite(x) else None for x in v]
            row = {"gyro": rounded(r.gyro, 4), "accel": rounded(r.accel, 3),
                   "projected_gravity": rounded(r.projected_gravity, 4),
                   "temperature_c": None if math.isnan(r.temperature_c) else round(r.temperature_c, 2),
                   "samples": r.samples, "healthy": r.healthy, "reason": r.reason}
            if as_json:
                click.echo(json.dumps(row))
            else:
                def vec(v, spec):
                    return " ".join(num(x, spec) for x in v)
                click.echo(f"gyro {vec(r.gyro, '+7.4f')} rad/s  accel {vec(r.accel, '+7.3f')} m/s^2  gravity "
                           f"{vec(r.projected_gravity, '+7.4f')}  T {num(r.temperature_c, '5.1f')} C  "
                           f"{r.reason if r.healthy else 'UNHEALTHY: ' + r.reason}")


@imu.command("calibrate")
@config_option
@click.option("--sim", is_flag=True, help="rehearse on the simulated sensor (turned for you)")
@click.option("--seconds", type=click.FloatRange(0.1, 60), default=2.0, help="averaging time per position")
@click.option("--yes", is_flag=True, help="do not ask for confirmation or wait for Enter")
def imu_calibrate(config_path, sim, seconds, yes):
    """Six-position accelerometer calibration (offset and scale per axis) into imu.calibration_file."""
    from .. import runtime
    from ..imu import calibration as icl
    config = _load(config_path)
    path = config.resolve(config.imu.calibration_file)
    if not path:
        raise click.UsageError("the config has no imu.calibration_file")
    with runtime.open_io(config, sim=sim, sim_clock=True) as io:
        dev = io.imu(calibrated=False)

        def place(face):
            if io.world is not None:
                from ..sim.rehearsal import turn_simulated_sensor
                turn_simulated_sensor(io.world, face)
                click.echo(f"sensor {face}")
            elif not yes:
                click.prompt(f"turn the robot so that the sensor's {face} (axes printed on the board) and hold "
                             "it still; press Enter", default="", show_default=False)

        def progress(face, frac):
            click.echo(f"\r  averaging {face} {int(frac * 100):3d} %", nl=False, err=True)
            if frac >= 1:
                click.echo("", err=True)
        offset, scale = icl.six_face(dev, seconds, place, progress)
    lines = [f"  {'XYZ'[i]}: offset {offset[i]:+.3f} m/s^2, scale {scale[i]:.4f}" for i in range(3)]
    _confirm([f"accelerometer calibration -> {path}:"] + lines, yes)
    icl.save(path, offset, scale)
    click.echo(f"wrote {path}")
