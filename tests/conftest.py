"""Shared test setup: headless rendering, a private CoACD cache, seeded randomness."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import open3d  # noqa: E402,F401  - must be imported before coacd (std::bad_cast otherwise)
import numpy as np  # noqa: E402
import pytest  # noqa: E402


# One CoACD cache for the test runs of this checkout (repeated decompositions hit, across
# runs too), never the user's ~/.cache/cast-sim. A fresh clone starts cold.
os.environ.setdefault(
    "CAST_SIM_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "cast-sim-tests")
)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
