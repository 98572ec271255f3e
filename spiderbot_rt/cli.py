"""The ``spiderbot-rt`` command line. Thin: every command calls into the packages below it."""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading

import click

from .yamlsrc import ConfigError


def _load(config_path: str | None):
    from .robot.calibration import load_robot_config
    from .robot.config import default_config_path
    return load_robot_config(config_path or default_config_path())


class _Group(click.Group):
    """Turn expected errors into one clear line and a non-zero exit instead of a traceback."""

    def invoke(self, ctx):
        from .control.contract import ContractError
        from .control.policy import PolicyError
        from .feetech.errors import FeetechError
        from .imu.mpu6050 import ImuError
        from .robot.hardware import RobotError
        from .robot.calibrate import CalibrationError
        from .robot.setup import SetupError
        try:
            return super().invoke(ctx)
        except (ConfigError, FeetechError, RobotError, SetupError, ImuError, PolicyError, ContractError,
                CalibrationError) as e:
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
@click.option("--bus", "only", multiple=True, help="serve only this bus (repeatable; default all)")
def sim_bus(config_path, only):
    """Serve the simulated buses on pseudo-terminals: prints '<bus> <pty>' per bus, serves until SIGINT."""
    from .sim.pty_server import PtyBus
    from .sim.world import SimWorld
    from .timebase import RealClock, reduce_timer_slack
    reduce_timer_slack()  # replies due at the modelled time, not 50 us later
    config = _load(config_path)
    world = SimWorld(config, RealClock(), register=False)
    unknown = [b for b in only if b not in world.wires]
    if unknown:
        raise click.BadParameter(f"no bus {unknown[0]!r} ({', '.join(world.wires)})", param_hint="--bus")
    servers = [PtyBus(name, wire, config.buses[name].baud, world.clock).start()
               for name, wire in world.wires.items() if not only or name in only]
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


@contextlib.contextmanager
def _bus_session(config, port: str | None, bus_name: str | None, baud: int | None, servos: dict | None = None):
    """A bus for one command, closed (with its simulated robot, for sim:// ports) however it ends."""
    bus, world = _open_bus(config, port, bus_name, baud, servos)
    try:
        yield bus
    finally:
        bus.close()
        if world:
            world.close()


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


def _options(opts):
    """A decorator applying a shared list of click options, in order."""
    def decorate(f):
        for opt in reversed(opts):
            f = opt(f)
        return f
    return decorate


_with_bus_options = _options(bus_options)


@servo.command("ping")
@click.argument("ids", type=int, nargs=-1, required=True)
@click.option("--model", "model_name", default=None, help="servo model if the ID is not configured")
@_with_bus_options
def servo_ping(ids, model_name, port, bus_name, baud, config_path):
    """PING servo IDs and print their model number."""
    from .feetech.tables import MODELS_BY_NUMBER, decode_error_bits
    config = _load(config_path)
    failed = False
    with _bus_session(config, port, bus_name, baud) as bus:
        for sid in ids:
            err = bus.ping(sid)
            if err is None:
                click.echo(f"{sid}: no reply")
                failed = True
                continue
            bus.servos[sid] = _model_arg(config, model_name, sid, bus_name)
            number = bus.read(sid, "model_number")
            known = MODELS_BY_NUMBER.get(number)
            click.echo(f"{sid}: model {number} ({known.name if known else 'unknown'}), "
                       f"errors: {', '.join(decode_error_bits(err)) or 'none'}")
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
    with _bus_session(config, port, bus_name, baud, {sid: model}) as bus:
        for name in registers:
            try:
                reg = model.family.register(name)
            except KeyError as e:
                raise click.BadParameter(str(e.args[0]))
            click.echo(f"{name} ({reg.address}): {bus.read(sid, name)}")


@servo.command("write")
@click.argument("sid", type=int)
@click.argument("register")
@click.argument("value", type=int)
@click.option("--model", "model_name", default=None)
@click.option("--yes", is_flag=True, help="do not ask")
@_with_bus_options
def servo_write(sid, register, value, model_name, yes, port, bus_name, baud, config_path):
    """Write one register by name (EEPROM registers are unlocked and re-locked)."""
    config = _load(config_path)
    model = _model_arg(config, model_name, sid, bus_name)
    with _bus_session(config, port, bus_name, baud, {sid: model}) as bus:
        try:
            reg = model.family.register(register)
        except KeyError as e:
            raise click.BadParameter(str(e.args[0]))
        current = bus.read(sid, register)
        where = "EEPROM, unlocked and re-locked" if reg.area != "ram" else "RAM"
        _confirm([f"servo {sid} {register} ({where}): {current} -> {value}"] if current != value else [], yes)
        bus.write(sid, register, value)
        click.echo(f"{register} := {value}")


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
                         status=None if quiet or not sys.stderr.isatty() else
                         (lambda loop: click.echo(_status_line(loop), nl=False, err=True)))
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


