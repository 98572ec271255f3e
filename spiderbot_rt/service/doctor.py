"""``spiderbot-rt doctor``: is this machine ready to drive the robot? A PASS/WARN/FAIL table.

Checks: each configured port exists and is accessible; each servo answers with the right model at its
ID; the IMU's WHO_AM_I and health; the policy loads and matches the config; the log directory is
writable and has space; real-time permission; CPU governor. Runs against the simulated robot too.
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


def _servos(config, clock) -> list[Check]:
    from ..robot.hardware import Robot, RobotError
    robot = Robot(config, clock)
    try:
        robot.configure(verify=False)
    except RobotError as e:
        return [Check("servos", FAIL, str(e))]
    try:
        problems = robot.verify()
        by_joint = {p.split(" ", 1)[0]: p for p in problems}
        out = []
        for j in robot.joints:
            p = by_joint.get(j.name)
            out.append(Check(f"servo {j.name}", FAIL if p else PASS,
                             p.split(": ", 1)[1] if p else f"bus {j.bus} ID {j.id} {j.model.name}"))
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


def run_checks(config, *, clock=None, imu_bus=None, sim: bool = False) -> list[Check]:
    from ..timebase import RealClock
    clock = clock or RealClock()
    checks = _ports(config, sim)
    if all(c.status == PASS for c in checks):
        checks += _servos(config, clock)
    else:
        checks.append(Check("servos", SKIP, "ports not ready"))
    checks += _imu(config, clock, imu_bus)
    checks += _policy(config)
    checks += _log_dir(config.resolve(config.logging.dir))
    checks += _realtime()
    checks += _governor()
    return checks


def format_table(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks)
    return "\n".join(f"{c.status:4s}  {c.name:{width}s}  {c.detail}" for c in checks)
