"""The one value check the render room's parameter dataclasses share."""

from __future__ import annotations

import math
import numbers


def check_range(name: str, value, lo: float, hi: float = math.inf, lo_open: bool = False,
                hi_open: bool = False) -> None:
    """Raise ``ValueError("<name>: expected ..., got <value>")`` unless ``value`` is a finite real number in the
    interval from ``lo`` to ``hi`` (bounds included unless ``lo_open`` / ``hi_open``); booleans are refused."""
    bad = (not isinstance(value, numbers.Real) or isinstance(value, bool) or not math.isfinite(value)
           or value < lo or value > hi or (lo_open and value == lo) or (hi_open and value == hi))
    if bad:
        if math.isinf(hi):
            expected = f"a finite number {'>' if lo_open else '>='} {lo:g}"
        else:
            expected = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise ValueError(f"{name}: expected {expected}, got {value!r}")