@teleop.command("gamepad")
@click.option("--device", default=None, help="/dev/input/eventN (default: the first gamepad)")
@click.pass_obj
def teleop_gamepad(sender, device):
    """Drive with a gamepad (evdev): left stick vx/vy, right stick wz, hold A as deadman."""
    from .teleop.gamepad import run as run_gamepad
    try:
        run_gamepad(sender, device, echo=click.echo)
    except RuntimeError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        sender.send(mode="stand")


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


@imu.command("calibrate")
@config_option
@click.option("--sim", is_flag=True, help="rehearse on the simulated sensor (turned for you)")
@click.option("--seconds", type=float, default=2.0, help="averaging time per position")
@click.option("--yes", is_flag=True)
def imu_calibrate(config_path, sim, seconds, yes):
    """Six-position accelerometer calibration (offset and scale per axis) into imu.calibration_file."""
    import math as _m
    from .imu import calibration as icl
    from .imu.mpu6050 import MPU6050
    from .timebase import RealClock, SimClock
    config = _load(config_path)
    path = config.resolve(config.imu.calibration_file)
    if not path:
        raise click.UsageError("the config has no imu.calibration_file")
    world = None
    if sim:
        from .sim.world import SimWorld
        world = SimWorld(config, SimClock(), register=False)
        clock, bus = world.clock, world.imu
    else:
        from .imu.transports import open_transport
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
    r = policy_divergence(file, rtm.load_policy(config, path),
                          progress=lambda i: click.echo(f"\r{i} observations", nl=False, err=True))
    click.echo("", err=True)
    click.echo(f"{r['steps']} steps; max |diff| {r.get('overall_max', 0):.6f}")
    for j, v in r["max_abs"].items():
        click.echo(f"  {j:10s} max {v:.6f}  mean {r['mean_abs'][j]:.6f}")


@replay.command("sim")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@config_option
@click.option("--rate", type=float, default=1.0, help="playback speed (ros2 bag play -r)")
@click.option("--start-offset", type=float, default=0.0, help="seconds into the log to start from")
@click.option("--realtime", is_flag=True, help="run in real time (default: simulated clock, fast)")
@click.option("--log-dir", default=None, type=click.Path(file_okay=False), help="record the replayed run")
def replay_sim_cmd(file, config_path, rate, start_offset, realtime, log_dir):
    """Drive the simulated robot with the logged commands through the real loop."""
    from .daemon import format_summary
    from .logs.replay_sim import replay_sim
    config = _load(config_path)
    with click.progressbar(length=100, label="replaying", file=sys.stderr) as bar:
        last = [0]

        def progress(i, n):
            pct = int(100 * i / max(1, n))
            bar.update(pct - last[0])
            last[0] = pct
        s = replay_sim(config, file, start_offset_s=start_offset, rate=rate, realtime=realtime,
                       record_dir=log_dir, progress=progress)
    s["crashed"] = False
    click.echo(format_summary(s))


@replay.command("plot")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False))
def replay_plot(file, out_dir):
    """PNGs: commanded vs achieved proxies, joint targets vs positions, lateness, battery."""
    from .logs.plots import plot
    try:
        for f in plot(file, out_dir):
            click.echo(f)
    except RuntimeError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)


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
    from .feetech.errors import FeetechError
    from .feetech.tables import BROADCAST_ID
    config = _load(config_path)
    value = b"\x01" if state == "on" else b"\x00"
    if state == "on" and not yes:
        click.confirm("Torque ON: the servos will hold (or move to) their goal positions. Continue?", abort=True)
    if all_buses:
        failed = []
        for name in config.buses:
            try:
                with _bus_session(config, None, name, None) as bus:
                    for _ in range(2):  # broadcast has no reply: send twice against a corrupted byte
                        bus.write_raw(BROADCAST_ID, 40, value)
                click.echo(f"bus {name}: torque {state} (broadcast)")
            except FeetechError as e:  # one bus down must not keep torque on the other
                failed.append(f"{name}: {e}")
        for f in failed:
            click.echo(f"error: {f}", err=True)
        sys.exit(1 if failed else 0)
    if not ids:
        raise click.UsageError("give servo IDs or --all")
    with _bus_session(config, port, bus_name, baud) as bus:
        for sid in ids:
            bus.servos[sid] = _model_arg(config, None, sid, bus_name)
            bus.write(sid, "torque_enable", 1 if state == "on" else 0)
            click.echo(f"{sid}: torque {state}")


