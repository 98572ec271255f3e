"""``spiderbot-rt doctor``: is this machine ready to drive the robot? A PASS/WARN/FAIL table.

Checks: the serial devices present (with their USB serial numbers, for the udev rules); each configured
port exists and is accessible; each bus's measured round-trip time and the reply allowance set from it;
each servo answers and speaks its model's protocol; each servo's settings (voltage limits against the
battery range, return delay, lock, multi-turn), with the fix named; the IMU's WHO_AM_I and health; the
policy loads and matches the config; the log directory is writable and has space; the state directory
(the latch) is proved writable, has its reserve, and what it holds; real-time
permission; CPU governor. Runs against the simulated robot too.
"""

from __future__ import annotations

import glob
import os
import shutil
import tempfile
from dataclasses import dataclass

PASS, WARN, FAIL, SKIP = "PASS", "WARN", "FAIL", "SKIP"
MIN_FREE_BYTES = 200 * 1024 * 1024


@dataclass
class Check:
    name: str
    status: str
    detail: str


def _ports(config, sim: bool) -> list[Check]:
    out = []
    for name, bus in config.buses.items():
        port = bus.port
        if "://" in port:  # a pyserial URL (sim://, socket://, ...): can it be opened?
            import serial
            try:
                serial.serial_for_url(port, baudrate=bus.baud).close()
                out.append(Check(f"port {name}", PASS, port))
            except (serial.SerialException, ValueError, OSError) as e:
                hint = " (use --sim)" if port.startswith("sim://") else ""
                out.append(Check(f"port {name}", FAIL, f"{port}: {e}{hint}"))
        elif not os.path.exists(port):
            out.append(Check(f"port {name}", FAIL, f"{port} does not exist (board unplugged? udev rules "
                                                   "installed? see firmware_notes/uno-q-setup.md)"))
        elif not os.access(port, os.R_OK | os.W_OK):
            out.append(Check(f"port {name}", FAIL, f"{port}: no read/write access (add the user to dialout)"))
        else:
            out.append(Check(f"port {name}", PASS, port))
    return out


def _serial_devices() -> list[Check]:
    """USB serial devices with vendor:product and serial number: what 99-spiderbot.rules matches on."""
    try:
        from serial.tools import list_ports
        ports = [p for p in list_ports.comports() if p.vid is not None]
    except Exception as e:  # enumeration is best effort: sysfs layouts vary
        return [Check("serial devices", SKIP, f"cannot list ({e.__class__.__name__}: {e})")]
    if not ports:
        return [Check("serial devices", SKIP, "no USB serial devices on this machine")]
    out = []
    for p in sorted(ports, key=lambda p: p.device):
        ident = f"{p.vid:04x}:{p.pid:04x} {p.description or ''}".strip()
        if p.serial_number:
            out.append(Check(f"device {p.device}", PASS, f"{ident}, serial {p.serial_number} "
                                                          f"(udev: ATTRS{{serial}}==\"{p.serial_number}\")"))
        else:
            out.append(Check(f"device {p.device}", WARN, f"{ident}, no USB serial number (CH340?): two such "
                                                          f"boards need ENV{{ID_PATH}}=\"{p.location or '?'}\" "
                                                          "in the udev rules (a fixed USB port)"))
    return out


