"""systemd integration: the unit, sd_notify/watchdog against a stand-in datagram socket, doctor, install."""

import os
import re
import shutil
import socket
import subprocess

import pytest

from spiderbot_rt import runtime
from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.service.doctor import FAIL, PASS, run_checks
from spiderbot_rt.service.notify import SdNotifier

from conftest import REPO

UNIT = os.path.join(REPO, "spiderbot_rt", "data", "systemd", "spiderbot-rt.service")


@pytest.fixture
def systemd_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.setblocking(False)
    yield path, s
    s.close()


def received(sock):
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_ready_after_standup_and_watchdog_pings_stop_when_the_loop_stalls(config, clock, world, systemd_socket):
    path, sock = systemd_socket
    notifier = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    rt = runtime.build(config, clock=clock, world=world, commands=FixedCommand(Command(source="t")),
                       notifier=notifier)
    loop = rt.loop
    try:
        loop.start()
        for _ in range(50):  # 1 s into the 3 s standup
            loop.next_tick()
        msgs = received(sock)
        assert not any("READY=1" in m for m in msgs)
        assert msgs.count("WATCHDOG=1") == 1  # 1 s at half of a 2 s watchdog
        for _ in range(150):
            loop.next_tick()
        msgs = received(sock)
        assert any(m.startswith("READY=1") for m in msgs)
        assert msgs.count("WATCHDOG=1") >= 2
        original = loop.robot.read

        def stalled(**kw):
            clock.advance_ns(300_000_000)  # the bus hangs for 300 ms every tick
            return original(**kw)
        loop.robot.read = stalled
        loop.next_tick()
        received(sock)  # the wait before the first stalled tick closes the last on-time tick
        for _ in range(10):
            loop.next_tick()
        assert "WATCHDOG=1" not in received(sock)  # 3 s without a ping: systemd would restart us
    finally:
        rt.close()
        notifier.close()


def test_abstract_socket_address_and_noop_without_systemd():
    n = SdNotifier({"NOTIFY_SOCKET": "@spiderbot-test"})
    assert n.address == "\0spiderbot-test"
    n.close()
    quiet = SdNotifier({})
    assert not quiet.enabled
    quiet.ready()
    quiet.watchdog(10**9)


def test_doctor_passes_on_the_simulated_robot(config, clock, world):
    cfg = config.with_ports(world.port_urls())
    checks = run_checks(cfg, clock=clock, imu_bus=world.imu, sim=True)
    assert not [c for c in checks if c.status == FAIL], checks


def test_doctor_names_a_missing_servo(config, clock, world):
    world.wires["left"].servos.remove(world.servos["ML_femur"])
    cfg = config.with_ports(world.port_urls())
    checks = run_checks(cfg, clock=clock, imu_bus=world.imu, sim=True)
    failed = [c for c in checks if c.status == FAIL]
    assert [c.name for c in failed] == ["servo ML_femur"]
    assert "no answer" in failed[0].detail


def _machine_rows_pass(monkeypatch):
    """The rows about this machine (scheduler, governor, PM QoS) pass: the test is about the robot's."""
    from spiderbot_rt.service import doctor
    monkeypatch.setattr(doctor, "_realtime", lambda: [doctor.Check("real-time", PASS, "stand-in")])
    monkeypatch.setattr(doctor, "_governor", lambda: [doctor.Check("cpu governor", doctor.SKIP, "stand-in")])
    monkeypatch.setattr(doctor, "_wakeup_latency", lambda c: [doctor.Check("cpu wake-up latency", PASS, "x")])


def _summary_counts(output: str) -> dict:
    import re
    last = output.strip().splitlines()[-1]
    m = re.match(r"(\d+) checks?: (\d+) PASS, (\d+) WARN, (\d+) FAIL, (\d+) SKIP", last)
    assert m, last
    total, *n = map(int, m.groups())
    rows = [ln.split()[0] for ln in output.strip().splitlines()[:-1]]
    # the summary counts the table's own rows, each status
    assert total == len(rows) and n == [rows.count(s) for s in ("PASS", "WARN", "FAIL", "SKIP")], output
    return dict(zip(("PASS", "WARN", "FAIL", "SKIP"), n))