def _confirm(lines: list[str], yes: bool, question: str = "Write these changes?", header: str = "") -> None:
    """Every command that writes shows what it will change and asks; --yes for scripts."""
    if not lines:
        click.echo("nothing to change")
        sys.exit(0)
    if header:
        click.echo(header)
    for line in lines:
        click.echo(line)
    if not yes and not click.confirm(question, default=False):
        click.echo("aborted, nothing written")
        sys.exit(1)


def _bauds(baud_opt: str | None, bus) -> list[int]:
    from .feetech.tables import BAUD_CODES
    if baud_opt in (None, ""):
        return [bus.baud]
    if baud_opt == "all":
        return list(BAUD_CODES.values())
    try:
        return [int(b) for b in baud_opt.split(",")]
    except ValueError:
        raise click.BadParameter("a baud, a comma-separated list, or 'all'", param_hint="--baud")


@servo.command("scan")
@click.option("--port", default=None)
@click.option("--bus", "bus_name", default=None)
@click.option("--baud", "baud_opt", default=None, help="'all' (Feetech's table), a baud, or a list")
@click.option("--ids", default="0-253", help="ID range, e.g. 0-20")
@click.option("--json", "as_json", is_flag=True)
@config_option
def servo_scan(port, bus_name, baud_opt, ids, as_json, config_path):
    """Find every servo: broadcast PING (STS) and an ID sweep (SCS), at one or all bauds."""
    from .feetech.scan import check_against_config, scan
    config = _load(config_path)
    with _bus_session(config, port, bus_name, None) as bus:
        lo, _, hi = ids.partition("-")
        id_range = range(int(lo), int(hi or lo) + 1)
        bauds = _bauds(baud_opt, bus)
        with click.progressbar(length=len(bauds) * len(id_range), label="scanning", file=sys.stderr) as bar:
            last = [0]

            def progress(done, total, baud):
                bar.update(done - last[0])
                last[0] = done
            found = scan(bus, bauds, id_range, progress)
        name = bus_name or next((n for n, b in config.buses.items() if b.port == (port or b.port)), None)
        if name in config.buses:
            check_against_config(found, config, name)
    if as_json:
        click.echo(json.dumps([f.as_dict() for f in found], indent=2))
        return
    click.echo(f"{'ID':>3}  {'baud':>7}  {'model':7s} {'fw':5s} {'byte order':20s} {'pos':>5} {'V':>5} {'C':>3}  errors / problems")
    for f in found:
        from .feetech.tables import decode_error_bits
        errs = ", ".join(decode_error_bits(f.error_bits) + f.problems) or "-"
        v = f"{f.voltage:.1f}" if f.voltage is not None else "-"
        click.echo(f"{f.id:3d}  {f.baud:7d}  {f.model:7s} {f.firmware:5s} {f.byte_order:20s} "
                   f"{f.position if f.position is not None else '-':>5} {v:>5} "
                   f"{f.temperature if f.temperature is not None else '-':>3}  {errs}")
    if not found:
        click.echo("no servos found (power? baud? try --baud all)")


@contextlib.contextmanager
def _lone_servo(config_path, port, bus_name, baud_opt):
    """(bus, the one servo found, its model); refused unless exactly one servo answers."""
    from .feetech.tables import model_by_name
    from .robot.setup import only_one
    config = _load(config_path)
    with _bus_session(config, port, bus_name, None) as bus:
        found = only_one(bus, _bauds(baud_opt, bus) if baud_opt else None)
        yield bus, found, model_by_name(found.model)


_with_lone_servo_options = _options([click.option("--yes", is_flag=True), click.option("--port", default=None),
                                     click.option("--bus", "bus_name", default=None), config_option])


@servo.command("set-id")
@click.argument("new_id", type=int)
@click.option("--baud", "baud_opt", default="all", help="bauds to look for the servo at (default all)")
@_with_lone_servo_options
def servo_set_id(new_id, baud_opt, yes, port, bus_name, config_path):
    """Give the one connected servo a new ID (refused unless exactly one servo answers)."""
    from .robot.setup import set_id
    with _lone_servo(config_path, port, bus_name, baud_opt) as (bus, f, model):
        _confirm([f"servo ID {f.id} ({f.model}, {f.baud} baud): id {f.id} -> {new_id}"], yes)
        set_id(bus, f, new_id, model)
        click.echo(f"ID {new_id}: written, locked and read back")


