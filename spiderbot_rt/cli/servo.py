"""``servo ...``: one servo or one bus at a time (ping, read, write, scan, setup, ...)."""

from __future__ import annotations

import collections
import contextlib
import json
import sys

import click

from ..display import num

from .base import (_bauds, _bus_session, _confirm, _load, _model_arg, _options, _with_bus_options, config_option,
                   id_range, json_option, main, sim_option)



@main.group()
def servo():
    """Talk to servos on one bus (setup and calibration: see 'calibrate')."""


@servo.command("ping")
@click.argument("ids", type=click.IntRange(0, 253), nargs=-1, required=True)
@click.option("--model", "model_name", default=None, show_default=False,
              help="servo model sc15|st3215 (default: the configured joint's)")
@_with_bus_options
def servo_ping(ids, model_name, port, bus_name, baud, sim, config_path):
    """PING servo IDs and print their model number."""
    from ..feetech.tables import MODELS_BY_NUMBER, decode_error_bits
    config = _load(config_path)
    failed = False
    with _bus_session(config, port, bus_name, baud, sim=sim) as bus:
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
@click.argument("sid", type=click.IntRange(0, 253))
@click.argument("registers", nargs=-1, required=True)
@click.option("--model", "model_name", default=None, show_default=False,
              help="servo model sc15|st3215 (default: the configured joint's)")
@_with_bus_options
def servo_read(sid, registers, model_name, port, bus_name, baud, sim, config_path):
    """Read registers by name, e.g. 'servo read 2 present_position present_voltage' (raw, and in
    physical units: rad at the configured joint, V, C, %)."""
    from ..robot.units import physical
    config = _load(config_path)
    model = _model_arg(config, model_name, sid, bus_name)
    joint = next((j for j in config.joints.values() if j.id == sid and bus_name in (None, j.bus)
                  and j.model is model), None)
    with _bus_session(config, port, bus_name, baud, {sid: model}, sim=sim) as bus:
        for name in registers:
            try:
                reg = model.family.register(name)
            except KeyError as e:
                raise click.BadParameter(str(e.args[0]))
            raw = bus.read(sid, name)
            unit = physical(name, raw, model, joint)
            click.echo(f"{name} ({reg.address}): {raw}" + (f"  = {unit}" if unit else ""))


@servo.command("write")
@click.argument("sid", type=click.IntRange(0, 253))
@click.argument("register")
@click.argument("value", type=int)
@click.option("--model", "model_name", default=None, show_default=False,
              help="servo model sc15|st3215 (default: the configured joint's)")
@click.option("--yes", is_flag=True, help="do not ask for confirmation")
@_with_bus_options
def servo_write(sid, register, value, model_name, yes, port, bus_name, baud, sim, config_path):
    """Write one register by name (EEPROM registers are unlocked and re-locked)."""
    config = _load(config_path)
    model = _model_arg(config, model_name, sid, bus_name)
    with _bus_session(config, port, bus_name, baud, {sid: model}, sim=sim) as bus:
        try:
            reg = model.family.register(register)
        except KeyError as e:
            raise click.BadParameter(str(e.args[0]))
        current = bus.read(sid, register)
        where = "EEPROM, unlocked and re-locked" if reg.area != "ram" else "RAM"
        _confirm([f"servo {sid} {register} ({where}): {current} -> {value}"] if current != value else [], yes)
        bus.write(sid, register, value)
        click.echo(f"{register} := {value}")


@servo.command("torque")
@click.argument("state", type=click.Choice(["on", "off"]))
@click.argument("ids", type=click.IntRange(0, 253), nargs=-1)
@click.option("--all", "all_buses", is_flag=True, help="every configured bus (broadcast; works with missing servos)")
@click.option("--yes", is_flag=True, help="do not ask (scripts, ExecStopPost)")
@_with_bus_options
def servo_torque(state, ids, all_buses, yes, port, bus_name, baud, sim, config_path):
    """Torque on or off: given IDs on one bus, or every servo with --all (broadcast)."""
    from ..feetech.errors import FeetechError
    from ..robot.provisioning import broadcast_torque
    config = _load(config_path)
    if state == "on" and not yes:
        click.confirm("Torque ON: the servos will hold (or move to) their goal positions. Continue?", abort=True)
    if all_buses:
        failed = []
        for name in config.buses:
            try:
                with _bus_session(config, None, name, None, sim=sim) as bus:
                    broadcast_torque(bus, state == "on")
                click.echo(f"bus {name}: torque {state} (broadcast)")
            except FeetechError as e:  # one bus down must not keep torque on the other
                failed.append(f"{name}: {e}")
        for f in failed:
            click.echo(f"error: {f}", err=True)
        sys.exit(1 if failed else 0)
    if not ids:
        raise click.UsageError("give servo IDs or --all")
    with _bus_session(config, port, bus_name, baud, sim=sim) as bus:
        for sid in ids:
            bus.servos[sid] = _model_arg(config, None, sid, bus_name)
            bus.write(sid, "torque_enable", 1 if state == "on" else 0)
            click.echo(f"{sid}: torque {state}")


