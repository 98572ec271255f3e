"""The ``spiderbot-rt`` command line. Thin: every command calls into the packages below it."""

from __future__ import annotations

import json
import signal
import sys
import threading

import click

from .robot.yamlsrc import ConfigError


def _load(config_path: str | None):
    from .robot.calibration import load_robot_config
    from .robot.config import default_config_path
    return load_robot_config(config_path or default_config_path())


class _Group(click.Group):
    """Turn expected errors into one clear line and a non-zero exit instead of a traceback."""

    def invoke(self, ctx):
        from .feetech.errors import FeetechError
        from .robot.hardware import RobotError
        try:
            return super().invoke(ctx)
        except (ConfigError, FeetechError, RobotError) as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)
        except OSError as e:
            click.echo(f"error: {e.filename or ''}{': ' if e.filename else ''}{e.strerror or e}", err=True)
            sys.exit(2)


@click.group(cls=_Group)
@click.version_option(package_name="spiderbot_rt")
def main():
    """Spiderbot onboard runtime: servo buses, IMU, ONNX policy at 50 Hz, teleop, logs."""


config_option = click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
                             help="robot description YAML (default: $SPIDERBOT_CONFIG, "
                                  "/etc/spiderbot/spiderbot.yaml, or the packaged config)")


def _wait_for_signal() -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass


@main.command("sim-bus")
@config_option
def sim_bus(config_path):
    """Serve the simulated buses on pseudo-terminals: prints '<bus> <pty>' per bus, serves until SIGINT."""
    from .sim.pty_server import PtyBus
    from .sim.world import SimWorld
    from .timebase import RealClock
    config = _load(config_path)
    world = SimWorld(config, RealClock(), register=False)
    servers = [PtyBus(name, wire, config.buses[name].baud, world.clock).start()
               for name, wire in world.wires.items()]
    for s in servers:
        click.echo(f"{s.name} {s.path}")
    sys.stdout.flush()
    try:
        _wait_for_signal()
    finally:
        for s in servers:
            s.stop()


# -- servo ------------------------------------------------------------------------------------------
@main.group()
def servo():
    """Talk to servos on one bus (setup and calibration: see 'calibrate')."""


def _open_bus(config, port: str | None, bus_name: str | None, baud: int | None, servos: dict | None = None):
    """A FeetechBus on --port or on the configured --bus; sim:// ports get a simulated robot."""
    from .feetech.bus import FeetechBus
    if port is None:
        name = bus_name or next(iter(config.buses))
        if name not in config.buses:
            raise click.BadParameter(f"no bus {name!r} in the config ({', '.join(config.buses)})")
        port = config.buses[name].port
        baud = baud or config.buses[name].baud
    world = None
    if port.startswith("sim://"):
        from .sim.world import SimWorld
        from .timebase import RealClock
        world = SimWorld(config, RealClock())
    return FeetechBus.open(port, baud or 1_000_000, servos or {}), world


def _model_arg(config, model_name: str | None, sid: int, port_bus: str | None):
    from .feetech.tables import model_by_name
    if model_name:
        return model_by_name(model_name)
    for j in config.joints.values():
        if j.id == sid and (port_bus is None or j.bus == port_bus):
            return j.model
    raise click.BadParameter(f"ID {sid} is not in the config: pass --model sc15|st3215")


bus_options = [
    click.option("--port", default=None, help="serial port or sim://NAME (default: the configured bus)"),
    click.option("--bus", "bus_name", default=None, help="configured bus name"),
    click.option("--baud", type=int, default=None),
    config_option,
]


def _with_bus_options(f):
    for opt in reversed(bus_options):
        f = opt(f)
    return f


