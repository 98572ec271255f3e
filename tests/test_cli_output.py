"""What a person reads: every command of the README's CLI table, run on the simulator (in this process,
through click's CliRunner, on the simulated clock: `run --clock sim`, and for the other commands the SimClock standing in
for RealClock), prints no Python repr: no ``None``, ``nan``, ``inf`` or ``<... object at 0x...>``. A missing value
reads ``-`` in human output and ``null`` in ``--json`` (strict JSON: no NaN or Infinity).

The list of command lines below is checked against the README's CLI table, so a command added there and not
here fails ``test_every_readme_command_is_covered``; the ones not run here say why (``NOT_RUN``)."""

from __future__ import annotations

import json
import os
import re
import shutil

import pytest
from click.testing import CliRunner

from conftest import CONFIG, REPO

# a Python repr where a person reads: None, nan/inf (any case, signed), a default object repr
REPR = re.compile(r"\b(None|nan|NaN|inf|Infinity)\b|<[A-Za-z_.]+ object at 0x[0-9a-f]+>")

# README command -> why this test does not run it (each is exercised elsewhere, or cannot run here)
NOT_RUN = {
    "sim-bus": "serves ptys until stopped (tests/test_sdk_interop.py runs it)",
    "find-port": "waits for a board to be unplugged (tests/test_cli_servo.py, with stand-in port lists)",
    "teleop gamepad": "needs evdev and an input device",
    "servo setup": "guided, one servo connected at a time (tests/test_servo_setup.py)",
    "calibrate direction": "asks a person which way each joint moved",
    "calibrate range": "records hand movement on a live table in real time (tests/test_hardware.py area)",
    "bench": "performance figures, minutes each (their own tests run short versions)",
    "fleet": "needs a zenoh router (tests/test_fleet.py)",
}

# {LOG}: the faulted run's log, {TMP}: a scratch directory; each line runs with --config {CFG} where it takes one
RUNS = [
    "run --sim --clock sim --duration 6 --inject '3s battery volts 6.2' --no-teleop --vx 0.2 --log-dir {TMP}/runlogs --config {CFG}",
    "run --sim --clock sim --duration 1 --no-teleop --no-log --config {CFG}",
    "run --sim --clock sim --duration 1 --no-teleop --no-log --json --config {CFG}",
    "doctor --sim --config {CFG}",
    "doctor --sim --json --config {CFG}",
    "servo ping 1 --config {CFG}",
    "servo read 2 present_position present_voltage present_temperature --config {CFG}",
    "servo write 2 goal_position 2048 --yes --config {CFG}",
    "servo scan --config {CFG}",
    "servo scan --json --config {CFG}",
    "servo set-id 20 --yes --config {CFG}",
    "servo set-baud 500000 --yes --config {CFG}",
    "servo prepare --yes --config {CFG}",
    "servo monitor --count 2 --config {CFG}",
    "servo torque on 1 2 --yes --config {CFG}",
    "servo torque off --all --yes --config {CFG}",
    "servo dump 2 -o {TMP}/dump2.yaml --config {CFG}",
    "servo restore {TMP}/dump2.yaml --yes --config {CFG}",
    "calibrate zero --yes --config {CFG}",
    "calibrate scale FL_coxa --sim --yes --config {CFG}",
    "calibrate verify --config {CFG}",
    "calibrate verify --json --config {CFG}",
    "imu read --count 3 --config {CFG}",
    "imu read --count 3 --json --config {CFG}",
    "imu calibrate --sim --seconds 0.2 --yes --config {CFG}",
    "policy inspect builtin:demo_tripod --config {CFG}",
    "policy inspect builtin:demo_tripod --json --config {CFG}",
    "teleop --config {CFG}",
    "teleop keygen --id op --out {TMP}/op.key --table {TMP}/keys",
    "teleop --config {CFG} --port 9 send --vx 0.1",
    "log recover {LOG} -o {TMP}/recovered.mcap",
    "replay info {LOG}",
    "replay info {LOG} --json",
    "replay policy {LOG} --config {CFG}",
    "replay sim {LOG} --log-dir {TMP}/replaylogs --config {CFG}",
    "replay plot {LOG} --out {TMP}/plots",
    "replay export {LOG} --csv {TMP}/csv --topics /state,/timing",
    "service install --dry-run",
    "service uninstall --dry-run",
    "service wheelhouse -o {TMP}/wheelhouse --extras live --dry-run",
    "safety table",
    "safety table --json",
    "safety latch --sim --config {CFG}",
    "safety latch --sim --json --config {CFG}",
    "safety latch --sim --clear --config {CFG}",
]


