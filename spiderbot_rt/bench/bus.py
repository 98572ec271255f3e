"""``spiderbot-rt bench bus``: one tick of the default robot at 1 Mbaud on the simulated buses in real
time (sync write of goal positions + grouped read of position and speed, both buses).

Reports bytes on the wire against the theoretical minimum, wall time against the wire + turnaround +
USB model, CPU time per tick, and the same work done with Feetech's official SDK (``scservo_sdk``) on
the same simulated ports.
"""

from __future__ import annotations

import statistics
import time

from ..feetech.bus import ReadGroup, SyncWrite, drive
from ..feetech.tables import STS
from ..robot.config import Config
from ..robot.hardware import POSITION_SPEED, Robot
from ..sim.world import SimWorld
from ..sim.worlds import create_world
from ..timebase import RealClock, reduce_timer_slack
from .common import sdk_bus_tick

READ_LEN = 4  # present_position + present_speed


def minimum_bytes(config: Config, bus: str) -> int:
    """Fewest bytes the protocol allows: one SYNC_WRITE (L=2); SYNC_READ where the family has it,
    single READs otherwise."""
    joints = config.joints_on(bus)
    n_sts = sum(1 for j in joints if j.model.family is STS)
    n_scs = len(joints) - n_sts
    total = 8 + 3 * len(joints)                                    # SYNC_WRITE goal positions
    if n_sts:
        total += 8 + n_sts + n_sts * (6 + READ_LEN)                # SYNC_READ + replies
    total += n_scs * (8 + 6 + READ_LEN)                            # READ + reply each
    return total


def model_time_s(config: Config, bus: str, *, write: bool = False, health_bytes: int = 0) -> float:
    """Wire + turnaround + USB time of the read half of a tick on one bus. ``write`` adds the SYNC_WRITE's
    wire time (the host does not wait for it, but the next tick's read queues behind it);
    ``health_bytes`` widens one single READ (the loop's round-robin health registers)."""
    t = config.sim
    baud = config.buses[bus].baud
    byte = 10.0 / baud
    usb = 2 * t.usb_latency_us * 1e-6
    turn = t.turnaround_us * 1e-6
    joints = config.joints_on(bus)
    n_sts = sum(1 for j in joints if j.model.family is STS)
    n_scs = len(joints) - n_sts
    total = 0.0
    if n_sts:
        total += usb + (8 + n_sts) * byte + n_sts * (turn + (6 + READ_LEN) * byte + 20e-6)
    total += n_scs * (usb + (8 + 6 + READ_LEN) * byte + turn)
    if n_scs:
        total += health_bytes * byte
    if write:
        total += (8 + 3 * len(joints)) * byte
    return total


def _ticks(robot: Robot, buses: list[str], n: int, meter=None) -> tuple[list[float], list[float]]:
    """The robot's tick on ``buses`` through the bus driver's public API: both sync writes, then both
    grouped reads, each pair driven together (as ``Robot.write_counts`` and ``Robot.read`` do)."""
    walls, cpus = [], []
    targets = robot.read().position
    sub = [robot.buses[b] for b in buses]
    writes = [SyncWrite("goal_position", {j.id: j.to_counts(float(targets[i])) for i, j in robot.joints_on(b)})
              for b in buses]
    reads = [ReadGroup(POSITION_SPEED) for _ in buses]
    for _ in range(n):
        w0, c0, s0 = time.perf_counter(), time.process_time(), meter.ns if meter else 0
        drive(sub, writes)
        drive(sub, reads)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0 - ((meter.ns - s0) / 1e9 if meter else 0))
        time.sleep(0.002)  # let the wire drain, as the rest of a 20 ms tick would
    return walls, cpus


def _sdk_ticks(config: Config, world: SimWorld, n: int, meter=None) -> tuple[list[float], list[float]] | None:
    try:
        import scservo_sdk as sdk
    except ImportError:
        return None
    from ..sim.port import SimSerial
    handlers = {}
    for bus in config.buses:
        ph = sdk.PortHandler(f"sim://{bus}")
        ph.ser = SimSerial(f"sim://{bus}", baudrate=config.buses[bus].baud, timeout=0)
        ph.is_open = True
        ph.baudrate = config.buses[bus].baud
        ph.tx_time_per_byte = (1000.0 / ph.baudrate) * 10.0
        handlers[bus] = ph
    walls, cpus = [], []
    for _ in range(n):
        w0, c0, s0 = time.perf_counter(), time.process_time(), meter.ns if meter else 0
        for bus, ph in handlers.items():
            sdk_bus_tick(sdk, ph, config.joints_on(bus))
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0 - ((meter.ns - s0) / 1e9 if meter else 0))
        time.sleep(0.002)
    return walls, cpus


