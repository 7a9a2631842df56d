"""The one way an options class rejects a field: :class:`OptionError` and its checks.

Every options dataclass calls these from ``__post_init__``. The error names the class and
the field, what was given and what is valid, and keeps them as attributes, so the CLI can
say the same with the flag the user typed (``--friction -1: expected a finite number >= 0``)
instead of the field (``ExportOptions.friction``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from cast_sim.errors import InputError


class OptionError(InputError):
    """An option field holds a value outside its valid range or set.

    Attributes:
        owner: The options class (``"CorrectOptions"``).
        field: The field (``"iterations"``).
        value: The rejected value.
        expected: What is valid, phrased to follow "expected" (``"an integer >= 1"``).
    """

    def __init__(self, owner: str, field: str, value: Any, expected: str) -> None:
        self.owner = owner
        self.field = field
        self.value = value
        self.expected = expected
        super().__init__(None, f"{owner}.{field} = {value!r}: expected {expected}")


def _owner(options: object) -> str:
    return type(options).__name__


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _bounds_text(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f"{'<' if high_open else '<='} {high:g}"
    return ""


def check_number(
    options: object,
    field: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
    optional: bool = False,
    note: str = "",
) -> None:
    """Reject ``options.field`` unless it is a finite number (an int if ``integer``) within
    the bounds (``low``/``high`` inclusive unless ``*_open``); None passes when ``optional``.
    ``note`` says what a special value means (``"0 = all cores"``)."""
    value = getattr(options, field)
    if value is None and optional:
        return
    kind = "an integer" if integer else "a finite number"
    expected = " ".join(x for x in (kind, _bounds_text(low, high, low_open, high_open)) if x)
    if note:
        expected += f" ({note})"
    if optional:
        expected += " or None"
    ok = isinstance(value, int) and not isinstance(value, bool) if integer else _is_real(value)
    if ok and not integer:
        ok = math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        raise OptionError(_owner(options), field, value, expected)


def check_choice(options: object, field: str, choices: Iterable[Any], *, optional: bool = False) -> None:
    """Reject ``options.field`` unless it is one of ``choices`` (or None when ``optional``)."""
    value = getattr(options, field)
    valid = tuple(choices)
    if value is None and optional:
        return
    if value not in valid:
        listed = ", ".join(str(c) for c in valid)
        raise OptionError(_owner(options), field, value,
                          f"one of {listed}" + (" or None" if optional else ""))


def check_type(options: object, field: str, kind: type | tuple[type, ...], what: str, *,
               optional: bool = False) -> None:
    """Reject ``options.field`` unless it is an instance of ``kind`` (``what`` names it)."""
    value = getattr(options, field)
    if value is None and optional:
        return
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise OptionError(_owner(options), field, value, what + (" or None" if optional else ""))
    if not isinstance(value, kind):
        raise OptionError(_owner(options), field, value, what + (" or None" if optional else ""))
