"""Learned depth backends with tiny random-weight models saved and loaded offline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")

import synth

from cast_sim.backends.depth import DepthOptions, align_scale, estimate_depth
from cast_sim.errors import BackendError, InputError

H, W = 48, 64
F = 60.0


def _photo() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)


def _save_depth_anything(folder: Path, kind: str) -> Path:
    import torch
    from transformers import (
        DepthAnythingConfig,
        DepthAnythingForDepthEstimation,
        Dinov2Config,
        DPTImageProcessor,
    )

    torch.manual_seed(0)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
                            intermediate_size=64, image_size=56, patch_size=14,
                            out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                              neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                              head_hidden_size=8, patch_size=14, depth_estimation_type=kind,
                              max_depth=5)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(folder)
    DPTImageProcessor(size={"height": 56, "width": 56}, keep_aspect_ratio=True,
                      ensure_multiple_of=14).save_pretrained(folder)
    return folder


def _save_dpt(folder: Path) -> Path:
    import torch
    from transformers import DPTConfig, DPTForDepthEstimation, DPTImageProcessor

    torch.manual_seed(0)
    cfg = DPTConfig(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                    image_size=32, patch_size=8, neck_hidden_sizes=[8, 16, 32, 32],
                    fusion_hidden_size=16, backbone_out_indices=[0, 1, 2, 3],
                    reassemble_factors=[4, 2, 1, 0.5], head_in_index=-1)
    DPTForDepthEstimation(cfg).save_pretrained(folder)
    DPTImageProcessor(size={"height": 32, "width": 32}).save_pretrained(folder)
    return folder


def test_depth_anything_metric(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = _save_depth_anything(tmp_path / "da-metric", "metric")
    est = estimate_depth(_photo(), str(folder), F, F, W / 2, H / 2)
    assert est.depth.shape == (H, W) and est.depth.dtype == np.float32
    assert np.isfinite(est.depth).mean() > 0.9 and np.nanmin(est.depth) > 0
    assert est.metric and est.alignment == "model" and est.backend == "transformers:depth_anything"
    assert est.record()["depth_weights"] == str(folder)


def test_dpt_relative_scaled_by_object_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = _save_dpt(tmp_path / "dpt")
    masks = np.zeros((H, W), np.uint16)
    masks[10:30, 20:40] = 1
    est = estimate_depth(_photo(), str(folder), F, F, W / 2, H / 2,
                         DepthOptions(object_size=0.12), masks=masks)
    assert est.depth.shape == (H, W)
    assert not est.metric and est.alignment == "object_size" and est.backend == "transformers:dpt"
    d = est.depth[np.isfinite(est.depth)]
    assert d.size > 0.5 * H * W and np.all(d > 0)


def test_relative_without_scale_warns(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = _save_depth_anything(tmp_path / "da-rel", "relative")
    try:
        est = estimate_depth(_photo(), str(folder), F, F, W / 2, H / 2)
    except BackendError as e:  # random weights may predict no plane at all: said so, not crashed
        assert "support plane" in str(e)
        return
    assert est.alignment == "assumed_camera_height" and est.warnings
    assert est.depth.shape == (H, W)


def test_missing_weights_is_backend_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(BackendError, match="cannot load depth model"):
        estimate_depth(_photo(), str(tmp_path / "nothing"), F, F, W / 2, H / 2)
    with pytest.raises(InputError, match="DepthOptions.output must be one of"):
        estimate_depth(_photo(), "x", F, F, W / 2, H / 2, DepthOptions(output="weird"))


def test_align_scale_recovers_metric_plane_and_object() -> None:
    cam = synth.orbit_camera(40.0, 0.0, 0.7)
    mug = synth.mug()
    r = synth.render([mug], [(200, 40, 40)], cam, width=160, height=120)
    fx = float(r.K[0, 0])
    true = r.depth.astype(np.float64)
    # What a relative model gives, up to scale: inverse depth; we invert and normalise.
    z0 = 1.0 / (7.3 / true)
    z0 = z0 / np.nanmedian(z0)
    height = float(cam[2, 3])
    warnings: list[str] = []
    s, how = align_scale(z0, fx, fx, 80.0, 60.0, DepthOptions(camera_height=height), r.masks, warnings)
    assert how == "camera_height" and not warnings
    np.testing.assert_allclose(np.nanmedian(z0 * s / true), 1.0, rtol=0.01)
    size = float(np.max(mug.extents))
    s2, how2 = align_scale(z0, fx, fx, 80.0, 60.0, DepthOptions(object_size=size), r.masks, warnings)
    assert how2 == "object_size"
    # Only the visible part is measured, so the object scale is approximate.
    assert 0.85 < np.nanmedian(z0 * s2 / true) < 1.25


def test_moge_skipped_cleanly_when_absent() -> None:
    try:
        import moge  # noqa: F401
    except ImportError:
        with pytest.raises(BackendError, match="moge"):
            estimate_depth(_photo(), "Ruicheng/moge-2-vitl", F, F, W / 2, H / 2)
        pytest.skip("moge is not installed: the MoGe backend raises BackendError with an install hint")
