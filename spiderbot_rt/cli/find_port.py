"""``find-port``: which serial port is the board you unplug."""

from __future__ import annotations

import json

import click

from ..errors import SpiderbotError
from .base import json_option, main


@main.command("find-port")
@json_option
def find_port(as_json):
    """Unplug-and-replug: lists the serial ports, asks you to unplug one board, names the port that went."""
    from ..robot.ports import list_ports, removed
    before = list_ports()
    if not before:
        raise SpiderbotError("no serial ports found: is the servo board plugged in and powered?")
    click.echo("serial ports now: " + ", ".join(sorted(before)), err=True)
    click.prompt("unplug the USB cable of ONE servo board, then press Enter", default="", show_default=False,
                 err=True)
    gone = removed(before, list_ports())
    if len(gone) != 1:
        raise SpiderbotError(f"{len(gone)} ports disappeared ({', '.join(p.device for p in gone) or 'none'}): "
                             "unplug exactly one board and try again")
    p = gone[0]
    if as_json:
        click.echo(json.dumps({"device": p.device, "description": p.description, "serial_number": p.serial_number,
                               "vid_pid": p.vid_pid, "udev_match": p.udev_hint()}))
    else:
        click.echo(f"the board is {p.device} ({p.description or 'no description'}"
                   f"{', ' + p.vid_pid if p.vid_pid else ''}); plug it back in")
        click.echo(f"udev rule match: {p.udev_hint()} -> put it in 99-spiderbot.rules for a stable "
                   "/dev/spiderbot/servo_left|right name")