def _settings_checks(config, robot) -> list[Check]:
    from ..feetech.errors import FeetechError
    from ..robot.provisioning import BATTERY_FULL_V, MULTI_TURN_BIT, VOLTAGE_MARGIN_V, read_settings
    fix = "fix: spiderbot-rt servo prepare"
    cutoff = config.safety.battery_cutoff_v
    out = []
    for j in robot.joints:
        try:
            st = read_settings(robot.buses[j.bus], j.id, j.model)
        except FeetechError as e:
            out.append(Check(f"settings {j.name}", FAIL, f"cannot read: {e}"))
            continue
        fails, warns = [], []
        lo_v, hi_v = st["min_voltage"] / 10, st["max_voltage"] / 10
        if hi_v < BATTERY_FULL_V + VOLTAGE_MARGIN_V or lo_v > cutoff - VOLTAGE_MARGIN_V:
            fails.append(f"voltage limits {lo_v:.1f}-{hi_v:.1f} V do not cover the battery "
                         f"({cutoff:.1f}-{BATTERY_FULL_V:.1f} V): the voltage bit would fault the robot")
        if st["return_delay"]:
            (fails if j.model.family.name == "sts" else warns).append(
                f"return delay {st['return_delay'] * 2} us (want 0"
                + ("; run refuses it: it stacks in every sync read)" if j.model.family.name == "sts" else ")"))
        if j.model.family.name == "sts" and st["phase"] & MULTI_TURN_BIT:
            warns.append("multi-turn feedback on (phase bit 4): positions can leave 0..4095")
        if st["lock"] != 1:
            warns.append("EEPROM unlocked (lock 0): edits wear the EEPROM; want 1")
        status = FAIL if fails else WARN if warns else PASS
        detail = "; ".join(fails + warns) + f" ({fix})" if fails or warns else \
            f"voltage {lo_v:.1f}-{hi_v:.1f} V, return delay 0, locked"
        out.append(Check(f"settings {j.name}", status, detail))
    return out


def _servos(config, clock) -> list[Check]:
    from ..robot.hardware import Robot, RobotError
    robot = Robot(config, clock)
    try:
        robot.configure(verify=False)
    except RobotError as e:
        return [Check("servos", FAIL, str(e))]
    try:
        out = []
        for name, rt in robot.round_trips.items():
            bc = config.buses[name]
            if not rt.samples:
                out.append(Check(f"bus {name} timing", FAIL, f"no servo answered {rt.lost} timed READs"))
                continue
            status = WARN if rt.lost or rt.p99_ms > bc.reply_allowance_ms else PASS
            out.append(Check(f"bus {name} timing", status,
                             f"round trip p50 {rt.p50_ms:.2f} ms, p99 {rt.p99_ms:.2f} ms, max {rt.max_ms:.2f} ms "
                             f"({rt.samples} READs, {rt.lost} lost): reply allowance {rt.allowance_ms:.2f} ms "
                             f"(configured floor {bc.reply_allowance_ms:.1f} ms)"))
        for name, rt in robot.sync_round_trips.items():
            single = robot.round_trips[name]
            status = WARN if rt.lost or not rt.samples else PASS
            out.append(Check(f"bus {name} sync timing", status,
                             f"the loop's SYNC_READs (position, health): round trip p50 {rt.p50_ms:.2f} ms, "
                             f"p99 {rt.p99_ms:.2f} ms ({rt.samples} reads, {rt.lost} short): allowance "
                             f"{rt.allowance_ms:.2f} ms (single READs {single.allowance_ms:.2f} ms)"))
        problems = robot.verify()
        by_joint = {p.split(" ", 1)[0]: p for p in problems}
        warned = {w.split(" ", 1)[0]: w for w in robot.identity_warnings}
        bad = set()
        for j in robot.joints:
            p = by_joint.get(j.name)
            if p:
                bad.add(j.name)
                out.append(Check(f"servo {j.name}", FAIL, p.split(": ", 1)[1]))
            elif j.name in warned:
                out.append(Check(f"servo {j.name}", WARN, warned[j.name].split(": ", 1)[1]))
            else:
                out.append(Check(f"servo {j.name}", PASS, f"bus {j.bus} ID {j.id} {j.model.name}"))
        if not bad:
            out += _settings_checks(config, robot)
        return out
    finally:
        robot.close()


def _imu(config, clock, imu_bus) -> list[Check]:
    from ..imu.mpu6050 import MPU6050, ImuError
    try:
        if imu_bus is None:
            from ..imu.transports import open_transport
            imu_bus = open_transport(config.imu)
        dev = MPU6050(imu_bus, config.imu, clock)
        dev.start()
        r = None
        for _ in range(10):
            clock.sleep_ns(20_000_000)
            r = dev.read()
        status = PASS if r.healthy else FAIL
        note = "" if dev.whoami == 0x68 else " (clone: check orientation and scale)"
        return [Check("imu", status, f"{dev.part} WHO_AM_I 0x{dev.whoami:02X}{note}; {r.reason}; "
                                     f"gravity {[round(float(x), 2) for x in r.projected_gravity]}")]
    except (ImuError, OSError, ValueError) as e:
        return [Check("imu", FAIL, str(e))]


