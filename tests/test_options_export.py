"""Export, validation and batch options: every checked field rejects a bad value by name."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from cast_sim.batch import BatchOptions
from cast_sim.errors import InputError, ValidationError
from cast_sim.export import CoacdOptions, ExportOptions
from cast_sim.validate import ValidateOptions


def test_defaults_are_valid() -> None:
    CoacdOptions()
    ExportOptions()
    ValidateOptions()
    BatchOptions()


@pytest.mark.parametrize(("field", "value"), [
    ("threshold", 0.0), ("threshold", 1.5), ("threshold", math.nan), ("threshold", "0.1"),
    ("max_hulls", 0), ("max_hulls", 2.5), ("refine_tolerance", -1e-3),
    ("refine_tolerance", math.inf), ("max_hull_vertices", 3), ("preprocess_mode", "maybe"),
    ("preprocess_resolution", 0), ("resolution", 0), ("resolution", 10.5), ("mcts_nodes", 0),
    ("mcts_iterations", -1), ("mcts_max_depth", 0), ("decimate_faces", 50),
    ("decimate_faces", -1), ("coacd_merge", 1), ("seed", 0.5), ("seed", True), ("timeout_s", 0.0),
    ("timeout_s", math.nan), ("convex_volume_ratio", 1.5), ("convex_volume_ratio", -0.1),
])
def test_coacd_options_reject(field: str, value: object) -> None:
    with pytest.raises(InputError, match=rf"CoacdOptions\.{field} "):
        CoacdOptions(**{field: value})


@pytest.mark.parametrize(("field", "value"), [
    ("coacd", {"threshold": 0.1}), ("jobs", -1), ("jobs", 1.5), ("density", 0.0),
    ("density", math.inf), ("friction", -0.1), ("friction", math.nan), ("cache", "yes"),
    ("preview", 0), ("texture_size", -1), ("texture_size", 64.0), ("floor_size", 0.0),
    ("floor_size", math.nan), ("visual_tolerance", -1e-3), ("visual_tolerance", math.inf),
])
def test_export_options_reject(field: str, value: object) -> None:
    with pytest.raises(InputError, match=rf"ExportOptions\.{field} "):
        ExportOptions(**{field: value})


@pytest.mark.parametrize(("field", "value"), [
    ("seconds", 0.0), ("seconds", math.nan), ("translation_tol", -1.0), ("rotation_tol_deg", 0.0),
    ("rest_speed", math.inf), ("log_every", 0.0), ("pybullet_margin", -1e-3),
    ("pybullet_margin", math.nan), ("preview", "no"), ("rerun_collision", 1),
])
def test_validate_options_reject(field: str, value: object) -> None:
    with pytest.raises(InputError, match=rf"ValidateOptions\.{field} "):
        ValidateOptions(**{field: value})


def test_validate_options_reject_engines_and_recording() -> None:
    with pytest.raises(ValidationError, match=r"ValidateOptions\.engines .*mujoco, pybullet"):
        ValidateOptions(engines=("gazebo",))
    with pytest.raises(ValidationError, match=r"ValidateOptions\.engines"):
        ValidateOptions(engines=())
    with pytest.raises(InputError, match=r"\.rrd"):
        ValidateOptions(rerun=Path("settle.txt"))


@pytest.mark.parametrize(("field", "value"), [
    ("jobs", -1), ("cpus_per_task", 0), ("max_retries", -1), ("ray", ""), ("ray", 3),
    ("force", "yes"), ("correct", 1), ("validate", None), ("overwrite", "no"),
    ("depth_scale", 0.0), ("depth_scale", math.nan), ("fov", 0.0), ("fov", 180.0),
    ("fov", math.inf), ("formats", ()), ("formats", "mjcf"), ("max_pixels", 0),
    ("max_pixels", 1.5),
])
def test_batch_options_reject(field: str, value: object) -> None:
    with pytest.raises(InputError, match=rf"BatchOptions\.{field} "):
        BatchOptions(**{field: value})
