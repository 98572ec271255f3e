"""``safety ...``: the supervisor's transition table and the persisted latch."""

from __future__ import annotations

import json
import os

import click

from .base import _load, config_option, json_option, main, sim_option


@main.group()
def safety():
    """The safety supervisor: its transition table and the latch a FAULT or ESTOP leaves behind."""


@safety.command("table")
@click.option("--all", "include_ignored", is_flag=True, help="also the rows that ignore their event")
@json_option
def safety_table(include_ignored, as_json):
    """Print the supervisor's transition table (state x event -> new state, actions)."""
    from ..control.supervisor import TABLE, format_table
    if as_json:
        click.echo(json.dumps([{"state": s.value, "event": e.value, "new": r.new.value,
                                "actions": [a.value for a in r.actions], "note": r.note}
                               for (s, e), r in TABLE.items()], indent=2))
    else:
        text = format_table(include_ignored=include_ignored)
        click.echo(text)
        shown = len(text.splitlines()) - 1
        click.echo(f"{shown} of {len(TABLE)} rows" + ("" if shown == len(TABLE) else
                   f" (the other {len(TABLE) - shown} ignore their event: same state, no action; --all shows them)"))


@safety.command("latch")
@config_option
@sim_option
@click.option("--clear", is_flag=True, help="clear everything shown: the latch, its causes and an unclean "
                                            "run's marker (refused while the daemon runs: send it a reset)")
@json_option
def safety_latch(config_path, sim, clear, as_json):
    """Show (or clear) the persisted state: the FAULT/ESTOP latch, its causes (first seen, restarts) and
    whether the previous run ended uncleanly. A latched or unclean state makes the next start latched.

    For the simulator: the config's own state and that of each of its --inject rehearsals."""
    from .. import runtime
    from ..control.persist import StateStore, commands_for, default_state_dir, legacy_paths, sim_paths, state_path
    config = _load(config_path)
    simulated = runtime.is_simulated(config, sim)
    d = default_state_dir(config.safety.state_dir)
    reset, clear_cmd = commands_for(config.path, simulated)
    if simulated:
        paths = sim_paths(d, config.path)
        stores = [StateStore(p, reset_command=reset, clear_command=clear_cmd) for p in paths]
        old = legacy_paths(d, True)   # the earlier layout's one simulator latch for every checkout
        if any(os.path.exists(p) for p in old):
            stores.append(StateStore(old[0], legacy=(old[1],)))
    else:
        stores = [StateStore(state_path(d, simulated=False), legacy=legacy_paths(d, False),
                             reset_command=reset, clear_command=clear_cmd)]
    pairs = [(s, s.report()) for s in stores]
    pairs = [(s, r) for i, (s, r) in enumerate(pairs) if i == 0 or r["latched"] or r["running"]]
    reports = [r for _, r in pairs]
    if clear:
        for s, r in pairs:
            s.clear_all()   # StateStoreError (one line) while the daemon runs
    if as_json:
        click.echo(json.dumps({"cleared": bool(clear), "stores": reports, "reset": reset, "clear": clear_cmd},
                              indent=2))
        return
    for r in reports:
        flags = []
        if r["latched"]:
            flags.append(f"{'cleared' if clear else 'latched'}: {r['state']} since {_when(r['since'])}")
        if r["daemon_running"]:
            flags.append(f"daemon running (pid {r['running'].get('pid')})")
        elif r["unclean_previous_run"]:
            flags.append(f"{'cleared' if clear else 'unclean'}: the previous run (pid "
                         f"{r['running'].get('pid')}) did not shut down cleanly")
        click.echo(f"{'; '.join(flags) or 'not latched'} ({r['file']})")
        for c in r["causes"]:
            click.echo(f"  {c['text']} (first seen {_when(c['first_seen'])}, restarts {c['restarts']})")
    if not clear and any(r["latched"] or r["unclean_previous_run"] for r in reports):
        click.echo(f"to clear: `{reset}` to the running daemon (re-checked before torque), or with it stopped "
                   f"`{clear_cmd}`")


def _when(t) -> str:
    import time
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(t))) if t else "?"
