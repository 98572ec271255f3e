"""Opening a zenoh session from the ``fleet`` section of the config (or the CLI's endpoint options)."""

from __future__ import annotations

import json

from . import FleetError


def _zenoh():
    try:
        import zenoh
    except ImportError:
        raise FleetError("the fleet link needs eclipse-zenoh: pip install 'spiderbot_rt[fleet]'") from None
    return zenoh


def make_config(*, mode: str = "", listen=(), connect=(), multicast_scouting: bool = False,
                zenoh_config: str = "", keep_trying: bool = False, default_mode: str = "peer"):
    """The zenoh.Config, checked here so that a bad endpoint or config file fails before anything opens.

    ``mode`` "": the ``zenoh_config`` file's mode, else ``default_mode``; a mode given that differs from
    the file's is refused (a robot whose robot.json5 says client must not quietly run as a peer, outside
    the router's access control).

    Multicast scouting is off unless asked for: peers find each other through the listed endpoints (and
    zenoh's gossip over them), so a test or a lab network sees only what it names. ``keep_trying``: keep
    reconnecting after a lost link, and in peer mode start even when no endpoint answers yet. (A zenoh
    client cannot open without its router: the robot's link retries the open in its own thread.)"""
    zenoh = _zenoh()
    try:
        session_config = zenoh.Config.from_file(zenoh_config) if zenoh_config else zenoh.Config()
        in_file = json.loads(session_config.get_json("mode"))  # None: the file sets none
        if mode and in_file and mode != in_file:
            raise FleetError(f"fleet mode {mode} conflicts with mode {in_file} in {zenoh_config}: drop one")
        mode = mode or in_file or default_mode
        session_config.insert_json5("mode", json.dumps(mode))
        if listen:
            session_config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            session_config.insert_json5("connect/endpoints", json.dumps(list(connect)))
            if keep_trying:
                session_config.insert_json5("connect/retry", json.dumps(
                    {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2}))
                if mode == "peer":
                    session_config.insert_json5("connect/exit_on_failure", "false")
                    session_config.insert_json5("connect/timeout_ms", "-1")
        session_config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        return session_config
    except (zenoh.ZError, ValueError, OSError) as e:
        raise FleetError(f"zenoh config: {str(e).split('  at ')[0]}") from None


def open_session(**options):
    """A zenoh session (``options``: those of ``make_config``)."""
    zenoh = _zenoh()
    session_config = make_config(**options)
    try:
        return zenoh.open(session_config)
    except zenoh.ZError as e:
        raise FleetError(f"zenoh: {str(e).split('  at ')[0]}") from None


def from_config(fleet_cfg, check_only: bool = False):
    """The robot's session from its ``fleet`` section (``check_only``: just validate it)."""
    options = dict(mode=fleet_cfg.mode, listen=fleet_cfg.listen, connect=fleet_cfg.connect,
                   multicast_scouting=fleet_cfg.multicast_scouting, zenoh_config=fleet_cfg.zenoh_config,
                   keep_trying=True)
    return make_config(**options) if check_only else open_session(**options)