def test_doctor_cli_exit_codes(monkeypatch):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from conftest import CONFIG
    _machine_rows_pass(monkeypatch)
    r = CliRunner().invoke(main, ["doctor", "--sim", "--config", CONFIG])
    assert r.exit_code == 0, r.output
    n = _summary_counts(r.output)
    assert n["WARN"] == n["FAIL"] == 0 and r.output.rstrip().endswith("all checks passed or did not apply")
    r = CliRunner().invoke(main, ["doctor", "--config", CONFIG])  # sim:// ports: the simulated robot, no --sim
    assert r.exit_code == 0 and "all checks passed" in r.output, r.output


def test_doctor_warnings_are_counted_and_exit_1(monkeypatch):
    """A WARN row is never summed up as 'all checks passed' (it was), and the exit code says so."""
    import json
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.service import doctor
    from conftest import CONFIG
    _machine_rows_pass(monkeypatch)
    monkeypatch.setattr(doctor, "_governor", lambda: [doctor.Check("cpu governor", doctor.WARN, "ondemand")])
    r = CliRunner().invoke(main, ["doctor", "--sim", "--config", CONFIG])
    assert r.exit_code == 1, r.output
    assert "passed" not in r.output.splitlines()[-1]
    assert _summary_counts(r.output)["WARN"] == 1 and "warnings: cpu governor (exit 1)" in r.output
    r = CliRunner().invoke(main, ["doctor", "--sim", "--json", "--config", CONFIG])
    report = json.loads(r.output)
    assert r.exit_code == 1 and report["exit_code"] == 1 and report["warned"] == 1 and report["failed"] == 0
    assert report["counts"]["WARN"] == 1 and sum(report["counts"].values()) == len(report["checks"])


def test_doctor_failures_exit_2_and_name_the_rows(monkeypatch, tmp_path):
    """The worst-case hardware profile: servo settings that fail (voltage limits, return delay) beside
    warnings: exit 2, each failed row named in the summary."""
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from conftest import CONFIG
    _machine_rows_pass(monkeypatch)
    cfg = tmp_path / "worst.yaml"
    cfg.write_text(open(CONFIG).read().replace("\nsim:\n", "\nsim:\n  profile: worst\n"))
    r = CliRunner().invoke(main, ["doctor", "--sim", "--config", str(cfg)])
    assert r.exit_code == 2, r.output
    n = _summary_counts(r.output)
    assert n["FAIL"] >= 1
    failed = [ln.split()[1] + " " + ln.split()[2] for ln in r.output.splitlines() if ln.startswith("FAIL")]
    assert r.output.splitlines()[-1].endswith(f"failed: {', '.join(failed)}; and {n['WARN']} warnings (exit 2)"), \
        r.output


def test_doctor_exit_code_follows_the_worst_row():
    from spiderbot_rt.service.doctor import SKIP, WARN, Check, exit_code, format_summary
    rows = [Check("a", PASS, ""), Check("b", SKIP, "")]
    assert exit_code(rows) == 0 and format_summary(rows).endswith("all checks passed or did not apply")
    assert exit_code(rows + [Check("c", WARN, "")]) == 1
    assert exit_code(rows + [Check("c", WARN, ""), Check("d", FAIL, "")]) == 2
    assert format_summary([Check("a", PASS, "")]) == "1 check: 1 PASS, 0 WARN, 0 FAIL, 0 SKIP: all checks passed"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_verifies_and_scores_well(tmp_path):
    exe = tmp_path / "spiderbot-rt"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    with open(UNIT) as f:
        text = f.read().replace("/opt/spiderbot/venv/bin/spiderbot-rt", str(exe))
    unit = tmp_path / "spiderbot-rt.service"
    unit.write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "Unknown key" not in r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(unit)], capture_output=True,
                       text=True)
    line = [l for l in r.stdout.splitlines() if "Overall exposure level" in l]
    if not line:
        pytest.skip(f"systemd-analyze security --offline unsupported here: {r.stderr.strip()[:200]}")
    score = float(line[0].split(":")[1].split()[0])
    assert score <= 4.0, line[0]


