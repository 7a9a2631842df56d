"""Field checks of the reconstruction's options classes (called from their ``__post_init__``).

Each raises :class:`~cast_sim.errors.InputError` with a message that names the field as
``Class.field``, says what was expected (the valid range or the valid values) and what
was given, so an options object never exists with a value the stage cannot use.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any

from cast_sim.errors import InputError


def _interval(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if hi is None:
        return f"> {lo}" if lo_open else f">= {lo}"
    if lo is None:
        return f"< {hi}" if hi_open else f"<= {hi}"
    return f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def _fail(owner: str, name: str, expected: str, value: Any) -> None:
    raise InputError(None, f"{owner}.{name} must be {expected}, got {value!r}")


def number(owner: str, name: str, value: Any, lo: float | None = None, hi: float | None = None, *,
           lo_open: bool = False, hi_open: bool = False) -> None:
    """``value`` is a finite real number within the bounds (``None`` = unbounded on that side)."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if not ok:
        where = "" if lo is None and hi is None else " " + _interval(lo, hi, lo_open, hi_open)
        _fail(owner, name, f"a finite number{where}", value)


def integer(owner: str, name: str, value: Any, lo: int | None = None, hi: int | None = None) -> None:
    """``value`` is an integer (not a bool) within the bounds, both included."""
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ok and lo is not None:
        ok = value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        where = "" if lo is None and hi is None else " " + _interval(lo, hi, False, False)
        _fail(owner, name, f"an integer{where}", value)


def choices(owner: str, name: str, values: Iterable[Any], valid: Iterable[Any]) -> None:
    """Every item of ``values`` is one of ``valid``."""
    allowed = list(valid)
    bad = [v for v in values if v not in allowed]
    if bad:
        _fail(owner, name, f"made of {', '.join(map(repr, allowed))} (unknown: {bad})", tuple(values))


def text(owner: str, name: str, value: Any) -> None:
    """``value`` is a non-empty string."""
    if not isinstance(value, str) or not value:
        _fail(owner, name, "a non-empty string", value)


def instance(owner: str, name: str, value: Any, cls: type) -> None:
    """``value`` is a ``cls``."""
    if not isinstance(value, cls):
        _fail(owner, name, f"a {cls.__name__}", value)