@servo.command("ping")
@click.argument("ids", type=int, nargs=-1, required=True)
@click.option("--model", "model_name", default=None, help="servo model if the ID is not configured")
@_with_bus_options
def servo_ping(ids, model_name, port, bus_name, baud, config_path):
    """PING servo IDs and print their model number."""
    config = _load(config_path)
    bus, world = _open_bus(config, port, bus_name, baud)
    failed = False
    try:
        for sid in ids:
            err = bus.ping(sid)
            if err is None:
                click.echo(f"{sid}: no reply")
                failed = True
                continue
            model = _model_arg(config, model_name, sid, bus_name)
            bus.servos[sid] = model
            number = bus.read(sid, "model_number")
            from .feetech.tables import MODELS_BY_NUMBER, decode_error_bits
            known = MODELS_BY_NUMBER.get(number)
            click.echo(f"{sid}: model {number} ({known.name if known else 'unknown'}), "
                       f"errors: {', '.join(decode_error_bits(err)) or 'none'}")
    finally:
        bus.close()
        if world:
            world.close()
    sys.exit(1 if failed else 0)


@servo.command("read")
@click.argument("sid", type=int)
@click.argument("registers", nargs=-1, required=True)
@click.option("--model", "model_name", default=None)
@_with_bus_options
def servo_read(sid, registers, model_name, port, bus_name, baud, config_path):
    """Read registers by name, e.g. 'servo read 2 present_position present_voltage'."""
    config = _load(config_path)
    model = _model_arg(config, model_name, sid, bus_name)
    bus, world = _open_bus(config, port, bus_name, baud, {sid: model})
    try:
        for name in registers:
            try:
                reg = model.family.register(name)
            except KeyError as e:
                raise click.BadParameter(str(e.args[0]))
            click.echo(f"{name} ({reg.address}): {bus.read(sid, name)}")
    finally:
        bus.close()
        if world:
            world.close()


@servo.command("write")
@click.argument("sid", type=int)
@click.argument("register")
@click.argument("value", type=int)
@click.option("--model", "model_name", default=None)
@_with_bus_options
def servo_write(sid, register, value, model_name, port, bus_name, baud, config_path):
    """Write one register by name (EEPROM registers are unlocked and re-locked)."""
    config = _load(config_path)
    model = _model_arg(config, model_name, sid, bus_name)
    bus, world = _open_bus(config, port, bus_name, baud, {sid: model})
    try:
        try:
            model.family.register(register)
        except KeyError as e:
            raise click.BadParameter(str(e.args[0]))
        bus.write(sid, register, value)
        click.echo(f"{register} := {value}")
    finally:
        bus.close()
        if world:
            world.close()


# -- run --------------------------------------------------------------------------------------------
def _status_line(loop) -> str:
    st = loop.stats
    late = st.lateness_ns[-50:]
    rate = 1e9 / loop.period_ns
    p99 = (sorted(late)[int(0.99 * (len(late) - 1))] / 1e6) if late else 0.0
    bat = f"{loop.battery_v:.2f} V" if loop.battery_v == loop.battery_v else "-"
    c = loop.last_command
    return (f"\r{loop.state.value:9s} tick {loop.tick:6d}  {rate:.0f} Hz  late p99 {p99:5.2f} ms  "
            f"overruns {st.overruns}  battery {bat}  cmd {c.vx:+.2f} {c.vy:+.2f} {c.wz:+.2f}   ")


@main.command()
@config_option
@click.option("--sim", is_flag=True, help="run on the simulated robot (servos, IMU, battery)")
@click.option("--policy", "policy_path", default=None, type=click.Path(dir_okay=False),
              help="ONNX policy (default: policy.file from the config)")
