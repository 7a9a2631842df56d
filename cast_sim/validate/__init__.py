"""Settle an exported scene in MuJoCo and PyBullet and score each object's stability.

``validate(out_dir, options)`` runs the engines, writes ``report.json``, updates
``scene.json`` and optionally a Rerun recording; :func:`judge` is the one stability
judgement (the benchmark uses it too).
"""

from cast_sim.validate.mujoco_settle import settle_mujoco
from cast_sim.validate.pybullet_settle import settle_pybullet
from cast_sim.validate.report import (
    ENGINES,
    Contact,
    EngineReport,
    ObjectStability,
    StabilityReport,
    ValidateOptions,
    judge,
    render_table,
)
from cast_sim.validate.run import NoDisplayError, find_recording, validate, view

__all__ = [
    "ENGINES",
    "Contact",
    "EngineReport",
    "NoDisplayError",
    "ObjectStability",
    "StabilityReport",
    "ValidateOptions",
    "find_recording",
    "judge",
    "render_table",
    "settle_mujoco",
    "settle_pybullet",
    "validate",
    "view",
]
