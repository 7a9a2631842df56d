"""The learned backends' options: a light module, and every checked field rejects a bad value."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from cast_sim.backends.options import (
    AlignOptions,
    DepthOptions,
    GeneratorOptions,
    SegmentModelOptions,
    VlmOptions,
)
from cast_sim.errors import InputError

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


@pytest.mark.parametrize(("field", "value"), [
    ("yaw_hypotheses", 0), ("yaw_hypotheses", 1.5), ("icp_iterations", -1),
    ("refine_best", 0), ("refine_iterations", -1), ("trim_fraction", 0.0),
    ("trim_fraction", 1.5), ("trim_fraction", math.nan), ("tolerance", -1e-9),
    ("tolerance", math.inf), ("plane_iterations", -1), ("yaw_refine_deg", -1.0),
    ("yaw_refine_deg", 181.0), ("silhouette_weight", -0.5), ("upright", "yes"),
])
def test_align_options_reject(field: str, value: object) -> None:
    with pytest.raises(InputError, match=rf"AlignOptions\.{field} "):
        AlignOptions(**{field: value})


@pytest.mark.parametrize(("field", "value"), [
    ("backend", "onnx"), ("output", "weird"), ("camera_height", 0.0), ("camera_height", -1.0),
    ("camera_height", math.nan), ("object_size", 0.0), ("object_mask_id", -1),
    ("object_mask_id", 1.5), ("assumed_camera_height", 0.0), ("device", ""),
    ("max_relative_range", 0.0), ("max_relative_range", math.inf),
])
def test_depth_options_reject(field: str, value: object) -> None:
    with pytest.raises(InputError, match=rf"DepthOptions\.{field} "):
        DepthOptions(**{field: value})


def test_depth_options_message_lists_the_choices() -> None:
    with pytest.raises(InputError, match="one of auto, metric, disparity, depth"):
        DepthOptions(output="weird")


@pytest.mark.parametrize(("field", "value"), [
    ("name", ""), ("weights", " "), ("device", ""), ("seed", 1.5), ("margin", -0.1),
    ("margin", math.nan), ("align", {"yaw_hypotheses": 3}),
])
def test_generator_options_reject(field: str, value: object) -> None:
    kwargs = {"name": "triposr", field: value}
    with pytest.raises(InputError, match=rf"GeneratorOptions\.{field} "):
        GeneratorOptions(**kwargs)


@pytest.mark.parametrize(("field", "value"), [
    ("detector", ""), ("segmenter", ""), ("prompt", "mug"), ("box_threshold", math.inf),
    ("box_threshold", -0.1), ("text_threshold", math.nan), ("merge_iou", -0.5),
    ("box_margin", math.inf), ("min_area_px", -1), ("max_objects", 0), ("device", ""),
])
def test_segment_model_options_reject(field: str, value: object) -> None:
    kwargs = {"detector": "org/detector", "segmenter": "org/sam", field: value}
    with pytest.raises(InputError, match=rf"SegmentModelOptions\.{field} "):
        SegmentModelOptions(**kwargs)


@pytest.mark.parametrize(("field", "value", "named"), [
    ("url", "ftp://x", "--vlm-url"), ("model", "", "--vlm-model"), ("samples", 0, "--vlm-samples"),
    ("timeout_s", 0.0, "--vlm-timeout"), ("seed", 1.5, "--seed"),
    ("api_key_env", "", "VlmOptions.api_key_env"), ("temperature", -1.0, "VlmOptions.temperature"),
    ("max_tokens", 0, "VlmOptions.max_tokens"),
])
def test_vlm_options_reject(field: str, value: object, named: str) -> None:
    kwargs = {"url": "http://127.0.0.1:8000/v1", "model": "m", field: value}
    with pytest.raises(InputError, match=named):
        VlmOptions(**kwargs)
