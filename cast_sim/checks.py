"""The one way an options class rejects a field: :class:`OptionError` and the field checks.

Every options dataclass calls these from ``__post_init__``, so an options object never
exists with a value its stage cannot use. The error names the field as ``Class.field``,
says what was expected (the valid range or the valid values) and what was given, and keeps
each of them as an attribute: the CLI says the same with the flag the user typed
(``--friction -1.0: expected a finite number >= 0``) instead of the field.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Iterable
from typing import Any

from cast_sim.errors import InputError


class OptionError(InputError):
    """An option field holds a value outside its valid range or set.

    Attributes:
        owner: The options class (``"CorrectOptions"``).
        field: The field (``"iterations"``, or ``"object_sizes['mug']"`` for an item).
        value: The rejected value.
        expected: What is valid, phrased to follow "must be" (``"an integer >= 1"``).
    """

    def __init__(self, owner: str, field: str, value: Any, expected: str) -> None:
        self.owner = owner
        self.field = field
        self.value = value
        self.expected = expected
        super().__init__(None, f"{owner}.{field} must be {expected}, got {value!r}")


def _interval(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f" > {lo}" if lo_open else f" >= {lo}"
    if lo is None:
        return f" < {hi}" if hi_open else f" <= {hi}"
    return f" in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def number(owner: str, name: str, value: Any, lo: float | None = None, hi: float | None = None, *,
           lo_open: bool = False, hi_open: bool = False, note: str = "") -> None:
    """``value`` is a finite real number within the bounds (``None`` = unbounded on that
    side; inclusive unless ``*_open``). ``note`` says what a special value means."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if not ok:
        expected = f"a finite number{_interval(lo, hi, lo_open, hi_open)}"
        raise OptionError(owner, name, value, f"{expected} ({note})" if note else expected)


def integer(owner: str, name: str, value: Any, lo: int | None = None, hi: int | None = None, *,
            note: str = "") -> None:
    """``value`` is an integer (not a bool) within the bounds, both included."""
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ok and lo is not None:
        ok = value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        expected = f"an integer{_interval(lo, hi, False, False)}"
        raise OptionError(owner, name, value, f"{expected} ({note})" if note else expected)


def choice(owner: str, name: str, value: Any, valid: Iterable[Any]) -> None:
    """``value`` is one of ``valid``."""
    allowed = list(valid)
    if value not in allowed:
        raise OptionError(owner, name, value, f"one of {', '.join(map(str, allowed))}")


def choices(owner: str, name: str, values: Iterable[Any], valid: Iterable[Any]) -> None:
    """Every item of ``values`` is one of ``valid``."""
    allowed = list(valid)
    given = tuple(values)
    bad = [v for v in given if v not in allowed]
    if bad:
        raise OptionError(owner, name, given,
                          f"made of {', '.join(map(repr, allowed))} (unknown: {bad})")


def boolean(owner: str, name: str, value: Any) -> None:
    """``value`` is ``True`` or ``False`` (not 0, 1 or another truthy value)."""
    if not isinstance(value, bool):
        raise OptionError(owner, name, value, "True or False")


def text(owner: str, name: str, value: Any, what: str = "a non-empty string", *,
         blank: bool = True, path: bool = False) -> None:
    """``value`` is a non-empty string; with ``blank=False`` not only white space either,
    with ``path=True`` an ``os.PathLike`` is taken as its string (a weights folder)."""
    if path and isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str) or not (value if blank else value.strip()):
        raise OptionError(owner, name, value, what)


def instance(owner: str, name: str, value: Any, cls: type | tuple[type, ...], what: str = "") -> None:
    """``value`` is a ``cls`` (``what`` names it when the class name would not)."""
    if not isinstance(value, cls):
        names = " or ".join(c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
        raise OptionError(owner, name, value, what or f"a {names}")
