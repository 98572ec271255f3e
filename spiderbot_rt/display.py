"""Values as a person reads them: a missing or non-finite number is ``-`` (never Python's ``None`` or
``nan``); ``--json`` output keeps them ``null`` (see ``logs.encoding``). Importable from every layer."""

from __future__ import annotations

import math

MISSING = "-"


def num(value, spec: str = "", missing: str = MISSING, unit: str = "") -> str:
    """``format(value, spec)`` (plus `` unit``), or ``missing`` for None, NaN and infinities; the result
    keeps the width a numeric ``spec`` asks for, so table columns stay aligned."""
    try:
        ok = value is not None and math.isfinite(float(value))
    except (TypeError, ValueError):
        ok = False
    if ok:
        return format(value, spec) + (f" {unit}" if unit else "")
    width = "".join(c for c in spec.split(".")[0] if c.isdigit())
    text = missing + (f" {unit}" if unit else "")
    return text.rjust(int(width)) if width and "<" not in spec else text


def text(value, missing: str = MISSING) -> str:
    """``str(value)``, or ``missing`` for None (and an empty string)."""
    return missing if value is None or value == "" else str(value)