@servo.command("set-baud")
@click.argument("baud", type=int)
@click.option("--search", "baud_opt", default="all", help="bauds to look for the servo at (default all)")
@_with_lone_servo_options
def servo_set_baud(baud, baud_opt, yes, port, bus_name, config_path):
    """Set the one connected servo's baud (refused unless exactly one servo answers)."""
    from .robot.setup import set_baud
    with _lone_servo(config_path, port, bus_name, baud_opt) as (bus, f, model):
        _confirm([f"servo ID {f.id} ({f.model}): baud {f.baud} -> {baud}"], yes)
        set_baud(bus, f.id, model, baud)
        click.echo(f"ID {f.id} now at {baud} baud: written, locked and read back")


@servo.command("setup")
@click.option("--bus", "bus_name", default=None, help="set up only the joints of this bus")
@click.option("--sim-fresh", is_flag=True, help="rehearse on twelve simulated new servos (all ID 1)")
@click.option("--yes", is_flag=True, help="do not wait for Enter between servos")
@config_option
def servo_setup(bus_name, sim_fresh, yes, config_path):
    """Guided: connect one servo at a time; each becomes its joint (ID, baud, verified)."""
    from .robot.setup import SetupError, setup_joint
    config = _load(config_path)
    joints = [j for j in config.joints.values() if bus_name in (None, j.bus)]
    rehearsal = _FreshServos(config) if sim_fresh else None
    done = []
    try:
        for n, j in enumerate(joints, 1):
            if rehearsal:
                rehearsal.connect(j)
            prompt = (f"[{n}/{len(joints)}] connect ONLY the servo for {j.name} ({j.model.name}) to the "
                      f"{j.bus} board, then press Enter")
            if yes:
                click.echo(prompt.split(", then")[0])
            else:
                click.prompt(prompt, default="", show_default=False)
            try:
                with _bus_session(config, rehearsal.url(j.bus) if rehearsal else None, j.bus, None) as bus:
                    r = setup_joint(bus, j, config.buses[j.bus].baud)
                click.echo(f"  {j.name}: ID {r.old_id} @ {r.old_baud} -> ID {r.new_id} @ {r.baud}, verified")
                done.append(r)
            except SetupError as e:
                click.echo(f"  {j.name}: {e}", err=True)
                sys.exit(1)
    finally:
        if rehearsal:
            rehearsal.close()
    click.echo(f"{len(done)} servo(s) set up")


class _FreshServos:
    """A rehearsal: new servos (ID 1, factory settings), connected one at a time to their board."""

    def __init__(self, config):
        from .sim.port import register_bus
        from .sim.wire import SimWire
        from .timebase import SimClock
        self.clock = SimClock()  # a rehearsal need not wait for timeouts in real time
        self.wires = {b: SimWire() for b in config.buses}
        for name, w in self.wires.items():
            register_bus(f"fresh-{name}", w, self.clock)

    def connect(self, joint) -> None:
        from .sim.servo import SimServo
        for w in self.wires.values():
            w.servos.clear()  # the ones already set up are unplugged for the next one
        self.wires[joint.bus].add(SimServo(joint.model, 1))

    def url(self, bus: str) -> str:
        return f"sim://fresh-{bus}"

    def close(self) -> None:
        from .sim.port import unregister_bus
        for name in self.wires:
            unregister_bus(f"fresh-{name}")


@servo.command("monitor")
@click.option("--sim", is_flag=True)
@click.option("--count", type=int, default=0, help="stop after N refreshes (0: until Ctrl-C)")
@click.option("--rate", type=float, default=20.0)
@config_option
def servo_monitor(sim, count, rate, config_path):
    """Live table of every configured joint: counts, radians, load, voltage, temperature, errors."""
    import time as _t
    from .feetech.tables import decode_error_bits
    from .robot.hardware import Robot
    from .timebase import RealClock
    config = _load(config_path)
    clock = RealClock()
    world = None
    if sim:
        from .sim.world import SimWorld
        world = SimWorld(config, clock)
        config = config.with_ports(world.port_urls())
    robot = Robot(config, clock)
    robot.configure(verify=False)
    n = 0
    try:
        while count == 0 or n < count:
            s = robot.read()
            # one full health sweep per screen: the round robin visits one servo per bus per read
            lines = [f"{'joint':9s} {'counts':>6} {'rad':>7} {'load':>6} {'V':>5} {'C':>4}  errors"]
            for i, name in enumerate(robot.names):
                h = s.health[name]
                ok = s.responded[i]
                errs = ", ".join(decode_error_bits(int(s.error_bits[i]))) or "-"
                lines.append(f"{name:9s} {int(s.counts[i]) if ok else '-':>6} "
                             f"{s.position[i]:+7.3f} {h.load:+6.2f} {h.voltage:5.1f} {h.temperature:4.0f}  "
                             f"{errs if ok else 'NO REPLY'}")
            if count == 0:
                click.echo("\x1b[H\x1b[2J" + "\n".join(lines))
            elif n == count - 1:
                click.echo("\n".join(lines))
            n += 1
            _t.sleep(1.0 / rate)
    except KeyboardInterrupt:
        pass
    finally:
        robot.close()
        if world:
            world.close()


