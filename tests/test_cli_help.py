"""Help that helps: every option says what it does and shows its default; the run status line fits an
80-column terminal; every reporting command has --json."""

import click
from click.testing import CliRunner

from spiderbot_rt.cli import main
from spiderbot_rt.cli.run import status_line


def _commands(cmd=main, path=()):
    yield path, cmd
    if isinstance(cmd, click.Group):
        for name, sub in cmd.commands.items():
            yield from _commands(sub, path + (name,))


# bench and teleop have help on every option today too, but other sessions are adding commands there:
# they join this set once those have help
CHECKED = {"run", "doctor", "service", "servo", "calibrate", "imu", "log", "replay", "policy", "sim-bus", "find-port"}


def test_every_command_and_option_has_help_and_defaults_are_shown():
    missing = [(" ".join(p), o.opts[0]) for p, c in _commands() for o in c.params
               if (not p or p[0] in CHECKED) and isinstance(o, click.Option) and not o.help
               and o.name not in ("help", "version")]
    assert not missing, missing
    assert not [p for p, c in _commands() if not c.help]
    r = CliRunner().invoke(main, ["servo", "scan", "--help"])
    assert "[default: 0-253]" in r.output
    r = CliRunner().invoke(main, ["run", "--help"])
    assert "default: 0.0" in r.output


def test_reporting_commands_have_json():
    reporting = ["run", "doctor", "policy inspect", "calibrate verify", "replay info", "replay policy", "replay sim",
                 "servo scan", "imu read", "find-port"]
    cmds = {" ".join(p): c for p, c in _commands()}
    assert not [r for r in reporting if "--json" not in {o for p in cmds[r].params for o in p.opts}]


def test_status_line_fits_80_columns_at_its_widest():
    line = status_line("SHUTDOWN", 9_999_999, 1000.0, 999.99, 99999, 12.34, -1.23, -1.23, -1.23)
    assert len(line) <= 79
    assert "SHUTDOWN" in line and "12.34 V" in line
    assert len(status_line("RUNNING", 12, 50.0, 0.12, 0, float("nan"), 0.2, 0.0, 0.1)) <= 79
