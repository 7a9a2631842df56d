"""Physics-aware correction: relation graph and SDF pose optimisation (PAPER.md).

``correct(scene, options) -> Scene`` infers which object supports which and which
touch, then optimises the poses so that nothing floats, sinks or interpenetrates
and every supported object rests stably, staying as close to the observed poses
as the constraints allow.
"""

from cast_sim.correct.optimize import CorrectOptions, correct, optimize_poses, support_levels
from cast_sim.correct.relations import (
    RelationOptions,
    fold_directions,
    infer_relations,
    load_relations,
    merge_relations,
)
from cast_sim.correct.report import format_table

__all__ = [
    "CorrectOptions",
    "RelationOptions",
    "correct",
    "fold_directions",
    "format_table",
    "infer_relations",
    "load_relations",
    "merge_relations",
    "optimize_poses",
    "support_levels",
]