@servo.command("dump")
@click.argument("sid", type=int)
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None)
@click.option("--model", "model_name", default=None)
@_with_bus_options
def servo_dump(sid, output, model_name, port, bus_name, baud, config_path):
    """The whole register image of one servo as YAML."""
    import yaml
    from .robot.setup import dump
    config = _load(config_path)
    model = _model_arg(config, model_name, sid, bus_name)
    with _bus_session(config, port, bus_name, baud, {sid: model}) as bus:
        text = yaml.safe_dump(dump(bus, sid, model), sort_keys=False)
    if output:
        with open(output, "w") as f:
            f.write(text)
        click.echo(f"wrote {output}")
    else:
        click.echo(text, nl=False)


@servo.command("restore")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--id", "sid", type=int, default=None, help="target ID (default: the image's)")
@click.option("--yes", is_flag=True)
@_with_bus_options
def servo_restore(file, sid, yes, port, bus_name, baud, config_path):
    """Write back the settings of a dumped image (shows the differences first)."""
    import yaml
    from .feetech.tables import model_by_name
    from .robot.setup import apply_plan, restore_plan
    config = _load(config_path)
    with open(file) as f:
        image = yaml.safe_load(f)
    if not isinstance(image, dict) or "registers" not in image or "model" not in image:
        raise click.BadParameter(f"{file}: not a servo dump (expected id, model, registers)")
    sid = image["id"] if sid is None else sid
    model = model_by_name(image["model"])
    with _bus_session(config, port, bus_name, baud, {sid: model}) as bus:
        plan = restore_plan(bus, sid, model, image)
        _confirm([f"  servo {sid} {name}: {cur} -> {new}" for name, cur, new in plan], yes)
        apply_plan(bus, sid, plan)
        click.echo(f"{len(plan)} register(s) restored and read back")


# -- calibrate --------------------------------------------------------------------------------------
@main.group()
def calibrate():
    """Joint calibration (written to the calibration file, not the robot description)."""


def _calibration_robot(config_path, sim):
    from .robot.calibration import calibration_path, load_calibration
    from .robot.hardware import Robot
    from .timebase import RealClock
    config = _load(config_path)
    path = calibration_path(config)
    if not path:
        raise click.UsageError("the config has no calibration_file")
    world = None
    clock = RealClock()
    if sim:
        from .sim.world import SimWorld
        from .timebase import SimClock
        clock = SimClock()  # a rehearsal: waits (settling after a nudge) cost no real time
        world = SimWorld(config, clock)
        config = config.with_ports(world.port_urls())
    robot = Robot(config, clock)
    robot.configure()
    from .robot.calibrate import merge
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
    from .robot import calibrate as cal
    from .robot.calibration import save_calibration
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
    from .robot import calibrate as cal
    from .robot.calibration import save_calibration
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
    import time as _t
    from .robot import calibrate as cal
    from .robot.calibration import save_calibration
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


@calibrate.command("verify")
@config_option
@click.option("--sim", is_flag=True)
def calibrate_verify(config_path, sim):
    """Compare the servos' EEPROM settings and the calibration with the files."""
    from .robot import calibrate as cal
    config, robot, world, path, old = _calibration_robot(config_path, sim)
    try:
        problems = cal.verify(robot, config, old)
    finally:
        _finish(robot, world)
    for p in problems:
        click.echo(f"MISMATCH {p}")
    click.echo(f"{len(problems)} mismatch(es)" if problems else "servos match the files")
    sys.exit(1 if problems else 0)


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
@click.option("--pty", is_flag=True, help="emulate the servos in sim-bus processes over ptys")
@click.option("--json", "as_json", is_flag=True)
def bench_loop(config_path, seconds, pty, as_json):
    """Control-loop CPU by phase, lateness at 50 Hz, and the highest sustained rate vs the bus model."""
    from .bench import loop as b
    r = b.run(_load(config_path), seconds, pty)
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
