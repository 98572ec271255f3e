"""A gamepad as the operator's controller (evdev, an optional extra: pip install 'spiderbot_rt[gamepad]').

Left stick: vx (forward) and vy (left); right stick x: wz; A (BTN_SOUTH) held: deadman, no motion
without it; B (BTN_EAST): stand; X (BTN_NORTH on some pads): e-stop; START: reset. Sent at a fixed 25 Hz
whatever the events, with a deadzone, scaled to the policy's command ranges.
"""

from __future__ import annotations

import time

from .wire import LIMITS

DEADZONE = 0.08


def normalise(value: int, lo: int, hi: int) -> float:
    """An absolute axis reading to -1..1 (centre 0), with the deadzone removed."""
    mid, half = (lo + hi) / 2, (hi - lo) / 2 or 1
    x = max(-1.0, min(1.0, (value - mid) / half))
    if abs(x) < DEADZONE:
        return 0.0
    return (abs(x) - DEADZONE) / (1 - DEADZONE) * (1 if x > 0 else -1)


def command_from_axes(lx: float, ly: float, rx: float, deadman: bool) -> tuple[float, float, float]:
    """Stick up is negative on evdev pads: forward = -ly. Left/right likewise: left = -lx."""
    if not deadman:
        return 0.0, 0.0, 0.0
    return (round(-ly * LIMITS["vx"], 3), round(-lx * LIMITS["vy"], 3), round(-rx * LIMITS["wz"], 3))


def run(sender, device_path: str | None = None, rate_hz: float = 25.0, echo=print) -> None:
    try:
        import evdev
        from evdev import ecodes
    except ImportError:
        raise RuntimeError("the gamepad needs evdev: pip install 'spiderbot_rt[gamepad]'") from None
    path = device_path or next((p for p in evdev.list_devices()
                                if ecodes.EV_ABS in evdev.InputDevice(p).capabilities()), None)
    if path is None:
        raise RuntimeError("no gamepad found under /dev/input (is it connected? are you in group input?)")
    dev = evdev.InputDevice(path)
    info = {code: dev.absinfo(code) for code in (ecodes.ABS_X, ecodes.ABS_Y, ecodes.ABS_RX)}
    axes = {code: 0.0 for code in info}
    buttons = set()
    estop = reset = False
    period = 1.0 / rate_hz
    nxt = time.monotonic()
    echo(f"gamepad {dev.name} at {path}: hold A to move, B stand, X e-stop, START reset")
    while True:
        while True:
            event = dev.read_one()
            if event is None:
                break
            if event.type == ecodes.EV_ABS and event.code in info:
                a = info[event.code]
                axes[event.code] = normalise(event.value, a.min, a.max)
            elif event.type == ecodes.EV_KEY:
                (buttons.add if event.value else buttons.discard)(event.code)
                if event.value and event.code == ecodes.BTN_NORTH:
                    estop = True
                if event.value and event.code == ecodes.BTN_START:
                    estop, reset = False, True
        vx, vy, wz = command_from_axes(axes[ecodes.ABS_X], axes[ecodes.ABS_Y], axes[ecodes.ABS_RX],
                                       ecodes.BTN_SOUTH in buttons)
        mode = "stand" if ecodes.BTN_EAST in buttons else "walk"
        sender.send(vx=vx, vy=vy, wz=wz, mode=mode, estop=estop, reset=reset)
        for note in sender.notes:  # a console e-stop sent over UDP instead
            echo(note)
        sender.notes.clear()
        reset = False
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