@click.option("--duration", type=float, default=None, help="seconds, then a graceful shutdown")
@click.option("--log-dir", default=None, type=click.Path(file_okay=False), help="MCAP session logs here")
@click.option("--no-log", is_flag=True, help="do not record an MCAP log")
@click.option("--vx", type=float, default=0.0, help="fixed command when teleop is off")
@click.option("--vy", type=float, default=0.0)
@click.option("--wz", type=float, default=0.0)
@click.option("--no-teleop", is_flag=True, help="ignore UDP teleop; use the fixed command")
@click.option("--quiet", is_flag=True, help="no live status line")
def run(config_path, sim, policy_path, duration, log_dir, no_log, vx, vy, wz, no_teleop, quiet):
    """Run the 50 Hz control loop: stand up, walk on commands, shut down on SIGINT/SIGTERM."""
    from . import daemon
    config = _load(config_path)
    summary = daemon.run(config, sim=sim, policy_path=policy_path, duration=duration, log_dir=log_dir,
                         record=not no_log, fixed=(vx, vy, wz), teleop=not no_teleop,
                         status=None if quiet else (lambda loop: click.echo(_status_line(loop), nl=False,
                                                                           err=True)))
    click.echo("", err=True)
    click.echo(daemon.format_summary(summary))
    sys.exit(0 if summary["final_state"] == "SHUTDOWN" and not summary["crashed"] else 1)


# -- teleop -----------------------------------------------------------------------------------------
@main.group(invoke_without_command=True)
@click.option("--host", default="127.0.0.1")
@click.option("--port", type=int, default=8830)
@click.option("--key", "key_file", default=None, type=click.Path(dir_okay=False), help="shared HMAC key file")
@click.option("--rate", type=float, default=25.0, help="send rate, 20..50 Hz")
@click.pass_context
def teleop(ctx, host, port, key_file, rate):
    """Keyboard teleop: WASD vx/vy, Q/E wz, space stand, x e-stop, r reset."""
    from .teleop.client import Sender, keyboard
    from .teleop.wire import load_key
    ctx.obj = Sender(host, port, load_key(key_file) if key_file else None)
    if ctx.invoked_subcommand is None:
        if not 20 <= rate <= 50:
            raise click.BadParameter("rate must be 20..50 Hz", param_hint="--rate")
        keyboard(ctx.obj, rate)


@teleop.command("send")
@click.option("--vx", type=float, default=0.0)
@click.option("--vy", type=float, default=0.0)
@click.option("--wz", type=float, default=0.0)
@click.option("--mode", type=click.Choice(["walk", "stand", "sit"]), default="walk")
@click.option("--estop", is_flag=True)
@click.option("--reset", is_flag=True)
@click.option("--duration", type=float, default=0.0, help="keep sending at 25 Hz for this long")
@click.pass_obj
def teleop_send(sender, vx, vy, wz, mode, estop, reset, duration):
    """Send one command (or a stream for --duration seconds) and print the status reply."""
    import time as _t
    end = _t.monotonic() + duration
    while True:
        sender.send(vx=vx, vy=vy, wz=wz, mode=mode, estop=estop, reset=reset)
        st = sender.poll_status(0.2 if duration == 0 else 0.0)
        if _t.monotonic() >= end:
            break
        _t.sleep(0.04)
    st = sender.poll_status(0.2) or st
    click.echo(json.dumps(st) if st else "no status reply (is the daemon running and teleop enabled?)")
    sys.exit(0 if st else 1)


# -- policy -----------------------------------------------------------------------------------------
@main.group()
def policy():
    """ONNX policies and their mjlab contract."""


@policy.command("inspect")
@click.argument("file", type=click.Path(dir_okay=False))
@config_option
def policy_inspect(file, config_path):
    """Print the observation/action contract of FILE and check it against the robot."""
    from .control.contract import ContractError, verify_against_config
    from .control.policy import Policy
    config = _load(config_path)
    p = Policy.load(file, set(config.joints), config.policy.contract)
    click.echo(p.contract.describe())
    try:
        verify_against_config(p.contract, config)
        click.echo("matches the robot description")
    except ContractError as e:
        click.echo(str(e))
        sys.exit(1)


# -- imu --------------------------------------------------------------------------------------------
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
    from .imu.mpu6050 import MPU6050
    from .timebase import RealClock
    config = _load(config_path)
    clock = RealClock()
    world = None
    if sim:
        from .sim.world import SimWorld
        world = SimWorld(config, clock, register=False)
        bus = world.imu
    else:
        from .imu.transports import open_transport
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


# -- logs and replay ---------------------------------------------------------------------------------
@main.group("log")
def log_group():
    """MCAP session logs."""


