"""The reconstruction's options classes reject every invalid field, naming it."""

from __future__ import annotations

import math

import pytest

from cast_sim.errors import InputError
from cast_sim.reconstruct import ReconstructOptions
from cast_sim.reconstruct.options import PRIORS, CompletionOptions
from cast_sim.reconstruct.photo_only import PhotoOnlyOptions
from cast_sim.reconstruct.plane import PlaneOptions
from cast_sim.reconstruct.segment import SegmentOptions

CLASSES = (ReconstructOptions, PhotoOnlyOptions, PlaneOptions, SegmentOptions, CompletionOptions)

# (class, field, an invalid value, the text the message names it by)
INVALID = [
    (ReconstructOptions, "plane", SegmentOptions(), "ReconstructOptions.plane"),
    (ReconstructOptions, "segment", PlaneOptions(), "ReconstructOptions.segment"),
    (ReconstructOptions, "completion", None, "ReconstructOptions.completion"),
    (ReconstructOptions, "min_object_points", -1, "ReconstructOptions.min_object_points"),
    (ReconstructOptions, "min_thickness", math.nan, "ReconstructOptions.min_thickness"),
    (ReconstructOptions, "depth_model", "", "ReconstructOptions.depth_model"),
    (PhotoOnlyOptions, "camera_height", 0.0, "PhotoOnlyOptions.camera_height"),
    (PhotoOnlyOptions, "object_sizes", {"mug": -0.1}, "PhotoOnlyOptions.object_sizes['mug']"),
    (PhotoOnlyOptions, "fov_deg", 180.0, "PhotoOnlyOptions.fov_deg"),
    (PhotoOnlyOptions, "min_pixels", 0, "PhotoOnlyOptions.min_pixels"),
    (PhotoOnlyOptions, "seed", -1, "PhotoOnlyOptions.seed"),
    (PhotoOnlyOptions, "default_pitch_deg", 91.0, "PhotoOnlyOptions.default_pitch_deg"),
    (PhotoOnlyOptions, "max_roll_disagreement_deg", -1.0, "PhotoOnlyOptions.max_roll_disagreement_deg"),
    (PhotoOnlyOptions, "min_height", -0.001, "PhotoOnlyOptions.min_height"),
    (PhotoOnlyOptions, "min_height_ratio", math.inf, "PhotoOnlyOptions.min_height_ratio"),
    (PlaneOptions, "distance_threshold", 0.0, "PlaneOptions.distance_threshold"),
    (PlaneOptions, "iterations", 0, "PlaneOptions.iterations"),
    (PlaneOptions, "min_inlier_fraction", 1.5, "PlaneOptions.min_inlier_fraction"),
    (PlaneOptions, "seed", 0.5, "PlaneOptions.seed"),
    (PlaneOptions, "max_points", 9, "PlaneOptions.max_points"),
    (PlaneOptions, "max_planes", 0, "PlaneOptions.max_planes"),
    (PlaneOptions, "max_threshold_factor", 0.5, "PlaneOptions.max_threshold_factor"),
    (PlaneOptions, "parallel_deg", 120.0, "PlaneOptions.parallel_deg"),
    (SegmentOptions, "plane_clearance", -0.001, "SegmentOptions.plane_clearance"),
    (SegmentOptions, "cluster_eps", 0.0, "SegmentOptions.cluster_eps"),
    (SegmentOptions, "min_points", 0, "SegmentOptions.min_points"),
    (SegmentOptions, "min_pixels", 0, "SegmentOptions.min_pixels"),
    (SegmentOptions, "min_extent", math.nan, "SegmentOptions.min_extent"),
    (SegmentOptions, "max_extent", 0.0, "SegmentOptions.max_extent"),
    (SegmentOptions, "shade_chroma", -1.0, "SegmentOptions.shade_chroma"),
    (SegmentOptions, "crease_angle_deg", 200.0, "SegmentOptions.crease_angle_deg"),
    (SegmentOptions, "min_discontinuous_boundary", 1.1, "SegmentOptions.min_discontinuous_boundary"),
    (SegmentOptions, "seed", True, "SegmentOptions.seed"),
    (CompletionOptions, "voxel_size", -0.004, "CompletionOptions.voxel_size"),
    (CompletionOptions, "priors", ("box", "sphere"), "CompletionOptions.priors"),
    (CompletionOptions, "max_faces", 3, "CompletionOptions.max_faces"),
    (CompletionOptions, "seed", -2, "CompletionOptions.seed"),
    (CompletionOptions, "min_score", 1.01, "CompletionOptions.min_score"),
    (CompletionOptions, "max_contradiction", -0.1, "CompletionOptions.max_contradiction"),
]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_defaults_construct(cls: type) -> None:
    cls()


@pytest.mark.parametrize(("cls", "name", "value", "named"), INVALID,
                         ids=[f"{c.__name__}.{n}" for c, n, _, _ in INVALID])
def test_invalid_field_is_rejected_by_name(cls: type, name: str, value: object, named: str) -> None:
    with pytest.raises(InputError) as info:
        cls(**{name: value})
    message = str(info.value)
    assert named in message
    if not isinstance(value, (dict, tuple)):  # a container's message quotes the bad item
        assert repr(value) in message  # what was given


def test_unknown_prior_lists_the_valid_ones() -> None:
    with pytest.raises(InputError) as info:
        CompletionOptions(priors=("sphere",))
    assert all(p in str(info.value) for p in PRIORS)
    assert "sphere" in str(info.value)


def test_optional_fields_accept_none_and_valid_values() -> None:
    PhotoOnlyOptions(fov_deg=None, object_sizes={"1": 0.1}, camera_height=1.2, default_pitch_deg=90.0)
    SegmentOptions(cluster_eps=None)
    SegmentOptions(cluster_eps=0.01, seed=3)
    CompletionOptions(voxel_size=None, priors=())
    CompletionOptions(voxel_size=0.003, priors=("box",))
    PlaneOptions(max_points=10, min_inlier_fraction=1.0)
    ReconstructOptions(depth_model="some/model", min_object_points=0, min_thickness=0.0)


@pytest.mark.parametrize("height", [0.01, 0.049, 20.5, math.inf])
def test_camera_height_outside_the_plausible_range_is_rejected(height: float) -> None:
    """A camera lower than 5 cm or higher than 20 m above a tabletop is a typing mistake."""
    with pytest.raises(InputError, match=r"PhotoOnlyOptions\.camera_height must be a finite number "
                                         r"in \[0\.05, 20\.0\] \(metres\)"):
        PhotoOnlyOptions(camera_height=height)
    PhotoOnlyOptions(camera_height=0.05)
    PhotoOnlyOptions(camera_height=20.0)
