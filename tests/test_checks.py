"""The option-field checks every options class uses, and the CLI's wording of them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_sim.checks import OptionError, check_choice, check_number, check_type
from cast_sim.errors import InputError


@dataclass(frozen=True)
class _Opts:
    value: object = 1.0


@pytest.mark.parametrize(
    ("value", "kw", "ok"),
    [
        (0.5, {"low": 0.0, "high": 1.0}, True),
        (0.0, {"low": 0.0, "low_open": True}, False),
        (0.0, {"low": 0.0}, True),
        (1.0, {"high": 1.0, "high_open": True}, False),
        (math.nan, {}, False),
        (math.inf, {"low": 0.0}, False),
        (True, {}, False),
        ("1", {}, False),
        (3, {"integer": True, "low": 1}, True),
        (3.0, {"integer": True}, False),
        (None, {"optional": True}, True),
        (None, {}, False),
    ],
)
def test_check_number(value, kw, ok) -> None:
    if ok:
        check_number(_Opts(value), "value", **kw)
    else:
        with pytest.raises(OptionError) as e:
            check_number(_Opts(value), "value", **kw)
        assert e.value.owner == "_Opts" and e.value.field == "value"
        assert str(e.value).startswith("_Opts.value = ")
        assert isinstance(e.value, InputError)


def test_messages_say_the_valid_range() -> None:
    with pytest.raises(OptionError, match=r"expected a finite number in \(0, 1\]"):
        check_number(_Opts(2.0), "value", low=0.0, high=1.0, low_open=True)
    with pytest.raises(OptionError, match=r"expected an integer >= 1 \(0 = off\)"):
        check_number(_Opts(-1), "value", low=1, integer=True, note="0 = off")
    with pytest.raises(OptionError, match="expected one of a, b"):
        check_choice(_Opts("c"), "value", ("a", "b"))
    with pytest.raises(OptionError, match="expected a path or None"):
        check_type(_Opts(3), "value", str, "a path", optional=True)
    check_type(_Opts(None), "value", str, "a path", optional=True)
    with pytest.raises(OptionError):
        check_type(_Opts(True), "value", int, "an integer")


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10), st.floats(-10, 10))
def test_a_value_passes_exactly_when_finite_and_in_range(x, a, b) -> None:
    low, high = min(a, b), max(a, b)
    inside = math.isfinite(x) and low <= x <= high
    try:
        check_number(_Opts(x), "value", low=low, high=high)
    except OptionError:
        assert not inside
    else:
        assert inside


def test_the_cli_says_the_flag_not_the_field() -> None:
    from cast_sim.cli import _option_message

    e = OptionError("ExportOptions", "friction", -1.0, "a finite number >= 0")
    assert _option_message(e, {"friction": -1.0}) == "--friction -1.0: expected a finite number >= 0"
    e = OptionError("CoacdOptions", "threshold", 2.0, "a finite number in (0, 1]")
    assert _option_message(e, {}) == "--coacd-threshold 2.0: expected a finite number in (0, 1]"
    e = OptionError("CorrectOptions", "iterations", 0, "an integer >= 1")
    assert _option_message(e, {}) == "CorrectOptions.iterations = 0: expected an integer >= 1"
