"""CorrectOptions and RelationOptions refuse invalid values, naming the field and its range."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from cast_sim.correct.options import CorrectOptions, RelationOptions
from cast_sim.errors import InputError

CORRECT_BAD = [
    ("iterations", 0, ">= 1"), ("iterations", 1.5, ">= 1"), ("iterations", True, ">= 1"),
    ("patience", 0, ">= 1"),
    ("samples_per_object", 0, ">= 1"),
    ("seed", -1, "[0, "), ("seed", 2**64, "[0, "),
    ("lr", 0.0, "> 0"), ("lr", math.inf, "> 0"),
    ("lr_final", 0.0, "(0, 1]"), ("lr_final", 1.5, "(0, 1]"),
    ("contact_weight", -1.0, ">= 0"), ("support_weight", math.nan, ">= 0"),
    ("flat_weight", -0.1, ">= 0"), ("prior_weight", math.inf, ">= 0"), ("stability_weight", -1, ">= 0"),
    ("flat_sigma", -1e-3, ">= 0"), ("contact_band", math.nan, ">= 0"), ("conform_max", -1e-4, ">= 0"),
    ("tol", -1e-6, ">= 0"),
    ("flush_max_tilt_deg", 181.0, "[0, 180]"), ("flush_min_tilt_deg", -0.5, "[0, 180]"),
    ("flush_min_tip_deg", 95.0, "[0, 90]"),
    ("snap", 1, "True or False"), ("separate", "yes", "True or False"),
    ("relations_file", 3, "a path or None"),
    ("relation_options", {}, "a RelationOptions"),
]

RELATION_BAD = [
    ("contact_tol", -0.01, ">= 0"), ("touch_tol", math.nan, ">= 0"), ("max_support_gap", math.inf, ">= 0"),
    ("stack_angle_deg", 91.0, "[0, 90]"), ("stack_angle_deg", -1.0, "[0, 90]"),
    ("lean_tilt_deg", 200.0, "[0, 180]"),
    ("contained_fraction", 0.0, "(0, 1]"), ("contained_fraction", 1.2, "(0, 1]"),
]


@pytest.mark.parametrize(("name", "value", "expected"), CORRECT_BAD)
def test_correct_options_refuse_an_invalid_value(name: str, value: object, expected: str) -> None:
    with pytest.raises(InputError) as err:
        CorrectOptions(**{name: value})
    message = str(err.value)
    assert f"CorrectOptions.{name}" in message and expected in message and repr(value) in message


@pytest.mark.parametrize(("name", "value", "expected"), RELATION_BAD)
def test_relation_options_refuse_an_invalid_value(name: str, value: object, expected: str) -> None:
    with pytest.raises(InputError) as err:
        RelationOptions(**{name: value})
    message = str(err.value)
    assert f"RelationOptions.{name}" in message and expected in message and repr(value) in message


def test_the_defaults_and_the_edges_of_the_ranges_are_valid() -> None:
    CorrectOptions()
    RelationOptions()
    CorrectOptions(iterations=1, patience=1, lr_final=1.0, conform_max=0.0, tol=0.0, flat_weight=0,
                   flush_max_tilt_deg=180.0, flush_min_tip_deg=90.0, relations_file=Path("r.json"),
                   snap=False, separate=False)
    CorrectOptions(relations_file="r.json")
    RelationOptions(contained_fraction=1.0, stack_angle_deg=90.0, contact_tol=0.0)


def test_iterations_zero_is_refused_before_it_can_write_infinity() -> None:
    """A level's loss starts infinite and is lowered only by a step: one step at least."""
    with pytest.raises(InputError, match=r"CorrectOptions\.iterations must be an integer >= 1, got 0"):
        CorrectOptions(iterations=0)
