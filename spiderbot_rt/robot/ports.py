"""Which serial port is which board: LeRobot's unplug-and-replug flow (``spiderbot-rt find-port``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PortInfo:
    device: str
    description: str = ""
    serial_number: str = ""
    vid_pid: str = ""

    def udev_hint(self) -> str:
        """The match a udev rule needs for a stable name (see the packaged 99-spiderbot.rules)."""
        if self.serial_number:
            return f'ATTRS{{serial}}=="{self.serial_number}"'
        return "no USB serial number: match on ENV{ID_PATH} (udevadm info -q property -n " + self.device + ")"


def list_ports() -> dict[str, PortInfo]:
    from serial.tools import list_ports as lp
    out = {}
    for p in lp.comports():
        vid_pid = f"{p.vid:04x}:{p.pid:04x}" if p.vid is not None and p.pid is not None else ""
        out[p.device] = PortInfo(p.device, p.description or "", p.serial_number or "", vid_pid)
    return out


def removed(before: dict[str, PortInfo], after: dict[str, PortInfo]) -> list[PortInfo]:
    return [p for d, p in sorted(before.items()) if d not in after]
