"""The learned backends' options: a light module, and every checked field rejects a bad value."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from cast_sim.backends.options import (
    MAX_CAMERA_HEIGHT_M,
    MAX_SAMPLES,
    MAX_TIMEOUT_S,
    MIN_CAMERA_HEIGHT_M,
    AlignOptions,
    DepthOptions,
    GeneratorOptions,
    SegmentModelOptions,
    VlmOptions,
)
from cast_sim.checks import OptionError

HEAVY = ("torch", "open3d", "transformers", "moge", "coacd", "tsr", "trellis", "sf3d")


def test_options_module_imports_no_heavy_library() -> None:
    code = (
        "import sys, cast_sim.backends.options\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_options_are_importable_from_the_backend_modules() -> None:
    from cast_sim.backends import align, depth, generators, segment, vlm

    assert align.AlignOptions is AlignOptions
    assert depth.DepthOptions is DepthOptions
    assert generators.GeneratorOptions is GeneratorOptions
    assert segment.SegmentModelOptions is SegmentModelOptions
    assert vlm.VlmOptions is VlmOptions


def test_defaults_are_valid() -> None:
    AlignOptions()
    DepthOptions()
    GeneratorOptions(name="triposr")
    SegmentModelOptions(detector="org/detector", segmenter="org/sam")
    VlmOptions(url="http://127.0.0.1:8000/v1", model="m")


def _refused(build, owner: str, field: str, expected: str) -> None:
    """``build()`` raises the OptionError of ``owner.field``, saying ``expected``."""
    with pytest.raises(OptionError) as err:
        build()
    message = str(err.value)
    assert (err.value.owner, err.value.field) == (owner, field), message
    assert message.startswith(f"{owner}.{field} must be ") and expected in message, message


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("yaw_hypotheses", 0, "an integer >= 1"), ("yaw_hypotheses", 1.5, "an integer >= 1"),
    ("icp_iterations", -1, "an integer >= 0"), ("refine_best", 0, "an integer >= 1"),
    ("refine_iterations", -1, "an integer >= 0"), ("trim_fraction", 0.0, "in (0, 1]"),
    ("trim_fraction", 1.5, "in (0, 1]"), ("trim_fraction", math.nan, "in (0, 1]"),
    ("tolerance", -1e-9, ">= 0"), ("tolerance", math.inf, ">= 0"),
    ("plane_iterations", -1, "an integer >= 0"), ("yaw_refine_deg", -1.0, "in [0, 180]"),
    ("yaw_refine_deg", 181.0, "in [0, 180]"), ("silhouette_weight", -0.5, ">= 0"),
    ("upright", "yes", "True or False"),
])
def test_align_options_reject(field: str, value: object, expected: str) -> None:
    _refused(lambda: AlignOptions(**{field: value}), "AlignOptions", field, expected)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("backend", "onnx", "one of auto, transformers, moge"),
    ("output", "weird", "one of auto, metric, disparity, depth"),
    ("camera_height", 0.0, "in [0.05, 20.0]"), ("camera_height", -1.0, "in [0.05, 20.0]"),
    ("camera_height", math.nan, "in [0.05, 20.0]"), ("camera_height", 0.04, "in [0.05, 20.0]"),
    ("camera_height", 21.0, "in [0.05, 20.0]"), ("object_size", 0.0, "> 0"),
    ("object_mask_id", -1, "an integer >= 0"), ("object_mask_id", 1.5, "an integer >= 0"),
    ("assumed_camera_height", 0.0, "> 0"), ("device", "", "a torch device name"),
    ("max_relative_range", 0.0, "> 0"), ("max_relative_range", math.inf, "> 0"),
])
def test_depth_options_reject(field: str, value: object, expected: str) -> None:
    _refused(lambda: DepthOptions(**{field: value}), "DepthOptions", field, expected)


def test_camera_heights_at_the_ends_of_the_range_are_valid() -> None:
    DepthOptions(camera_height=MIN_CAMERA_HEIGHT_M)
    DepthOptions(camera_height=MAX_CAMERA_HEIGHT_M)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("name", "", "a generator's registry name"), ("weights", " ", "a weights folder"),
    ("device", "", "a torch device name"), ("seed", 1.5, "an integer"), ("margin", -0.1, ">= 0"),
    ("margin", math.nan, ">= 0"), ("align", {"yaw_hypotheses": 3}, "an AlignOptions"),
])
def test_generator_options_reject(field: str, value: object, expected: str) -> None:
    kwargs = {"name": "triposr", field: value}
    _refused(lambda: GeneratorOptions(**kwargs), "GeneratorOptions", field, expected)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("detector", "", "detector weights"), ("segmenter", "", "SAM weights"),
    ("prompt", "mug", "a tuple of object names"), ("box_threshold", math.inf, "in [0, 1]"),
    ("box_threshold", -0.1, "in [0, 1]"), ("box_threshold", 1.1, "in [0, 1]"),
    ("text_threshold", math.nan, ">= 0"), ("merge_iou", -0.5, ">= 0"),
    ("box_margin", math.inf, "a finite number"), ("min_area_px", -1, "an integer >= 0"),
    ("max_objects", 0, "an integer >= 1"), ("device", "", "a torch device name"),
])
def test_segment_model_options_reject(field: str, value: object, expected: str) -> None:
    kwargs = {"detector": "org/detector", "segmenter": "org/sam", field: value}
    _refused(lambda: SegmentModelOptions(**kwargs), "SegmentModelOptions", field, expected)


def test_box_thresholds_at_the_ends_of_the_range_are_valid() -> None:
    """0 admits every box the detector scores, 1 none (a box passes with a score above it)."""
    for threshold in (0.0, 1.0):
        SegmentModelOptions(detector="org/detector", segmenter="org/sam", box_threshold=threshold)


@pytest.mark.parametrize(("field", "value", "expected", "flag"), [
    ("url", "ftp://x", "an http:// or https:// URL", "--vlm-url"),
    ("model", "", "the name of a model", "--vlm-model"),
    ("samples", 0, f"an integer in [1, {MAX_SAMPLES}]", "--vlm-samples"),
    ("timeout_s", 0.0, f"in (0, {MAX_TIMEOUT_S}]", "--vlm-timeout"),
    ("seed", 1.5, "an integer", "--seed"),
    ("api_key_env", "", "the name of an environment variable", None),
    ("temperature", -1.0, ">= 0", None), ("max_tokens", 0, "an integer >= 1", None),
])
def test_vlm_options_reject(field: str, value: object, expected: str, flag: str | None) -> None:
    from cast_sim.cli import _option_message

    kwargs = {"url": "http://127.0.0.1:8000/v1", "model": "m", field: value}
    _refused(lambda: VlmOptions(**kwargs), "VlmOptions", field, expected)
    if flag is not None:  # the CLI says it with the flag that sets the field
        with pytest.raises(OptionError) as err:
            VlmOptions(**kwargs)
        said = _option_message(err.value, {field: value})
        assert said.startswith(f"{flag} {value}: expected ") and expected in said, said
