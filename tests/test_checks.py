"""The option-field checks every options class uses, and the CLI's wording of them."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_sim import checks
from cast_sim.checks import OptionError
from cast_sim.errors import InputError


@pytest.mark.parametrize(
    ("value", "kw", "ok"),
    [
        (0.5, {"lo": 0.0, "hi": 1.0}, True),
        (0.0, {"lo": 0.0, "lo_open": True}, False),
        (0.0, {"lo": 0.0}, True),
        (1.0, {"hi": 1.0, "hi_open": True}, False),
        (math.nan, {}, False),
        (math.inf, {"lo": 0.0}, False),
        (True, {}, False),
        ("1", {}, False),
        (None, {}, False),
    ],
)
def test_number(value, kw, ok) -> None:
    if ok:
        checks.number("Opts", "value", value, **kw)
    else:
        with pytest.raises(OptionError) as e:
            checks.number("Opts", "value", value, **kw)
        assert (e.value.owner, e.value.field, e.value.value) == ("Opts", "value", value) or math.isnan(value)
        assert str(e.value).startswith("Opts.value must be a finite number")
        assert isinstance(e.value, InputError)


def test_integer_choice_text_instance() -> None:
    checks.integer("Opts", "n", 3, 1)
    for bad in (3.0, True, 0):
        with pytest.raises(OptionError, match=r"Opts.n must be an integer >= 1"):
            checks.integer("Opts", "n", bad, 1)
    with pytest.raises(OptionError, match=r"an integer >= 0 \(0 = all cores\), got -1"):
        checks.integer("Opts", "jobs", -1, 0, note="0 = all cores")
    with pytest.raises(OptionError, match="must be one of a, b, got 'c'"):
        checks.choice("Opts", "mode", "c", ("a", "b"))
    with pytest.raises(OptionError, match="unknown: \\['z'\\]"):
        checks.choices("Opts", "priors", ("a", "z"), ("a", "b"))
    with pytest.raises(OptionError, match="a non-empty string"):
        checks.text("Opts", "name", "")
    with pytest.raises(OptionError, match="must be a Path or str"):
        checks.instance("Opts", "path", 3, (type(None).__class__, str), what="a Path or str")


def test_boolean_takes_only_true_or_false() -> None:
    checks.boolean("Opts", "flag", True)
    checks.boolean("Opts", "flag", False)
    for bad in (0, 1, "yes", None, 1.0):
        with pytest.raises(OptionError, match=r"Opts\.flag must be True or False, got "):
            checks.boolean("Opts", "flag", bad)


def test_text_blank_and_paths() -> None:
    from pathlib import Path

    checks.text("Opts", "name", " ")  # white space is text unless blank=False
    with pytest.raises(OptionError, match=r"Opts\.name must be a weights folder, got ' '"):
        checks.text("Opts", "name", " ", "a weights folder", blank=False)
    checks.text("Opts", "name", Path("weights"), path=True)
    with pytest.raises(OptionError, match="a non-empty string"):
        checks.text("Opts", "name", Path("weights"))


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10), st.floats(-10, 10))
def test_a_value_passes_exactly_when_finite_and_in_range(x, a, b) -> None:
    lo, hi = min(a, b), max(a, b)
    inside = math.isfinite(x) and lo <= x <= hi
    try:
        checks.number("Opts", "value", x, lo, hi)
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
    assert _option_message(e, {}) == "CorrectOptions.iterations must be an integer >= 1, got 0"
