"""``spiderbot-rt service install|uninstall [--dry-run]``: a virtual environment under /opt/spiderbot,
the config under /etc/spiderbot (calibration and logs pointed at the unit's State/LogsDirectory), the
teleop key table with a first operator key, the systemd unit and the udev rules, then systemd and udev
reloaded.

Keys: the hardware config is keyed (``teleop.keys_file: /etc/spiderbot/teleop-keys``). The install makes
that table (root-owned, mode 644: the service reads it, nobody but root changes it) holding one operator
key's *public* half, and writes the private half to ``/root/spiderbot-operator.key`` (mode 600, root
only: the service user cannot read it), then prints how to move it to the operator's machine and delete
it here. A robot never needs an operator's private key."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from typing import Callable

PREFIX = "/opt/spiderbot"
ETC = "/etc/spiderbot"
UNIT = "/etc/systemd/system/spiderbot-rt.service"
RULES = "/etc/udev/rules.d/99-spiderbot.rules"
USER = "spiderbot"
KEYS = os.path.join(ETC, "teleop-keys")           # teleop.keys_file of the hardware config
OPERATOR_KEY = "/root/spiderbot-operator.key"     # the first operator key, until it is handed over
DATA = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")
HARDWARE_CONFIG = os.path.join(DATA, "spiderbot-hardware.yaml")  # udev port names, UNO Q bridge IMU
UNIT_SRC = os.path.join(DATA, "systemd", "spiderbot-rt.service")
RULES_SRC = os.path.join(DATA, "systemd", "99-spiderbot.rules")
REPO = os.path.dirname(os.path.dirname(DATA))  # the source to pip-install when run from a checkout


@dataclass
class Step:
    what: str
    argv: list[str] | None = None
    action: Callable[[], None] | None = None
    skip_if: Callable[[], bool] | None = None

    def render(self) -> str:
        return self.what + (f"\n    $ {' '.join(self.argv)}" if self.argv else "")


def _installed_config(src: str) -> str:
    """The config for /etc: calibration in the StateDirectory, logs in the LogsDirectory."""
    out = []
    with open(src) as f:
        for line in f:
            if line.startswith("calibration_file:"):
                line = "calibration_file: /var/lib/spiderbot/calibration.yaml\n"
            elif line.strip().startswith("dir:") and out and any("logging:" in l for l in out[-3:]):
                line = "  dir: /var/log/spiderbot\n"
            out.append(line)
    return "".join(out)


def _write(path: str, text: str, mode: int = 0o644) -> Callable[[], None]:
    def act():
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write(text)
        os.chmod(path, mode)
    return act


def _make_keys(table: str = KEYS, operator_key: str = OPERATOR_KEY, kid: str = "operator", echo=print):
    """The robot's key table with one operator key (root-owned 644), the private key beside root (600).
    An operator key left by an earlier install (the table since removed) is kept, never overwritten: its
    public key goes into the new table (it may already be handed over)."""
    from ..teleop.keys import add_to_table, write_operator_key
    from ..teleop.wire import Signer, TeleopError, load_key
    if os.path.exists(operator_key):
        old = load_key(operator_key)
        if not isinstance(old, Signer):
            raise TeleopError(f"{operator_key} exists and is not an operator key: move it away and run the "
                              "install again")
        kid, pub = old.kid, old.public_hex()
        echo(f"    kept the operator key {kid!r} an earlier install left in {operator_key}")
    else:
        pub = write_operator_key(operator_key, kid)
    add_to_table(table, kid, "operator", pub, owner=(0, 0) if os.geteuid() == 0 else None)
    echo(HANDOVER.format(key=operator_key, table=table, kid=kid))


HANDOVER = """    operator key {kid!r} written to {key} (mode 600, root only); its public key is in {table}.
    Hand it over, then delete it here (a robot never needs an operator's private key):
      operator$ scp root@ROBOT:{key} ~/.config/spiderbot/operator.key && chmod 600 ~/.config/spiderbot/operator.key
      robot$    sudo shred -u {key}
      operator$ spiderbot-rt teleop --host ROBOT --key ~/.config/spiderbot/operator.key
    More operators (or observers, who may only e-stop): spiderbot-rt teleop keygen --id NAME --out NAME.key
    on the operator's machine, then append the printed line to {table} on each robot."""


def _source() -> str:
    """What to pip-install: this source tree when running from a checkout, else the installed
    distribution by name at this version."""
    if os.path.exists(os.path.join(REPO, "pyproject.toml")):
        return REPO
    from ..logs.provenance import software_version
    return f"spiderbot_rt=={software_version()}"


def check_real_config(path: str) -> None:
    """The service drives the real robot: a description of the simulated one cannot start there."""
    from ..errors import SetupRefused
    from ..robot.config import load_config
    cfg = load_config(path)
    sim_ports = [n for n, b in cfg.buses.items() if b.port.startswith("sim://")]
    if sim_ports or cfg.imu.transport == "sim":
        raise SetupRefused(f"{path}: describes the simulated robot (sim:// ports or imu.transport: sim); the "
                           f"service needs the real one: start from {HARDWARE_CONFIG} (the default)")


def install_steps(config_src: str | None = None, source: str | None = None) -> list[Step]:
    config_src = config_src or HARDWARE_CONFIG
    check_real_config(config_src)
    source = source or _source()
    unit, rules = UNIT_SRC, RULES_SRC
    venv = os.path.join(PREFIX, "venv")
    return [
        Step(f"create system user {USER} (groups dialout, i2c)",
             ["useradd", "--system", "--home-dir", "/var/lib/spiderbot", "--shell", "/usr/sbin/nologin",
              "--groups", "dialout,i2c", USER],
             skip_if=lambda: subprocess.run(["id", USER], capture_output=True).returncode == 0),
        Step(f"create the virtual environment {venv}", [sys.executable, "-m", "venv", venv]),
        Step(f"install spiderbot_rt from {source} into it", [os.path.join(venv, "bin", "pip"), "install",
                                                            "--upgrade", source]),
        Step(f"install the config as {ETC}/spiderbot.yaml (kept if it exists)",
             action=_write(os.path.join(ETC, "spiderbot.yaml"), _installed_config(config_src)),
             skip_if=lambda: os.path.exists(os.path.join(ETC, "spiderbot.yaml"))),
        Step(f"create the teleop key table {KEYS} (root, mode 644) and an operator key {OPERATOR_KEY} "
             "(root, mode 600) to hand over (kept if the table exists; a key left there is reused)",
             action=_make_keys, skip_if=lambda: os.path.exists(KEYS)),
        Step(f"install the unit {UNIT}", action=lambda: shutil.copyfile(unit, UNIT)),
        Step(f"install the udev rules {RULES} (edit the serial numbers in it)",
             action=lambda: shutil.copyfile(rules, RULES)),
        Step("reload systemd", ["systemctl", "daemon-reload"]),
        Step("reload and re-trigger udev", ["sh", "-c", "udevadm control --reload-rules && udevadm trigger"]),
        Step("enable the service at boot", ["systemctl", "enable", "spiderbot-rt.service"]),
    ]


def uninstall_steps() -> list[Step]:
    return [
        Step("stop and disable the service", ["systemctl", "disable", "--now", "spiderbot-rt.service"]),
        Step(f"remove {UNIT}", action=lambda: os.path.exists(UNIT) and os.unlink(UNIT)),
        Step(f"remove {RULES}", action=lambda: os.path.exists(RULES) and os.unlink(RULES)),
        Step("reload systemd", ["systemctl", "daemon-reload"]),
        Step("reload udev", ["udevadm", "control", "--reload-rules"]),
        Step(f"remove {PREFIX} (config and teleop keys in {ETC}, calibration in /var/lib/spiderbot and logs in "
             "/var/log/spiderbot are kept)", action=lambda: shutil.rmtree(PREFIX, ignore_errors=True)),
    ]


def execute(steps: list[Step], dry_run: bool, echo=print) -> int:
    if not dry_run and os.geteuid() != 0:
        echo("error: installing a system service needs root (sudo); --dry-run shows the steps")
        return 2
    for i, step in enumerate(steps, 1):
        skipped = step.skip_if() if step.skip_if else False
        echo(f"[{i}/{len(steps)}] {step.render()}{'   (already done, skipped)' if skipped else ''}")
        if dry_run or skipped:
            continue
        if step.argv:
            r = subprocess.run(step.argv)
            if r.returncode != 0:
                echo(f"error: step {i} failed with exit code {r.returncode}")
                return 1
        elif step.action:
            from ..errors import SpiderbotError
            try:
                step.action()
            except (SpiderbotError, OSError) as e:  # one line, never a traceback halfway through
                echo(f"error: step {i} failed: {e}")
                return 1
    return 0