def test_unit_has_the_required_settings():
    with open(UNIT) as f:
        text = f.read()
    for needed in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StartLimitBurst=", "User=spiderbot",
                   "SupplementaryGroups=dialout i2c", "CPUSchedulingPolicy=fifo", "CPUAffinity=",
                   "ProtectSystem=strict", "DevicePolicy=closed", "DeviceAllow=char-ttyUSB rw",
                   "DeviceAllow=char-ttyACM rw", "DeviceAllow=char-i2c rw", "NoNewPrivileges=yes",
                   "PrivateTmp=yes", "StateDirectory=spiderbot", "LogsDirectory=spiderbot", "ExecStopPost=",
                   "LimitMEMLOCK=infinity"):
        assert needed in text, needed
    assert "PrivateDevices=yes" not in text and "RestrictRealtime=yes" not in text


def test_install_dry_run_lists_every_step():
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    r = CliRunner().invoke(main, ["service", "install", "--dry-run"])
    assert r.exit_code == 0, r.output
    for needed in ("useradd", "venv", "pip", "/etc/spiderbot/spiderbot.yaml", "/etc/systemd/system/spiderbot-rt.service",
                   "/etc/udev/rules.d/99-spiderbot.rules", "daemon-reload", "udevadm"):
        assert needed in r.output
    r = CliRunner().invoke(main, ["service", "uninstall", "--dry-run"])
    assert r.exit_code == 0 and "disable" in r.output


def test_installed_config_points_at_state_and_logs_directories():
    from spiderbot_rt.robot.config import load_config
    from spiderbot_rt.service.install import _installed_config
    from conftest import CONFIG
    text = _installed_config(CONFIG)
    cfg = load_config("/etc/spiderbot/spiderbot.yaml", text)
    assert cfg.resolve(cfg.calibration_file) == "/var/lib/spiderbot/calibration.yaml"
    assert cfg.resolve(cfg.logging.dir) == "/var/log/spiderbot"


def test_install_uses_the_packaged_hardware_template_and_refuses_a_simulated_config():
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.robot.config import load_config
    from spiderbot_rt.service.install import HARDWARE_CONFIG, RULES_SRC, UNIT_SRC, _installed_config
    from conftest import CONFIG
    assert os.path.isfile(UNIT_SRC) and os.path.isfile(RULES_SRC)  # packaged with spiderbot_rt, not three dirs up
    cfg = load_config("/etc/spiderbot/spiderbot.yaml", _installed_config(HARDWARE_CONFIG))
    assert {b.port for b in cfg.buses.values()} == {"/dev/spiderbot/servo_left", "/dev/spiderbot/servo_right"}
    assert cfg.imu.transport == "bridge"
    rules = open(RULES_SRC).read()
    assert "spiderbot/servo_left" in rules and "spiderbot/servo_right" in rules  # the names the template uses
    r = CliRunner().invoke(main, ["service", "install", "--dry-run", "--config", CONFIG])
    assert r.exit_code == 2 and "simulated robot" in r.output and "Traceback" not in r.output


def test_torque_off_all_reaches_every_servo(config):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from conftest import CONFIG
    r = CliRunner().invoke(main, ["servo", "torque", "off", "--all", "--yes", "--config", CONFIG])
    assert r.exit_code == 0, r.output
    assert "bus left: torque off" in r.output and "bus right: torque off" in r.output


