"""Opening a zenoh session from the ``fleet`` section of the config (or the CLI's endpoint options)."""

from __future__ import annotations

import json

from . import FleetError


def open_session(*, mode: str = "peer", listen=(), connect=(), multicast_scouting: bool = False,
                 zenoh_config: str = ""):
    """A zenoh session. Multicast scouting is off unless asked for: peers find each other through the
    listed endpoints (and zenoh's gossip over them), so a test or a lab network sees only what it names."""
    try:
        import zenoh
    except ImportError:
        raise FleetError("the fleet link needs eclipse-zenoh: pip install 'spiderbot_rt[fleet]'") from None
    try:
        cfg = zenoh.Config.from_file(zenoh_config) if zenoh_config else zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        raise FleetError(f"zenoh: {e}") from None


def from_config(fleet_cfg):
    return open_session(mode=fleet_cfg.mode, listen=fleet_cfg.listen, connect=fleet_cfg.connect,
                        multicast_scouting=fleet_cfg.multicast_scouting, zenoh_config=fleet_cfg.zenoh_config)