def _policy(config) -> list[Check]:
    from .. import runtime
    try:
        p = runtime.load_policy(config)
        return [Check("policy", PASS, f"{os.path.basename(p.path)}: {p.contract.obs_dim} -> "
                                      f"{p.contract.act_dim}, {p.contract.variant}")]
    except Exception as e:  # any load or contract problem is a finding, with its message
        return [Check("policy", FAIL, str(e).replace("\n", " "))]


def _log_dir(path: str) -> list[Check]:
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".doctor-"):
            pass
    except OSError as e:
        return [Check("log dir", FAIL, f"{path}: not writable ({e.strerror or e})")]
    free = shutil.disk_usage(path).free
    if free < MIN_FREE_BYTES:
        return [Check("log dir", FAIL, f"{path}: only {free / 1e6:.0f} MB free (logging writes ~90 MB/h)")]
    return [Check("log dir", PASS, f"{path}: writable, {free / 1e9:.1f} GB free")]


def _state_dir(config, sim: bool) -> list[Check]:
    """The state directory holds the latch: proved writable (a probe written, fsynced, renamed, read
    back), free space and the latch's reserve, whether the logs share its filesystem, and what it holds
    (the same store the daemon and ``safety latch`` use)."""
    from ..control.persist import RESERVE_BYTES, open_store
    store = open_store(config, simulated=sim)
    d = store.directory
    problem = store.probe()
    if problem:
        return [Check("state dir", FAIL, f"{problem}: the daemon refuses to start (no torque without a latch "
                                         "that persists); set safety.state_dir or $SPIDERBOT_STATE_DIR")]
    free = shutil.disk_usage(d).free
    reserve = os.path.exists(store.reserve_path)
    logs = config.resolve(config.logging.dir)
    shared = ""
    try:
        os.makedirs(logs, exist_ok=True)
        if os.stat(logs).st_dev == os.stat(d).st_dev:
            shared = "; the logs share its filesystem (the reserve keeps the latch writable if they fill it)"
    except OSError:
        pass
    if free < RESERVE_BYTES and not reserve:
        status, detail = FAIL, f"{d}: {free} bytes free, less than the latch's {RESERVE_BYTES // 1024} KiB reserve"
    else:
        status = WARN if free < MIN_FREE_BYTES and shared else PASS
        detail = (f"{d}: writable (proved), {free / 1e9:.1f} GB free, reserve "
                  f"{'present' if reserve else 'made at the next start'}{shared}")
    checks = [Check("state dir", status, detail)]
    rep = store.report()
    if rep["latched"]:
        first = rep["causes"][0]["text"] if rep["causes"] else "no cause recorded"
        checks.append(Check("latch", WARN, f"{rep['state']}: {first} ({len(rep['causes'])} cause(s)); "
                                           f"{store.how_to_clear()}"))
    elif rep["unclean_previous_run"]:
        checks.append(Check("latch", WARN, f"the previous run (pid {rep['running'].get('pid')}) did not shut "
                                           f"down cleanly: the next start is latched; {store.how_to_clear()}"))
    else:
        checks.append(Check("latch", PASS, "not latched" + (" (the daemon is running)" if rep["daemon_running"]
                                                            else "")))
    return checks


def _realtime() -> list[Check]:
    try:
        before = os.sched_getscheduler(0)
        if before == os.SCHED_FIFO:
            return [Check("real-time", PASS, "already SCHED_FIFO (set by systemd)")]
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, before, os.sched_param(0))
        return [Check("real-time", PASS, "SCHED_FIFO permitted")]
    except (PermissionError, OSError, AttributeError) as e:
        return [Check("real-time", WARN, f"SCHED_FIFO not permitted here ({e.__class__.__name__}); the "
                                         "systemd unit sets it (CPUSchedulingPolicy=fifo)")]