def test_doctor_reports_the_wakeup_latency_request(config, clock, world, monkeypatch):
    import dataclasses
    from spiderbot_rt.service import doctor
    cfg = config.with_ports(world.port_urls())
    row = lambda c: next(x for x in run_checks(c, clock=clock, imu_bus=world.imu, sim=True)  # noqa: E731
                         if x.name == "cpu wake-up latency")
    monkeypatch.setattr(doctor.os, "access", lambda p, mode: False)
    monkeypatch.setattr(doctor.os.path, "exists", lambda p: True)
    assert row(cfg).status == doctor.WARN and "udev rule" in row(cfg).detail
    monkeypatch.setattr(doctor.os, "access", lambda p, mode: True)
    assert row(cfg).status == doctor.PASS
    off = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, cpu_wakeup_latency_us=None))
    assert row(off).status == doctor.SKIP


# -- service install: pasteable lines, a temporary root, the offline wheelhouse -------------------------------

def _stubs(tmp_path, names=("useradd", "id", "systemctl", "udevadm")):
    """Harmless stand-ins on PATH for the system commands: each appends its argv to calls.log."""
    d = tmp_path / "stubs"
    d.mkdir()
    log = tmp_path / "calls.log"
    for n in names:
        f = d / n
        f.write_text(f'#!/bin/sh\nprintf "%s\\n" "{n} $*" >> "{log}"\n' + ("exit 1\n" if n == "id" else ""))
        f.chmod(0o755)
    return d, log


def _printed_lines(output: str) -> list[str]:
    return [ln.split("$ ", 1)[1] for ln in output.splitlines() if ln.startswith("    $ ")]


def test_install_dry_run_prints_lines_a_shell_runs_as_the_steps_say(tmp_path):
    """Every printed line, pasted into sh, runs the step's own argv (sh -c '... && ...' included: unquoted, it
    ran udevadm with no arguments and the rest outside the sh); the paths are under --root."""
    import json
    import sys
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.service.install import install_steps, uninstall_steps
    root = tmp_path / "root"
    r = CliRunner().invoke(main, ["service", "install", "--dry-run", "--root", str(root)])
    assert r.exit_code == 0, r.output
    lines = _printed_lines(r.output)
    steps = [s for s in install_steps(root=str(root)) if s.argv]
    assert len(lines) == len(steps) and any(s.argv[0] == "sh" for s in steps)
    dump = tmp_path / "argv.py"
    dump.write_text("import json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    for line, step in zip(lines, steps):   # the shell's reading of the line is the step's argv
        got = subprocess.run(["sh", "-c", f"{sys.executable} {dump} {line}"], capture_output=True, text=True)
        assert json.loads(got.stdout) == step.argv, line
    assert all(str(root) in s.what or not any(p in s.what for p in ("/etc/", "/opt/")) for s in
               install_steps(root=str(root)) + uninstall_steps(str(root)))
    stubs, log = _stubs(tmp_path)   # and run as they are, with stand-ins for the system commands
    env = {**os.environ, "PATH": f"{stubs}{os.pathsep}{os.environ['PATH']}"}
    for line in lines:
        if "venv" in line:
            continue  # the venv and pip steps: test_install_into_a_temporary_root_offline
        assert subprocess.run(["sh", "-c", line], env=env).returncode == 0, line
    calls = log.read_text().splitlines()
    assert calls == ["useradd --system --home-dir /var/lib/spiderbot --shell /usr/sbin/nologin --groups "
                     "dialout,i2c spiderbot", "systemctl daemon-reload", "udevadm control --reload-rules",
                     "udevadm trigger", "systemctl enable spiderbot-rt.service"], calls


def _wheelhouse(tmp_path):
    """A wheelhouse of this project's wheel alone, its requirement without dependencies (none are on this
    machine offline): enough to install the package offline into a venv."""
    import sys
    from spiderbot_rt.service.install import REPO, REQUIREMENTS
    wh = tmp_path / "wheelhouse"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                        str(wh), REPO], capture_output=True, text=True, timeout=300)
    if r.returncode:
        pytest.skip(f"cannot build the project's wheel here: {r.stderr.strip()[-300:]}")
    return wh, REQUIREMENTS