def _readme_commands() -> list[str]:
    """The command words of each row of the README's CLI table (``servo ping\\|read`` -> two)."""
    with open(os.path.join(REPO, "README.md")) as f:
        text = f.read()
    table = text.split("| command | what it does |", 1)[1].split("\n\n", 1)[0]
    out = []
    for row in table.splitlines()[2:]:
        first = row.split(" | ", 1)[0].lstrip("| ")
        for span in re.findall(r"`([^`]+)`", first):
            words = []
            for w in span.replace("\\|", "|").split():
                if w.startswith(("[", "-", "...")) or re.match(r"[A-Z]", w):
                    break
                words.append(w)
            *head, last = words
            out += [" ".join([*head, alt]) for alt in last.split("|")]
    return out


def _command_path(line: str) -> str:
    """The (sub)command names a line invokes, as click resolves them."""
    import click
    from spiderbot_rt.cli import main
    cmd, words = main, []
    for w in line.split():
        if isinstance(cmd, click.Group) and w in cmd.commands:
            cmd = cmd.commands[w]
            words.append(w)
    return " ".join(words)


def test_every_readme_command_is_covered():
    run = {_command_path(line) for line in RUNS} | {"servo torque on", "servo torque off"}
    missing = [c for c in _readme_commands()
               if not any(r == c or r.startswith(c + " ") for r in run) and c.split()[0] not in NOT_RUN
               and c not in NOT_RUN]
    assert not missing, f"README commands neither run here nor in NOT_RUN: {missing}"


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    shutil.copy(CONFIG, d / "spiderbot.yaml")   # its calibration files land beside it, not in the repo
    return d


@pytest.fixture(autouse=True)
def simulated_clock(monkeypatch):
    """Every command's RealClock is the simulated one: waits cost no real time, and the figures (timing
    rows, rates) are the model's, the same on every machine."""
    from spiderbot_rt import timebase
    monkeypatch.setattr(timebase, "RealClock", timebase.SimClock)


def _invoke(line: str, scratch, log: str = ""):
    import shlex
    from spiderbot_rt.cli import main
    args = shlex.split(line.format(CFG=scratch / "spiderbot.yaml", TMP=scratch, LOG=log))
    return CliRunner().invoke(main, args, catch_exceptions=False)


@pytest.fixture(scope="module")
def faulted_log(scratch, tmp_path_factory):
    """A run that faults (the pack sags below the cutoff 3 s in; every servo still answers, so the final torque
    off is verified and the run exits 3) and the log it wrote."""
    mp = pytest.MonkeyPatch()
    from spiderbot_rt import timebase
    mp.setattr(timebase, "RealClock", timebase.SimClock)
    mp.setenv("SPIDERBOT_STATE_DIR", str(scratch / "state"))
    try:
        r = _invoke(RUNS[0], scratch)
    finally:
        mp.undo()
    assert r.exit_code == 3, r.output
    # the latch as the run left it, for the test that pastes the run's last line (others clear theirs)
    shutil.copytree(scratch / "state", scratch / "state-latched")
    logs = sorted((scratch / "runlogs").glob("*.mcap"))
    assert logs, r.output
    return str(logs[-1]), r


def _reprs(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if REPR.search(ln)]