def run(config: Config, ticks: int = 300) -> dict:
    reduce_timer_slack()  # as the daemon does (setup_realtime): wake-ups on time, for both clients
    clock = RealClock()
    world = create_world(config, clock)
    robot = Robot(config.with_ports(world.port_urls()), clock)
    try:
        robot.configure()
        buses = list(config.buses)
        for w in world.wires.values():
            w.bytes_from_host = w.bytes_to_host = 0
        walls, cpus = _ticks(robot, buses, ticks)
        wire_bytes = {b: (world.wires[b].bytes_from_host + world.wires[b].bytes_to_host) / ticks for b in buses}
        single = {b: _ticks(robot, [b], ticks)[0] for b in buses}
        sdk = _sdk_ticks(config, world, ticks)
        # the emulated firmware answers inside port.write, in this process: meter it and subtract
        from .common import SimCpuMeter
        meter = SimCpuMeter(world)
        own_cpu = _ticks(robot, buses, ticks, meter)[1]
        sdk_own = _sdk_ticks(config, world, ticks, meter)
    finally:
        robot.close()
        world.close()
    med = statistics.median
    out = {
        "ticks": ticks,
        "bytes_per_tick": {b: wire_bytes[b] for b in buses},
        "min_bytes_per_tick": {b: minimum_bytes(config, b) for b in buses},
        "model_ms": {b: model_time_s(config, b) * 1e3 for b in buses},
        "wall_ms_p50": med(walls) * 1e3,
        "single_bus_wall_ms_p50": {b: med(v) * 1e3 for b, v in single.items()},
        "cpu_ms_p50": med(cpus) * 1e3,
    }
    slower = max(out["single_bus_wall_ms_p50"].values())
    out["parallel_over_slower_bus"] = out["wall_ms_p50"] / slower
    out["bytes_over_minimum"] = {b: wire_bytes[b] / minimum_bytes(config, b) for b in buses}
    out["cpu_ms_p50_without_emulator"] = med(own_cpu) * 1e3
    if sdk:
        out["sdk_wall_ms_p50"] = med(sdk[0]) * 1e3
        out["sdk_cpu_ms_p50"] = med(sdk[1]) * 1e3
        out["cpu_over_sdk"] = out["cpu_ms_p50"] / out["sdk_cpu_ms_p50"]
        out["sdk_cpu_ms_p50_without_emulator"] = med(sdk_own[1]) * 1e3
        out["cpu_over_sdk_without_emulator"] = (out["cpu_ms_p50_without_emulator"] /
                                                out["sdk_cpu_ms_p50_without_emulator"])
    from .common import machine
    out["machine"] = machine()
    return out


def report(r: dict) -> str:
    lines = [f"bench bus on {r['machine']}: {r['ticks']} ticks, simulated buses in real time"]
    for b in r["bytes_per_tick"]:
        lines.append(f"  bus {b}: {r['bytes_per_tick'][b]:.1f} B/tick on the wire, minimum "
                     f"{r['min_bytes_per_tick'][b]} ({r['bytes_over_minimum'][b]:.3f}x); "
                     f"single-bus wall p50 {r['single_bus_wall_ms_p50'][b]:.2f} ms, "
                     f"model {r['model_ms'][b]:.2f} ms")
    lines.append(f"  both buses in parallel: wall p50 {r['wall_ms_p50']:.2f} ms "
                 f"({r['parallel_over_slower_bus']:.2f}x the slower bus alone)")
    lines.append(f"  CPU per tick p50: {r['cpu_ms_p50']:.3f} ms with the in-process emulator, "
                 f"{r['cpu_ms_p50_without_emulator']:.3f} ms without it")
    if "sdk_cpu_ms_p50" in r:
        lines.append(f"  scservo_sdk, same work: wall p50 {r['sdk_wall_ms_p50']:.2f} ms, CPU p50 "
                     f"{r['sdk_cpu_ms_p50']:.3f} ms ({r['sdk_cpu_ms_p50_without_emulator']:.3f} ms without the "
                     f"emulator) -> ours is {r['cpu_over_sdk']:.3f}x its CPU "
                     f"({r['cpu_over_sdk_without_emulator']:.3f}x without the emulator)")
    else:
        lines.append("  scservo_sdk not installed: pip install 'spiderbot_rt[test]' for the comparison")
    return "\n".join(lines)
