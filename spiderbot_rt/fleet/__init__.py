"""The fleet link: many robots on one Zenoh network (the ``fleet`` extra: eclipse-zenoh).

Key space (``<name>`` is ``fleet.name``, default the config's ``robot``)::

    spiderbot/<name>/alive    liveliness token: present while the robot's daemon is connected
    spiderbot/<name>/status   JSON status at fleet.status_hz (state, battery, rate, faults, command ...)
    spiderbot/<name>/tick     JSON decimated tick record at fleet.tick_hz
    spiderbot/<name>/event    JSON state transition, published as soon as the link sees it
    spiderbot/<name>/ack      JSON {"accepted": bool, ...} per command received over the fleet
    spiderbot/<name>/cmd      commands to this robot      (subscribed)
    spiderbot/fleet/cmd       commands to every robot     (subscribed)

Commands are teleop datagrams, byte for byte (``teleop.wire``): signed with an operator's key and checked
by the teleop gate's own validation, through a door per key (see ``doors``), so the fleet adds no weaker
path to the servos and cannot forge a command (robots hold only public keys). The shipped zenoh configs
(``spiderbot_rt/data/zenoh``) add TLS and let only the operator's certificate publish on the command keys.
"""

from __future__ import annotations

from ..errors import SpiderbotError

PREFIX = "spiderbot"
FLEET_CMD = f"{PREFIX}/fleet/cmd"


class FleetError(SpiderbotError):
    """The fleet link cannot start (zenoh missing, a bad endpoint, a bad zenoh config file)."""


def key(name: str, leaf: str) -> str:
    return f"{PREFIX}/{name}/{leaf}"


def name_of(key_expr: str) -> str:
    """``spiderbot/<name>/...`` -> ``<name>``."""
    parts = str(key_expr).split("/")
    return parts[1] if len(parts) > 2 and parts[0] == PREFIX else ""