@log_group.command("recover")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", default=None, help="default: FILE with .recovered.mcap")
def log_recover(file, output):
    """Rebuild an unfinished (killed) log into a valid, indexed MCAP file."""
    from .logs.replay import recover
    out = output or file.rsplit(".mcap", 1)[0] + ".recovered.mcap"
    r = recover(file, out)
    click.echo(f"{r['messages']} messages -> {out}{' (torn tail dropped)' if r['truncated'] else ''}")


@main.group()
def replay():
    """Inspect and re-run logged sessions."""


@replay.command("info")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True)
def replay_info(file, as_json):
    """Duration, ticks, achieved rate, overruns, faults, and the timeline of states."""
    from .logs.replay import info
    r = info(file)
    if as_json:
        click.echo(json.dumps(r, indent=2))
        return
    click.echo(f"{file}: {r['duration_s']:.1f} s, {r['ticks']} ticks, {r['rate_hz']:.2f} Hz, "
               f"{r['overruns']} overruns, lateness p50/p99 {r['lateness_ms_p50']} / {r['lateness_ms_p99']} ms")
    for tick, a, b, why in r["states"]:
        click.echo(f"  tick {tick:6d}: {a} -> {b} ({why})")
    click.echo("messages: " + ", ".join(f"{k} {v}" for k, v in sorted(r["messages"].items())))
    if r["faults"]:
        click.echo("faults: " + "; ".join(r["faults"]))


@replay.command("policy")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--policy", "policy_path", default=None, help="the new export to compare (default: the logged one)")
@config_option
def replay_policy(file, policy_path, config_path):
    """Re-run a policy on the logged observations; report per-joint action divergence."""
    from . import runtime as rtm
    from .logs.replay import metadata, policy_divergence
    config = _load(config_path)
    path = policy_path or metadata(file).get("session", {}).get("policy_file")
    r = policy_divergence(file, rtm.load_policy(config, path))
    click.echo(f"{r['steps']} steps; max |diff| {r.get('overall_max', 0):.6f}")
    for j, v in r["max_abs"].items():
        click.echo(f"  {j:10s} max {v:.6f}  mean {r['mean_abs'][j]:.6f}")


@replay.command("export")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--csv", "csv_dir", required=True, type=click.Path(file_okay=False))
@click.option("--topics", default=None, help="comma-separated, e.g. /command,/timing")
def replay_export(file, csv_dir, topics):
    """Write one CSV per topic."""
    from .logs.replay import export_csv
    for f in export_csv(file, csv_dir, topics.split(",") if topics else None):
        click.echo(f)


@servo.command("torque")
@click.argument("state", type=click.Choice(["on", "off"]))
@click.argument("ids", type=int, nargs=-1)
@click.option("--all", "all_buses", is_flag=True, help="every configured bus (broadcast; works with missing servos)")
@click.option("--yes", is_flag=True, help="do not ask (scripts, ExecStopPost)")
@_with_bus_options
def servo_torque(state, ids, all_buses, yes, port, bus_name, baud, config_path):
    """Torque on or off: given IDs on one bus, or every servo with --all (broadcast)."""
    from .feetech.bus import FeetechBus
    from .feetech.errors import FeetechError
    from .feetech.tables import BROADCAST_ID
    config = _load(config_path)
    value = b"\x01" if state == "on" else b"\x00"
    if state == "on" and not yes:
        click.confirm("Torque ON: the servos will hold (or move to) their goal positions. Continue?", abort=True)
    if all_buses:
        failed = []
        for name, bc in config.buses.items():
            try:
                bus, world = _open_bus(config, None, name, None)
            except FeetechError as e:
                failed.append(f"{name}: {e}")
                continue
            try:
                for _ in range(2):  # broadcast has no reply: send twice against a corrupted byte
                    bus.write_raw(BROADCAST_ID, 40, value)
                click.echo(f"bus {name}: torque {state} (broadcast)")
            except FeetechError as e:
                failed.append(f"{name}: {e}")
            finally:
                bus.close()
                if world:
                    world.close()
        for f in failed:
            click.echo(f"error: {f}", err=True)
        sys.exit(1 if failed else 0)
    if not ids:
        raise click.UsageError("give servo IDs or --all")
    bus, world = _open_bus(config, port, bus_name, baud)
    try:
        for sid in ids:
            bus.servos[sid] = _model_arg(config, None, sid, bus_name)
            bus.write(sid, "torque_enable", 1 if state == "on" else 0)
            click.echo(f"{sid}: torque {state}")
    finally:
        bus.close()
        if world:
            world.close()