@pytest.mark.parametrize("line", RUNS[1:])
def test_no_python_reprs_in_what_a_person_reads(line, scratch, faulted_log, monkeypatch):
    monkeypatch.setenv("SPIDERBOT_STATE_DIR", str(scratch / "state"))
    r = _invoke(line, scratch, faulted_log[0])
    assert r.exit_code in (0, 1, 2, 3), (line, r.exit_code, r.output)
    assert "Traceback" not in r.output and "internal error" not in r.output, r.output
    if "--json" in line.split():
        _check_json(r.stdout)
    else:
        bad = _reprs(r.output)
        assert not bad, f"{line}: {bad}"


def test_the_faulted_run_itself(faulted_log):
    _, r = faulted_log
    assert not _reprs(r.output), _reprs(r.output)


def _check_json(text: str) -> None:
    """One JSON document, or one per line; a missing value is null (never the string "None" or NaN)."""
    text = text.strip()
    try:
        docs = [json.loads(text)]
    except ValueError:
        docs = [json.loads(ln) for ln in text.splitlines() if ln.strip()]

    def walk(v):
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, str):
            # a value that was missing must be null, not its repr (a string that merely holds such a
            # word, e.g. an ONNX file's own metadata "-inf;inf", is data)
            assert not REPR.fullmatch(v.strip()), v
        elif isinstance(v, float):
            assert v == v and abs(v) != float("inf"), v
    for d in docs:
        walk(d)
    # strict JSON: Python's json writes NaN/Infinity as bare words, which JSON has not
    assert not re.search(r"\b(NaN|Infinity)\b", text), text[:500]


def _shell(line: str, env: dict) -> "subprocess.CompletedProcess":
    """``line`` as a person would paste it: through sh, with this venv's spiderbot-rt first on PATH."""
    import subprocess
    import sys
    path = os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")
    return subprocess.run(["sh", "-c", line], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env, "PATH": path})


def test_a_latched_run_ends_with_the_commands_to_inspect_and_clear_it_and_they_work(faulted_log, scratch):
    import shlex
    import sys
    if not os.path.exists(os.path.join(os.path.dirname(sys.executable), "spiderbot-rt")):
        pytest.skip("the spiderbot-rt entry point is not installed beside this interpreter")
    log, r = faulted_log
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("latched in FAULT: inspect with "), r.stdout[-800:]
    cfg = shlex.quote(str(scratch / "spiderbot.yaml"))
    info = f"spiderbot-rt replay info {shlex.quote(log)}"
    show = f"spiderbot-rt safety latch --sim --config {cfg}"
    reset = f"spiderbot-rt teleop --config {cfg} send --reset"
    clear = f"spiderbot-rt safety latch --clear --sim --config {cfg}"
    assert last == (f"latched in FAULT: inspect with {info} and {show}; once the cause is fixed, reset a running "
                    f"daemon with {reset} or, with the daemon stopped, clear the latch with {clear}")
    env = {"SPIDERBOT_STATE_DIR": str(scratch / "state-latched")}
    got = _shell(info, env)
    assert got.returncode == 0 and "below 6.6 V" in got.stdout, got.stderr
    got = _shell(reset, env)  # no daemon runs here: the command is understood and finds no one to answer
    assert got.returncode == 1 and "no status reply" in got.stdout, (got.stdout, got.stderr)
    got = _shell(show, env)   # every state file of this config: the plain one and this rehearsal's
    assert got.returncode == 0 and "latched: FAULT" in got.stdout, (got.stdout, got.stderr)
    got = _shell(clear, env)
    assert got.returncode == 0 and "cleared" in got.stdout, (got.stdout, got.stderr)
    got = _shell(show, env)
    assert got.returncode == 0 and "latched: FAULT" not in got.stdout and "not latched" in got.stdout, got.stdout


def test_a_clean_run_names_no_next_steps(scratch, monkeypatch):
    monkeypatch.setenv("SPIDERBOT_STATE_DIR", str(scratch / "clean-state"))
    r = _invoke("run --sim --clock sim --duration 1 --no-teleop --no-log --config {CFG}", scratch)
    assert r.exit_code == 0 and "latched" not in r.stdout, r.output