def _governor() -> list[Check]:
    files = sorted(glob.glob("/sys/devices/system/cpu/cpu[0-9]*/cpufreq/scaling_governor"))
    if not files:
        return [Check("cpu governor", SKIP, "no cpufreq on this machine")]
    govs = set()
    for f in files:
        try:
            with open(f) as fh:
                govs.add(fh.read().strip())
        except OSError:
            pass
    if govs <= {"performance"}:
        return [Check("cpu governor", PASS, "performance")]
    return [Check("cpu governor", WARN, f"{', '.join(sorted(govs))}: frequency scaling adds latency; "
                                        "consider 'performance'")]


def _wakeup_latency(config) -> list[Check]:
    us = config.control.cpu_wakeup_latency_us
    if us is None:
        return [Check("cpu wake-up latency", SKIP, "control.cpu_wakeup_latency_us: null (no PM QoS request)")]
    path = "/dev/cpu_dma_latency"
    if not os.path.exists(path):
        return [Check("cpu wake-up latency", SKIP, f"{path} absent (kernel without PM QoS)")]
    if os.access(path, os.W_OK):
        return [Check("cpu wake-up latency", PASS, f"{path} writable: the daemon will ask for {us} us")]
    return [Check("cpu wake-up latency", WARN, f"{path} not writable by this user: idle cores may sleep deeply "
                                               "and lose their caches between ticks; the udev rule gives "
                                               "group spiderbot access")]


def run_checks(config, *, clock=None, imu_bus=None, sim: bool = False) -> list[Check]:
    from ..timebase import RealClock
    clock = clock or RealClock()
    ports = _ports(config, sim)
    checks = ([] if sim else _serial_devices()) + ports
    if all(c.status == PASS for c in ports):
        checks += _servos(config, clock)
    else:
        checks.append(Check("servos", SKIP, "ports not ready"))
    checks += _imu(config, clock, imu_bus)
    checks += _policy(config)
    checks += _log_dir(config.resolve(config.logging.dir))
    checks += _state_dir(config, sim)
    checks += _realtime()
    checks += _governor()
    checks += _wakeup_latency(config)
    return checks


def format_table(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks)
    return "\n".join(f"{c.status:4s}  {c.name:{width}s}  {c.detail}" for c in checks)


# doctor's exit status: 0 every check passed (or did not apply), 1 a warning, 2 a failure
EXIT_PASS, EXIT_WARN, EXIT_FAIL = 0, 1, 2


def counts(checks: list[Check]) -> dict[str, int]:
    """How many rows of each status, every status named (0 where none)."""
    return {s: sum(c.status == s for c in checks) for s in (PASS, WARN, FAIL, SKIP)}


def exit_code(checks: list[Check]) -> int:
    n = counts(checks)
    return EXIT_FAIL if n[FAIL] else EXIT_WARN if n[WARN] else EXIT_PASS


def format_summary(checks: list[Check]) -> str:
    """The last line: every row counted, so a WARN is never summed up as 'all passed'; the rows that did
    not pass are named."""
    n = counts(checks)
    line = f"{len(checks)} check{'' if len(checks) == 1 else 's'}: {n[PASS]} PASS, {n[WARN]} WARN, {n[FAIL]} FAIL, {n[SKIP]} SKIP"
    failed = [c.name for c in checks if c.status == FAIL]
    warned = [c.name for c in checks if c.status == WARN]
    if failed:
        more = f"; and {len(warned)} warning{'' if len(warned) == 1 else 's'}" if warned else ""
        return f"{line}: failed: {', '.join(failed)}{more} (exit {EXIT_FAIL})"
    if warned:
        return f"{line}: warnings: {', '.join(warned)} (exit {EXIT_WARN})"
    return f"{line}: all checks passed" + (" or did not apply" if n[SKIP] else "")