@servo.command("scan")
@click.option("--port", default=None, show_default=False, help="scan this port only (default: every configured bus)")
@click.option("--bus", "bus_name", default=None, show_default=False,
              help="scan this configured bus only (default: every configured bus)")
@click.option("--baud", "baud_opt", default=None, show_default=False,
              help="'all' (Feetech's table), a baud, or a comma-separated list (default: the bus's baud)")
@click.option("--ids", default="0-253", help="ID or ID range, e.g. 7 or 0-20 (broadcast replies are filtered too)")
@json_option
@sim_option
@config_option
def servo_scan(port, bus_name, baud_opt, ids, as_json, sim, config_path):
    """Find every servo on every configured bus: broadcast PING (STS) and an ID sweep (SCS)."""
    from .. import runtime
    from ..feetech.scan import check_against_config, scan
    config = _load(config_path)
    ids_ = id_range(ids)
    if port or bus_name:
        targets = [(bus_name or next((n for n, b in config.buses.items() if b.port == port), None), port)]
    else:
        targets = [(name, None) for name in config.buses]
    rows = []
    missing = []   # configured joints the scan covered (bus, baud, ID range) that did not answer
    with runtime.open_io(config, sim=sim, imu=False) as io:
        for name, p in targets:
            bus = io.bus(name, p)
            bauds = _bauds(baud_opt, bus)
            with click.progressbar(length=len(bauds) * len(ids_), label=f"scanning {name or p}",
                                   file=sys.stderr) as bar:
                last = [0]

                def progress(done, total, baud):
                    bar.update(done - last[0])
                    last[0] = done
                found = scan(bus, bauds, ids_, progress)
            joints = {}
            if name in config.buses:
                check_against_config(found, config, name)
                joints = {j.id: j.name for j in config.joints_on(name)}
                if config.buses[name].baud in bauds:
                    seen = {f.id for f in found}
                    missing += [f"{j.name} ({name} ID {j.id})" for j in config.joints_on(name)
                                if j.id in ids_ and j.id not in seen]
            rows += [dict(f.as_dict(), bus=name or p, joint=joints.get(f.id)) for f in found]
    # exit 0: every servo found is usable and every configured joint scanned for answered; 1 otherwise
    code = 1 if not rows or missing or any(r["problems"] for r in rows) else 0
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        sys.exit(code)
    click.echo(f"{'bus':6s} {'ID':>3}  {'joint':9s} {'baud':>7}  {'model':7s} {'fw':5s} {'order':6s} "
               f"{'pos':>5} {'V':>5} {'C':>3}  errors / problems")
    for r in rows:
        errs = ", ".join(r["errors"] + r["problems"] + r.get("warnings", [])) or "-"
        v = f"{r['voltage']:.1f}" if r["voltage"] is not None else "-"
        order = {"big-endian (SCS)": "SCS BE", "little-endian (STS)": "STS LE"}.get(r["byte_order"], "?")
        click.echo(f"{str(r['bus'])[:6]:6s} {r['id']:3d}  {r['joint'] or '-':9s} {r['baud']:7d}  {r['model']:7s} "
                   f"{r['firmware']:5s} {order:6s} {r['position'] if r['position'] is not None else '-':>5} "
                   f"{v:>5} {r['temperature'] if r['temperature'] is not None else '-':>3}  {errs}")
    if not rows:
        click.echo("no servos found (power? baud? try --baud all)")
    else:
        bad = sum(bool(r["problems"]) for r in rows)
        warned = sum(bool(r.get("warnings")) and not r["problems"] for r in rows)
        per_bus = ", ".join(f"{b} {n}" for b, n in collections.Counter(str(r["bus"]) for r in rows).items())
        click.echo(f"{len(rows)} servo{'' if len(rows) == 1 else 's'} found ({per_bus}): "
                   f"{len(rows) - bad - warned} ok, {warned} with warnings, {bad} with problems")
    if missing:
        click.echo(f"configured but silent: {', '.join(missing)}")
    sys.exit(code)