def test_install_into_a_temporary_root_offline_from_a_wheelhouse(tmp_path):
    """`service install --root R --wheelhouse W` run for real (system commands stood in): the venv in R, the
    package from W with pip --no-index (no registry reached), the config, unit and rules under R."""
    import sys
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    wh, _ = _wheelhouse(tmp_path)
    root = tmp_path / "root"
    r = CliRunner().invoke(main, ["service", "install", "--dry-run", "--root", str(root), "--wheelhouse", str(wh)])
    assert r.exit_code == 0, r.output
    pip_line = next(ln for ln in _printed_lines(r.output) if "/bin/pip " in ln)
    assert " --no-index --find-links " in pip_line and str(wh) in pip_line
    stubs, log = _stubs(tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    env.update(PATH=f"{stubs}{os.pathsep}{os.environ['PATH']}", PIP_CONFIG_FILE=os.devnull)
    # the package without its dependencies (this machine has no registry offline): --no-deps through pip's env
    env["PIP_NO_DEPS"] = "1"
    run = subprocess.run([sys.executable, "-m", "spiderbot_rt.cli", "service", "install", "--root", str(root),
                          "--wheelhouse", str(wh)], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert re.match(r"all \d+ steps done in [0-9.]+ s$", run.stdout.strip().splitlines()[-1]), run.stdout[-500:]
    venv = root / "opt" / "spiderbot" / "venv"
    assert list(venv.glob("lib/python3*/site-packages/spiderbot_rt/__init__.py"))
    assert (root / "etc" / "spiderbot" / "spiderbot.yaml").exists()
    assert (root / "etc" / "systemd" / "system" / "spiderbot-rt.service").exists()
    assert (root / "etc" / "udev" / "rules.d" / "99-spiderbot.rules").exists()
    assert "udevadm trigger" in log.read_text()


def test_a_wheelhouse_that_cannot_install_is_refused_before_anything_changes(tmp_path):
    from spiderbot_rt.errors import SetupRefused
    from spiderbot_rt.service.install import install_steps
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SetupRefused, match="no spiderbot_rt wheel"):
        install_steps(root=str(tmp_path / "r"), wheelhouse=str(empty))
    other = tmp_path / "other"
    other.mkdir()
    (other / "spiderbot_rt-0.1.0-py3-none-any.whl").write_bytes(b"")
    (other / "numpy-2.0-cp399-cp399-manylinux_2_28_aarch64.whl").write_bytes(b"")
    with pytest.raises(SetupRefused, match="cp399"):
        install_steps(root=str(tmp_path / "r"), wheelhouse=str(other))
    with pytest.raises(SetupRefused, match="no such directory"):
        install_steps(wheelhouse=str(tmp_path / "missing"))


def test_wheelhouse_downloads_binary_wheels_for_the_board():
    from spiderbot_rt.errors import SetupRefused
    from spiderbot_rt.service.install import platform_tags, wheelhouse_steps
    build, download, req = wheelhouse_steps("/tmp/wh", extras=("live", "fleet"))
    assert build.argv[3:6] == ["wheel", "--no-deps", "-w"]
    a = download.argv
    assert a[3:5] == ["download", "--only-binary=:all:"] and a[a.index("--python-version") + 1] == "3.13"
    plats = [a[i + 1] for i, x in enumerate(a) if x == "--platform"]
    # numpy and onnxruntime ship manylinux_2_27/2_28 aarch64 wheels only: manylinux2014 alone misses them
    assert {"manylinux2014_aarch64", "manylinux_2_28_aarch64", "manylinux_2_41_aarch64"} <= set(plats)
    assert "manylinux_2_42_aarch64" not in plats and a[-1].endswith("-py3-none-any.whl[live,fleet]")
    assert platform_tags("manylinux2014_aarch64") == ["manylinux2014_aarch64"]
    assert platform_tags("manylinux_2_17_aarch64") == ["manylinux2014_aarch64", "manylinux_2_17_aarch64"]
    with pytest.raises(SetupRefused, match="build-essential"):
        wheelhouse_steps("/tmp/wh", extras=("gamepad",))
