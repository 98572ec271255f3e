"""``servo ...``: one servo or one bus at a time (ping, read, write, scan, setup, ...)."""

from __future__ import annotations

import contextlib
import json
import sys

import click

from .base import (_bauds, _bus_session, _confirm, _load, _model_arg, _options, _with_bus_options, config_option,
                   main)



@main.group()
def servo():
    """Talk to servos on one bus (setup and calibration: see 'calibrate')."""


@servo.command("ping")
@click.argument("ids", type=int, nargs=-1, required=True)
@click.option("--model", "model_name", default=None, help="servo model if the ID is not configured")
@_with_bus_options
def servo_ping(ids, model_name, port, bus_name, baud, config_path):
    """PING servo IDs and print their model number."""
    from ..feetech.tables import MODELS_BY_NUMBER, decode_error_bits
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


@servo.command("torque")
@click.argument("state", type=click.Choice(["on", "off"]))
@click.argument("ids", type=int, nargs=-1)
@click.option("--all", "all_buses", is_flag=True, help="every configured bus (broadcast; works with missing servos)")
@click.option("--yes", is_flag=True, help="do not ask (scripts, ExecStopPost)")
@_with_bus_options
def servo_torque(state, ids, all_buses, yes, port, bus_name, baud, config_path):
    """Torque on or off: given IDs on one bus, or every servo with --all (broadcast)."""
    from ..feetech.errors import FeetechError
    from ..feetech.tables import BROADCAST_ID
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


@servo.command("scan")
@click.option("--port", default=None)
@click.option("--bus", "bus_name", default=None)
@click.option("--baud", "baud_opt", default=None, help="'all' (Feetech's table), a baud, or a list")
@click.option("--ids", default="0-253", help="ID range, e.g. 0-20")
@click.option("--json", "as_json", is_flag=True)
@config_option
def servo_scan(port, bus_name, baud_opt, ids, as_json, config_path):
    """Find every servo: broadcast PING (STS) and an ID sweep (SCS), at one or all bauds."""
    from ..feetech.scan import check_against_config, scan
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
        from ..feetech.tables import decode_error_bits
        errs = ", ".join(decode_error_bits(f.error_bits) + f.problems + f.warnings) or "-"
        v = f"{f.voltage:.1f}" if f.voltage is not None else "-"
        click.echo(f"{f.id:3d}  {f.baud:7d}  {f.model:7s} {f.firmware:5s} {f.byte_order:20s} "
                   f"{f.position if f.position is not None else '-':>5} {v:>5} "
                   f"{f.temperature if f.temperature is not None else '-':>3}  {errs}")
    if not found:
        click.echo("no servos found (power? baud? try --baud all)")


@contextlib.contextmanager
def _lone_servo(config_path, port, bus_name, baud_opt):
    """(bus, the one servo found, its model); refused unless exactly one servo answers."""
    from ..feetech.tables import model_by_name
    from ..robot.setup import only_one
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
    from ..robot.setup import set_id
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
    from ..robot.setup import set_baud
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
    from ..robot.setup import SetupError, setup_joint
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
                    r = setup_joint(bus, j, config.buses[j.bus].baud, battery_cutoff_v=config.safety.battery_cutoff_v)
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


class _FreshServos:
    """A rehearsal: new servos (ID 1, factory settings), connected one at a time to their board."""

    def __init__(self, config):
        from ..sim.port import register_bus
        from ..sim.wire import SimWire
        from ..timebase import SimClock
        self.clock = SimClock()  # a rehearsal need not wait for timeouts in real time
        self.wires = {b: SimWire() for b in config.buses}
        for name, w in self.wires.items():
            register_bus(f"fresh-{name}", w, self.clock)

    def connect(self, joint) -> None:
        from ..sim.servo import SimServo
        for w in self.wires.values():
            w.servos.clear()  # the ones already set up are unplugged for the next one
        self.wires[joint.bus].add(SimServo(joint.model, 1))

    def url(self, bus: str) -> str:
        return f"sim://fresh-{bus}"

    def close(self) -> None:
        from ..sim.port import unregister_bus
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
    from ..feetech.tables import decode_error_bits
    from ..robot.hardware import Robot
    from ..timebase import RealClock
    config = _load(config_path)
    clock = RealClock()
    world = None
    if sim:
        from ..sim.world import SimWorld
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
    from ..robot.setup import dump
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
    from ..feetech.tables import model_by_name
    from ..robot.setup import apply_plan, restore_plan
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


@servo.command("prepare")
@click.option("--yes", is_flag=True, help="write without asking")
@config_option
def servo_prepare(yes, config_path):
    """Every configured servo gets the settings the robot needs: return delay 0, multi-turn feedback
    off (STS), voltage limits covering the battery (cut-off to a full 2S pack). Torque goes off."""
    from ..robot.hardware import Robot, RobotError
    from ..robot.setup import SetupError, prepare_robot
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