# -- doctor and service -----------------------------------------------------------------------------
@main.command()
@config_option
@click.option("--sim", is_flag=True, help="check against the simulated robot")
def doctor(config_path, sim):
    """Check ports, servos, IMU, policy, log directory, real-time permission and CPU governor."""
    from .service.doctor import FAIL, format_table, run_checks
    config = _load(config_path)
    world = None
    if sim:
        from .sim.world import SimWorld
        from .timebase import RealClock
        world = SimWorld(config, RealClock())
        config = config.with_ports(world.port_urls())
    try:
        checks = run_checks(config, imu_bus=world.imu if world else None, sim=sim,
                            clock=world.clock if world else None)
    finally:
        if world:
            world.close()
    click.echo(format_table(checks))
    failed = [c for c in checks if c.status == FAIL]
    click.echo(f"{len(failed)} check(s) failed" if failed else "all checks passed")
    sys.exit(1 if failed else 0)


@main.group()
def service():
    """Install or remove the systemd service (needs root; --dry-run shows the steps)."""


@service.command("install")
@config_option
@click.option("--dry-run", is_flag=True)
def service_install(config_path, dry_run):
    """venv in /opt/spiderbot, config in /etc/spiderbot, unit and udev rules, reload systemd and udev."""
    from .robot.config import default_config_path
    from .service.install import execute, install_steps
    sys.exit(execute(install_steps(config_path or default_config_path()), dry_run, click.echo))


@service.command("uninstall")
@click.option("--dry-run", is_flag=True)
def service_uninstall(dry_run):
    """Stop, disable and remove the service (config, calibration and logs are kept)."""
    from .service.install import execute, uninstall_steps
    sys.exit(execute(uninstall_steps(), dry_run, click.echo))


# -- bench ------------------------------------------------------------------------------------------
@main.group()
def bench():
    """Benchmarks for the performance targets (figures, not pass/fail)."""


@bench.command("bus")
@config_option
@click.option("--ticks", type=int, default=300)
@click.option("--json", "as_json", is_flag=True)
def bench_bus(config_path, ticks, as_json):
    """One tick of servo I/O on the simulated buses with realistic timing, vs the model and the SDK."""
    from .bench import bus as b
    r = b.run(_load(config_path), ticks)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))


@bench.command("loop")
@config_option
@click.option("--seconds", type=float, default=10.0)
@click.option("--json", "as_json", is_flag=True)
def bench_loop(config_path, seconds, as_json):
    """Control-loop CPU by phase, lateness at 50 Hz, and the highest sustained rate vs the bus model."""
    from .bench import loop as b
    r = b.run(_load(config_path), seconds)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))


@bench.command("imu")
@config_option
@click.option("--json", "as_json", is_flag=True)
def bench_imu(config_path, as_json):
    """IMU read + filter CPU per control tick (FIFO mode)."""
    from .bench import imu as b
    r = b.run(_load(config_path))
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))


@bench.command("log")
@config_option
@click.option("--seconds", type=float, default=20.0)
@click.option("--json", "as_json", is_flag=True)
def bench_log(config_path, seconds, as_json):
    """Logging cost per tick in the loop thread, and bytes per hour."""
    from .bench import logging as b
    r = b.run(_load(config_path), seconds)
    click.echo(json.dumps(r, indent=2) if as_json else b.report(r))


if __name__ == "__main__":
    main()
