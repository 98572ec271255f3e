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

import glob
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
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
        # shlex.join: the line pastes into a shell as the very argv that runs (sh -c '... && ...' included)
        return self.what + (f"\n    $ {shlex.join(self.argv)}" if self.argv else "")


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
    """The robot's key table with one operator key (root-owned 644), the private key beside root (600)."""
    from ..teleop.keys import add_to_table, write_operator_key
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


def rooted(root: str, path: str) -> str:
    """``path`` under ``root`` ("" : the system itself), like make's DESTDIR."""
    return os.path.join(os.path.abspath(root), path.lstrip("/")) if root else path


def _rooted_paths(root: str) -> tuple[str, str, str, str]:
    return tuple(rooted(root, p) for p in (PREFIX, ETC, UNIT, RULES))


def _rooted_keys(root: str) -> tuple[str, str]:
    return rooted(root, KEYS), rooted(root, OPERATOR_KEY)


def _dirs(*paths: str) -> None:
    for p in paths:
        os.makedirs(os.path.dirname(p), exist_ok=True)


def _copy(src: str, dst: str) -> None:
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    shutil.copyfile(src, dst)


REQUIREMENTS = "spiderbot-requirements.txt"   # in a wheelhouse: what `service install --wheelhouse` installs
# The UNO Q's image is Debian 13 (glibc 2.41, Python 3.13). pip takes --platform tags literally (pip 23-25 expand
# only manylinux2014/2010, not manylinux_2_N), so a glibc-2.41 board gets every manylinux tag up to its own.
DEFAULT_PLATFORM = "manylinux_2_41_aarch64"
DEFAULT_PYTHON = "3.13"


def platform_tags(platform: str) -> list[str]:
    """``manylinux_2_N_ARCH`` -> manylinux2014_ARCH and manylinux_2_17_ARCH .. manylinux_2_N_ARCH (every glibc
    it runs wheels of); any other tag as it is."""
    m = re.fullmatch(r"manylinux_2_(\d+)_(\w+)", platform)
    if not m or int(m.group(1)) < 17:
        return [platform]
    n, arch = int(m.group(1)), m.group(2)
    return [f"manylinux2014_{arch}"] + [f"manylinux_2_{k}_{arch}" for k in range(17, n + 1)]


def _project_version() -> str:
    pyproject = os.path.join(REPO, "pyproject.toml")
    if os.path.exists(pyproject):
        import tomllib
        with open(pyproject, "rb") as f:
            return tomllib.load(f)["project"]["version"]
    from ..logs.provenance import software_version
    return software_version()


def wheelhouse_steps(out: str, platform: str = DEFAULT_PLATFORM, python_version: str = DEFAULT_PYTHON,
                     extras: tuple[str, ...] = (), source: str | None = None) -> list[Step]:
    """Build, on a machine with the package registry, everything ``service install --wheelhouse`` needs
    offline: the project's own wheel and binary wheels of every dependency for the board's platform and
    Python (``pip download --only-binary=:all:``: no sdist that would need a compiler on the board)."""
    from ..errors import SetupRefused
    if "gamepad" in extras:
        raise SetupRefused("the gamepad extra needs evdev, which has no aarch64 wheel: install build-essential "
                           "and the kernel headers (linux-headers-$(uname -r)) on the board and pip install "
                           "'spiderbot_rt[gamepad]' there")
    version = _project_version()
    out = os.path.abspath(out)
    wheel = os.path.join(out, f"spiderbot_rt-{version}-py3-none-any.whl")
    want = f"spiderbot_rt[{','.join(extras)}]=={version}" if extras else f"spiderbot_rt=={version}"
    source = source or _source()
    pip = [sys.executable, "-m", "pip"]
    build = (Step(f"build the project's wheel from {source}", pip + ["wheel", "--no-deps", "-w", out, source])
             if os.path.isdir(source) else
             Step(f"download the project's wheel {want}", pip + ["download", "--no-deps", "--only-binary=:all:",
                                                                  "-d", out, f"spiderbot_rt=={version}"]))
    plats = [a for p in platform_tags(platform) for a in ("--platform", p)]
    return [
        build,
        Step(f"download binary wheels of its dependencies for {platform}, Python {python_version}",
             pip + ["download", "--only-binary=:all:", "--python-version", python_version, *plats, "-d", out,
                    f"{wheel}[{','.join(extras)}]" if extras else wheel]),
        Step(f"write {os.path.join(out, REQUIREMENTS)} ({want}: what service install --wheelhouse installs)",
             action=_write(os.path.join(out, REQUIREMENTS), want + "\n")),
    ]


def _check_wheelhouse(path: str) -> None:
    """A wheelhouse that cannot install here is refused before anything is changed."""
    from ..errors import SetupRefused
    if not os.path.isdir(path):
        raise SetupRefused(f"--wheelhouse {path}: no such directory (build it with spiderbot-rt service wheelhouse)")
    wheels = [os.path.basename(w) for w in glob.glob(os.path.join(path, "*.whl"))]
    if not any(w.startswith("spiderbot_rt-") for w in wheels):
        raise SetupRefused(f"--wheelhouse {path}: no spiderbot_rt wheel in it (build it with spiderbot-rt service "
                           "wheelhouse)")
    here = f"cp{sys.version_info.major}{sys.version_info.minor}"
    tags = {m.group(1) for w in wheels for m in [re.search(r"-(cp3\d+)-", w)] if m}
    if tags and here not in tags:
        raise SetupRefused(f"--wheelhouse {path}: its wheels are for {', '.join(sorted(tags))}, this Python is "
                           f"{here} (build it with --python-version {sys.version_info.major}."
                           f"{sys.version_info.minor})")


