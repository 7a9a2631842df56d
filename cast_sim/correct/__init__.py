"""Physics-aware correction: relation graph and SDF pose optimisation (docs/method.md).

``correct(scene, options) -> Scene`` infers which object supports which and which
touch, then optimises the poses so that nothing floats, sinks or interpenetrates
and every supported object rests stably, staying as close to the observed poses
as the constraints allow. With ``options.vlm`` set, a vision-language model's
relation graph (:mod:`cast_sim.backends.vlm`) overrides the geometric one pair by
pair; user relations override both.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import TYPE_CHECKING

from cast_sim.correct.options import CorrectOptions, RelationOptions, SettleLoopOptions
from cast_sim.lazy import lazy_names

__all__ = [
    "CorrectOptions",
    "CorrectionReport",
    "RelationOptions",
    "SettleLoopOptions",
    "correct",
    "fold_directions",
    "format_table",
    "infer_relations",
    "load_relations",
    "merge_relations",
    "optimize_poses",
    "support_levels",
]

# torch and open3d load only when something of the optimiser or the relation graph is used:
# building the options (the CLI does it for every command) must stay cheap.
_LAZY = {
    "optimize_poses": "cast_sim.correct.optimize",
    "support_levels": "cast_sim.correct.optimize",
    "fold_directions": "cast_sim.correct.relations",
    "infer_relations": "cast_sim.correct.relations",
    "load_relations": "cast_sim.correct.relations",
    "merge_relations": "cast_sim.correct.relations",
    "format_table": "cast_sim.correct.report",
    "CorrectionReport": "cast_sim.correct.report",
}

if TYPE_CHECKING:
    from cast_sim.progress import Progress
    from cast_sim.scene import Scene

__getattr__, __dir__ = lazy_names(__name__, _LAZY)


log = logging.getLogger(__name__)


def correct(scene: Scene, options: CorrectOptions = CorrectOptions(), progress: Progress | None = None) -> Scene:
    """Correct the poses of ``scene`` (see :func:`cast_sim.correct.optimize.correct_poses`).

    When ``options.vlm`` is set, the VLM relations (source ``vlm``) are computed first and
    placed in the scene under any user relations; the optimiser then overlays them on the
    geometric graph. Endpoint failures and every VLM relation that overrides a geometric
    one are recorded as scene warnings.
    """
    from cast_sim.correct.optimize import correct_poses
    from cast_sim.correct.relations import merge_relations

    vlm = options.vlm
    base = replace(options, vlm=None)
    if vlm is None:
        return correct_poses(scene, base, progress).scene
    from cast_sim.backends.vlm import redact_url, vlm_relations
    from cast_sim.correct.report import VlmRecord

    if progress is not None:
        progress(f"asking {vlm.model} for the relation graph ({vlm.samples} samples)")  # type: ignore[attr-defined]
    found, warnings = vlm_relations(scene, vlm)  # type: ignore[arg-type]
    user = [r for r in scene.relations if r.source not in ("geometry", "vlm")]
    relations, _ = merge_relations(found, user)  # user relations win over the VLM's
    corrected = correct_poses(replace(scene, relations=relations), base, progress)
    out = corrected.scene
    for w in warnings:
        out = out.with_warning(w)
    for o in corrected.overrides:
        if o.relation.source == "vlm":
            log.warning("correct: %s", o.message)
            out = out.with_warning(o.message)
    record = VlmRecord(url=redact_url(vlm.url), model=vlm.model,  # type: ignore[attr-defined]
                       samples=vlm.samples, relations=len(found))  # type: ignore[attr-defined]
    return replace(out, correction=replace(corrected.report, vlm=record).to_json())