@contextlib.contextmanager
def _lone_servo(config_path, port, bus_name, baud_opt, sim=False):
    """(bus, the one servo found, its model); refused unless exactly one servo answers."""
    from ..feetech.tables import model_by_name
    from ..robot.provisioning import only_one
    config = _load(config_path)
    with _bus_session(config, port, bus_name, None, sim=sim) as bus:
        found = only_one(bus, _bauds(baud_opt, bus) if baud_opt else None)
        yield bus, found, model_by_name(found.model)


_with_lone_servo_options = _options([
    click.option("--yes", is_flag=True, help="do not ask for confirmation"),
    click.option("--port", default=None, show_default=False, help="serial port (default: the configured bus's)"),
    click.option("--bus", "bus_name", default=None, show_default=False, help="configured bus (default: the first)"),
    sim_option, config_option])


@servo.command("set-id")
@click.argument("new_id", type=click.IntRange(0, 253))
@click.option("--baud", "baud_opt", default="all", help="bauds to look for the servo at: 'all', a baud or a list")
@_with_lone_servo_options
def servo_set_id(new_id, baud_opt, yes, port, bus_name, sim, config_path):
    """Give the one connected servo a new ID (refused unless exactly one servo answers)."""
    from ..robot.provisioning import set_id
    with _lone_servo(config_path, port, bus_name, baud_opt, sim) as (bus, f, model):
        _confirm([f"servo ID {f.id} ({f.model}, {f.baud} baud): id {f.id} -> {new_id}"], yes)
        set_id(bus, f, new_id, model)
        click.echo(f"ID {new_id}: written, locked and read back")


@servo.command("set-baud")
@click.argument("baud", type=click.IntRange(1))
@click.option("--search", "baud_opt", default="all", help="bauds to look for the servo at: 'all', a baud or a list")
@_with_lone_servo_options
def servo_set_baud(baud, baud_opt, yes, port, bus_name, sim, config_path):
    """Set the one connected servo's baud (refused unless exactly one servo answers)."""
    from ..robot.provisioning import set_baud
    with _lone_servo(config_path, port, bus_name, baud_opt, sim) as (bus, f, model):
        _confirm([f"servo ID {f.id} ({f.model}): baud {f.baud} -> {baud}"], yes)
        set_baud(bus, f.id, model, baud)
        click.echo(f"ID {f.id} now at {baud} baud: written, locked and read back")


@servo.command("setup")
@click.option("--bus", "bus_name", default=None, show_default=False,
              help="set up only the joints of this bus (default: every bus)")
@click.option("--sim-fresh", is_flag=True, help="rehearse on twelve simulated new servos (all ID 1)")
@click.option("--yes", is_flag=True, help="do not wait for Enter between servos")
@config_option
def servo_setup(bus_name, sim_fresh, yes, config_path):
    """Guided: connect one servo at a time; each becomes its joint (ID, baud, verified)."""
    from ..robot.provisioning import SetupError, setup_joint
    config = _load(config_path)
    if bus_name is not None and bus_name not in config.buses:
        raise click.BadParameter(f"no bus {bus_name!r} in the config ({', '.join(config.buses)})", param_hint="--bus")
    joints = [j for j in config.joints.values() if bus_name in (None, j.bus)]
    from ..sim.rehearsal import FreshServos   # the simulated servos only: nothing real is opened
    rehearsal = FreshServos(config) if sim_fresh else None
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
                with _bus_session(config, rehearsal.url(j.bus) if rehearsal else None, j.bus, None,
                                  sim=bool(rehearsal)) as bus:
                    r = setup_joint(bus, j, config.buses[j.bus].baud,
                                    battery_cutoff_v=config.safety.battery_cutoff_v)
                click.echo(f"  {j.name}: ID {r.old_id} @ {r.old_baud} -> ID {r.new_id} @ {r.baud}, verified")
                for reg, (old, new) in (r.changes or {}).items():
                    click.echo(f"    {reg}: {old} -> {new}")
                done.append(r)
            except SetupError as e:
                click.echo(f"  {j.name}: {e}", err=True)
                sys.exit(1)
    finally:
        if rehearsal:
            rehearsal.close()
    click.echo(f"{len(done)} servo(s) set up")


