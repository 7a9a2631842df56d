"""Export, validation and batch options: every checked field rejects a bad value by name."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from cast_sim.batch import BatchOptions
from cast_sim.checks import OptionError
from cast_sim.errors import ValidationError
from cast_sim.export import CoacdOptions, ExportOptions
from cast_sim.validate import ValidateOptions


def test_defaults_are_valid() -> None:
    CoacdOptions()
    ExportOptions()
    ValidateOptions()
    BatchOptions()


def _refused(build, owner: str, field: str, expected: str) -> None:
    """``build()`` raises the OptionError of ``owner.field``, saying ``expected``."""
    with pytest.raises(OptionError) as err:
        build()
    message = str(err.value)
    assert (err.value.owner, err.value.field) == (owner, field), message
    assert message.startswith(f"{owner}.{field} must be ") and expected in message, message


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("threshold", 0.0, "in (0, 1]"), ("threshold", 1.5, "in (0, 1]"),
    ("threshold", math.nan, "in (0, 1]"), ("threshold", "0.1", "in (0, 1]"),
    ("max_hulls", 0, "an integer >= 1"), ("max_hulls", 2.5, "an integer >= 1"),
    ("refine_tolerance", -1e-3, ">= 0"), ("refine_tolerance", math.inf, ">= 0"),
    ("max_hull_vertices", 3, "an integer >= 4"), ("preprocess_mode", "maybe", "one of auto, on, off"),
    ("preprocess_resolution", 0, "an integer >= 1"), ("resolution", 0, "an integer >= 1"),
    ("resolution", 10.5, "an integer >= 1"), ("mcts_nodes", 0, "an integer >= 1"),
    ("mcts_iterations", -1, "an integer >= 1"), ("mcts_max_depth", 0, "an integer >= 1"),
    ("decimate_faces", 50, "0 (never) or an integer >= 100"),
    ("decimate_faces", -1, "0 (never) or an integer >= 100"),
    ("decimate_faces", 0.0, "0 (never) or an integer >= 100"),
    ("coacd_merge", 1, "True or False"), ("seed", 0.5, "an integer"), ("seed", True, "an integer"),
    ("timeout_s", 0.0, "> 0"), ("timeout_s", math.nan, "> 0"),
    ("convex_volume_ratio", 1.5, "in [0, 1]"), ("convex_volume_ratio", -0.1, "in [0, 1]"),
])
def test_coacd_options_reject(field: str, value: object, expected: str) -> None:
    _refused(lambda: CoacdOptions(**{field: value}), "CoacdOptions", field, expected)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("coacd", {"threshold": 0.1}, "a CoacdOptions"), ("jobs", -1, "an integer >= 0"),
    ("jobs", 1.5, "an integer >= 0"), ("density", 0.0, "> 0"), ("density", math.inf, "> 0"),
    ("friction", -0.1, ">= 0"), ("friction", math.nan, ">= 0"), ("cache", "yes", "True or False"),
    ("preview", 0, "True or False"), ("texture_size", -1, "an integer >= 0"),
    ("texture_size", 64.0, "an integer >= 0"), ("floor_size", 0.0, "> 0"),
    ("floor_size", math.nan, "> 0"), ("visual_tolerance", -1e-3, ">= 0"),
    ("visual_tolerance", math.inf, ">= 0"),
])
def test_export_options_reject(field: str, value: object, expected: str) -> None:
    _refused(lambda: ExportOptions(**{field: value}), "ExportOptions", field, expected)


def test_friction_zero_is_a_valid_frictionless_contact() -> None:
    assert ExportOptions(friction=0.0).friction == 0.0
    assert CoacdOptions(decimate_faces=0).decimate_faces == 0


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("seconds", 0.0, "> 0"), ("seconds", math.nan, "> 0"), ("translation_tol", -1.0, "> 0"),
    ("rotation_tol_deg", 0.0, "> 0"), ("rest_speed", math.inf, "> 0"), ("log_every", 0.0, "> 0"),
    ("pybullet_margin", -1e-3, ">= 0"), ("pybullet_margin", math.nan, ">= 0"),
    ("preview", "no", "True or False"), ("rerun_collision", 1, "True or False"),
    ("rerun", Path("settle.txt"), "a file named *.rrd"),
])
def test_validate_options_reject(field: str, value: object, expected: str) -> None:
    _refused(lambda: ValidateOptions(**{field: value}), "ValidateOptions", field, expected)


@pytest.mark.parametrize("engines", [("gazebo",), ("mujoco", "gazebo"), ()])
def test_validate_options_reject_unknown_engines(engines: tuple[str, ...]) -> None:
    """An engine validate() cannot run is a ValidationError, worded as every option field."""
    with pytest.raises(ValidationError) as err:
        ValidateOptions(engines=engines)
    assert str(err.value) == ("ValidateOptions.engines must be one or more of mujoco, pybullet, "
                              f"drake, got {engines!r}")


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("jobs", -1, "an integer >= 0"), ("cpus_per_task", 0, "an integer >= 1"),
    ("max_retries", -1, "an integer >= 0"), ("ray", "", "'local', 'auto' or a cluster address"),
    ("ray", 3, "'local', 'auto' or a cluster address"), ("force", "yes", "True or False"),
    ("correct", 1, "True or False"), ("validate", None, "True or False"),
    ("overwrite", "no", "True or False"), ("depth_scale", 0.0, "> 0"),
    ("depth_scale", math.nan, "> 0"), ("fov", 0.0, "in (1.0, 179.0)"),
    ("fov", 180.0, "in (1.0, 179.0)"), ("fov", math.inf, "in (1.0, 179.0)"),
    ("formats", (), "a non-empty tuple of format names"),
    ("formats", "mjcf", "a non-empty tuple of format names"),
    ("max_pixels", 0, "an integer >= 1"), ("max_pixels", 1.5, "an integer >= 1"),
])
def test_batch_options_reject(field: str, value: object, expected: str) -> None:
    _refused(lambda: BatchOptions(**{field: value}), "BatchOptions", field, expected)
