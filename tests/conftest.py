"""Shared test setup: headless rendering, a private CoACD cache, seeded randomness."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import open3d  # noqa: E402,F401  - must be imported before coacd (std::bad_cast otherwise)
import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    # One CoACD cache for the whole run (so repeated decompositions hit), never the user's.
    os.environ.setdefault("CAST_SIM_CACHE", str(tmp_path_factory.mktemp("cast-sim-cache")))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