@servo.command("monitor")
@sim_option
@click.option("--count", type=click.IntRange(0), default=0, help="stop after N refreshes (0: until Ctrl-C)")
@click.option("--rate", type=click.FloatRange(0.1, 100), default=20.0, help="refreshes per second")
@config_option
def servo_monitor(sim, count, rate, config_path):
    """Live table of every configured joint: counts, radians, load, voltage, temperature, errors."""
    import time as _t
    from .. import runtime
    from ..feetech.tables import decode_error_bits
    config = _load(config_path)
    n = 0
    with runtime.open_io(config, sim=sim, imu=False) as io:
        robot = io.robot(verify=False)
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
                                 f"{num(s.position[i], '+7.3f')} {num(h.load, '+6.2f')} {num(h.voltage, '5.1f')} "
                                 f"{num(h.temperature, '4.0f')}  "
                                 f"{errs if ok else 'NO REPLY'}")
                if count == 0:
                    click.echo("\x1b[H\x1b[2J" + "\n".join(lines))
                elif n == count - 1:
                    click.echo("\n".join(lines))
                n += 1
                _t.sleep(1.0 / rate)
        except KeyboardInterrupt:
            pass


@servo.command("dump")
@click.argument("sid", type=click.IntRange(0, 253))
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None, show_default=False,
              help="write the YAML here (default: stdout)")
@click.option("--model", "model_name", default=None, show_default=False,
              help="servo model sc15|st3215 (default: the configured joint's)")
@_with_bus_options
def servo_dump(sid, output, model_name, port, bus_name, baud, sim, config_path):
    """The whole register image of one servo as YAML."""
    import yaml
    from ..robot.provisioning import dump
    config = _load(config_path)
    model = _model_arg(config, model_name, sid, bus_name)
    with _bus_session(config, port, bus_name, baud, {sid: model}, sim=sim) as bus:
        text = yaml.safe_dump(dump(bus, sid, model), sort_keys=False)
    if output:
        with open(output, "w") as f:
            f.write(text)
        click.echo(f"wrote {output}")
    else:
        click.echo(text, nl=False)


@servo.command("restore")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--id", "sid", type=click.IntRange(0, 253), default=None, show_default=False,
              help="target ID (default: the image's)")
@click.option("--yes", is_flag=True, help="do not ask for confirmation")
@_with_bus_options
def servo_restore(file, sid, yes, port, bus_name, baud, sim, config_path):
    """Write back the settings of a dumped image (shows the differences first)."""
    from ..feetech.tables import model_by_name
    from ..robot.provisioning import apply_plan, restore_plan
    from ..errors import InputError
    from ..yamlsrc import load_yaml
    config = _load(config_path)
    image = load_yaml(file)
    regs = image.get("registers") if isinstance(image, dict) else None
    if not isinstance(regs, dict) or not all(isinstance(v, int) and not isinstance(v, bool) for v in regs.values()) \
            or not isinstance(image.get("id"), int) or not isinstance(image.get("model"), str):
        raise InputError(f"{file}: not a servo dump (expected id: int, model: name, registers: name -> int; "
                         "see 'servo dump')")
    sid = image["id"] if sid is None else sid
    try:
        model = model_by_name(image["model"])
    except KeyError as e:
        raise InputError(f"{file}: model: {e.args[0]}") from None
    unknown = [n for n in regs if n not in model.family.table]
    if unknown:
        raise InputError(f"{file}: registers: {unknown[0]!r} is not a {model.name} register")
    with _bus_session(config, port, bus_name, baud, {sid: model}, sim=sim) as bus:
        plan = restore_plan(bus, sid, model, image)
        _confirm([f"  servo {sid} {name}: {cur} -> {new}" for name, cur, new in plan], yes)
        apply_plan(bus, sid, plan)
        click.echo(f"{len(plan)} register(s) restored and read back")


@servo.command("prepare")
@click.option("--yes", is_flag=True, help="write without asking")
@config_option
def servo_prepare(yes, config_path):
    """Every configured servo gets the settings the robot needs: return delay 0, multi-turn feedback
    off (STS), voltage limits covering the battery (cut-off to a full 2S pack). Torque goes off."""
    from ..robot.hardware import Robot, RobotError
    from ..robot.provisioning import SetupError, prepare_robot
    config = _load(config_path)
    if not yes:
        click.confirm("Torque goes off on every servo and EEPROM settings are written. Continue?", abort=True)
    robot = Robot(config)
    try:
        robot.configure()
        changes = prepare_robot(robot, config.safety.battery_cutoff_v)
    except (RobotError, SetupError) as e:
        click.echo(f"servo prepare: {e}", err=True)
        sys.exit(2)
    finally:
        robot.close()
    for joint, regs in changes.items():
        click.echo(f"{joint}: " + ", ".join(f"{r} {a} -> {b}" for r, (a, b) in regs.items()))
    click.echo(f"{len(changes)} servo(s) changed, {len(config.joints) - len(changes)} already right")