def install_steps(config_src: str | None = None, source: str | None = None, *, root: str = "",
                  wheelhouse: str | None = None) -> list[Step]:
    """The install, each step one shell line or one file written. ``root``: every path under it (a rehearsal
    or a test; the system commands still run as they are); ``wheelhouse``: install offline from it."""
    config_src = config_src or HARDWARE_CONFIG
    check_real_config(config_src)
    source = source or _source()
    unit, rules = UNIT_SRC, RULES_SRC
    PREFIX, ETC, UNIT, RULES = _rooted_paths(root)  # noqa: N806 (the module's paths, under root)
    KEYS, OPERATOR_KEY = _rooted_keys(root)  # noqa: N806
    venv = os.path.join(PREFIX, "venv")
    pip = [os.path.join(venv, "bin", "pip"), "install", "--upgrade"]
    if wheelhouse:
        wheelhouse = os.path.abspath(wheelhouse)
        _check_wheelhouse(wheelhouse)
        req = os.path.join(wheelhouse, REQUIREMENTS)
        what = ["-r", req] if os.path.exists(req) else ["spiderbot_rt"]
        install = Step(f"install spiderbot_rt offline from the wheelhouse {wheelhouse} into it",
                       pip + ["--no-index", "--find-links", wheelhouse, *what])
    else:
        install = Step(f"install spiderbot_rt from {source} into it", pip + [source])
    return [
        Step(f"create system user {USER} (groups dialout, i2c)",
             ["useradd", "--system", "--home-dir", "/var/lib/spiderbot", "--shell", "/usr/sbin/nologin",
              "--groups", "dialout,i2c", USER],
             skip_if=lambda: subprocess.run(["id", USER], capture_output=True).returncode == 0),
        Step(f"create the virtual environment {venv}", [sys.executable, "-m", "venv", venv]),
        install,
        Step(f"install the config as {ETC}/spiderbot.yaml (kept if it exists)",
             action=_write(os.path.join(ETC, "spiderbot.yaml"), _installed_config(config_src)),
             skip_if=lambda: os.path.exists(os.path.join(ETC, "spiderbot.yaml"))),
        Step(f"create the teleop key table {KEYS} (root, mode 644) and an operator key {OPERATOR_KEY} "
             "(root, mode 600) to hand over (kept if the table exists)",
             action=lambda: (_dirs(KEYS, OPERATOR_KEY), _make_keys(KEYS, OPERATOR_KEY)),
             skip_if=lambda: os.path.exists(KEYS)),
        Step(f"install the unit {UNIT}", action=lambda: _copy(unit, UNIT)),
        Step(f"install the udev rules {RULES} (edit the serial numbers in it)",
             action=lambda: _copy(rules, RULES)),
        Step("reload systemd", ["systemctl", "daemon-reload"]),
        Step("reload and re-trigger udev", ["sh", "-c", "udevadm control --reload-rules && udevadm trigger"]),
        Step("enable the service at boot", ["systemctl", "enable", "spiderbot-rt.service"]),
    ]


def uninstall_steps(root: str = "") -> list[Step]:
    PREFIX, ETC, UNIT, RULES = _rooted_paths(root)  # noqa: N806 (the module's paths, under root)
    return [
        Step("stop and disable the service", ["systemctl", "disable", "--now", "spiderbot-rt.service"]),
        Step(f"remove {UNIT}", action=lambda: os.path.exists(UNIT) and os.unlink(UNIT)),
        Step(f"remove {RULES}", action=lambda: os.path.exists(RULES) and os.unlink(RULES)),
        Step("reload systemd", ["systemctl", "daemon-reload"]),
        Step("reload udev", ["udevadm", "control", "--reload-rules"]),
        Step(f"remove {PREFIX} (config and teleop keys in {ETC}, calibration in /var/lib/spiderbot and logs in "
             "/var/log/spiderbot are kept)", action=lambda: shutil.rmtree(PREFIX, ignore_errors=True)),
    ]


def execute(steps: list[Step], dry_run: bool, echo=print, *, need_root: bool = True) -> int:
    """Run (or, dry, print) the steps in order; each step's time and the total are printed."""
    if need_root and not dry_run and os.geteuid() != 0:
        echo("error: installing a system service needs root (sudo); --dry-run shows the steps")
        return 2
    t0 = time.monotonic()
    for i, step in enumerate(steps, 1):
        skipped = step.skip_if() if step.skip_if else False
        echo(f"[{i}/{len(steps)}] {step.render()}{'   (already done, skipped)' if skipped else ''}")
        if dry_run or skipped:
            continue
        t = time.monotonic()
        if step.argv:
            r = subprocess.run(step.argv)
            if r.returncode != 0:
                echo(f"error: step {i} failed with exit code {r.returncode}")
                return 1
        elif step.action:
            step.action()
        echo(f"    done in {time.monotonic() - t:.1f} s")
    if not dry_run:
        echo(f"all {len(steps)} steps done in {time.monotonic() - t0:.1f} s")
    return 0
