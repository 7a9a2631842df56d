"""Reconstruction glue: one unusable mask costs its object, not the scene."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from conftest import EXAMPLE

from cast_sim.reconstruct import load_inputs, reconstruct


def test_a_sliver_mask_on_the_table_is_dropped_with_a_warning(tmp_path: Path) -> None:
    masks = cv2.imread(str(EXAMPLE / "masks.png"), cv2.IMREAD_UNCHANGED)
    labels = json.loads((EXAMPLE / "labels.json").read_text())
    free = np.argwhere(masks == 0)
    v, u = free[len(free) // 2]
    sliver = int(masks.max()) + 1
    column = masks[max(v - 40, 0):v + 40, u]  # a one-pixel-wide line on the bare table
    masks[max(v - 40, 0):v + 40, u] = np.where(column == 0, sliver, column)
    cv2.imwrite(str(tmp_path / "masks.png"), masks)
    (tmp_path / "labels.json").write_text(json.dumps({**labels, str(sliver): "sliver"}))
    inputs = load_inputs(EXAMPLE / "rgb.png", depth=EXAMPLE / "depth.png", masks=tmp_path / "masks.png",
                         intrinsics=EXAMPLE / "intrinsics.json", labels=tmp_path / "labels.json")
    scene = reconstruct(inputs)
    assert "sliver" not in {o.label for o in scene.objects}
    assert len(scene.objects) == len(labels)
    assert any("sliver_0: not completed" in w and "dropped" in w for w in scene.warnings), scene.warnings


def test_a_solid_thinner_than_the_smoothing_is_a_reconstruct_error() -> None:
    import pytest

    from cast_sim.errors import ReconstructError
    from cast_sim.reconstruct.voxels import Grid, to_mesh

    field = np.zeros((6, 6, 6), np.float32)
    field[3, 3, 3] = 0.5  # one voxel exactly at the iso-level: nothing above it to mesh
    with pytest.raises(ReconstructError, match="too thin to mesh"):
        to_mesh(field, Grid(origin=np.zeros(3), voxel=0.004, shape=(6, 6, 6)))
