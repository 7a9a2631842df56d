"""Measurements of a correction: penetration and gap per relation, motion per object."""

from __future__ import annotations

from typing import Any

import numpy as np

from cast_sim.correct.relations import pair_distances, penetration, plane_normal, world_points
from cast_sim.correct.sdf import ObjectShape
from cast_sim.scene import PLANE, Relation, Scene


def relation_distances(
    rel: Relation, shapes: dict[str, ObjectShape], poses: dict[str, np.ndarray], scene: Scene
) -> tuple[float, float]:
    """``(penetration, gap)`` of a related pair in metres (each >= 0, at most one > 0).

    Penetration is the deepest point (surface sample or edge point) of either object
    inside the other; the gap is the smallest distance between the surfaces' samples
    when they do not touch.
    """
    child = world_points(shapes[rel.child], poses[rel.child])
    if rel.parent == PLANE:
        d = child @ plane_normal(scene) - float(scene.support_plane.offset)
        lowest = float(d.min())
    else:
        depth, _ = penetration(shapes[rel.parent], poses[rel.parent], shapes[rel.child], poses[rel.child])
        if depth > 0.0:
            return depth, 0.0
        d_pc, _ = pair_distances(shapes[rel.parent], poses[rel.parent], child)
        parent = world_points(shapes[rel.parent], poses[rel.parent])
        d_cp, _ = pair_distances(shapes[rel.child], poses[rel.child], parent)
        lowest = float(min(d_pc.min(), d_cp.min()))
    return max(0.0, -lowest), max(0.0, lowest)


def motion(before: np.ndarray, after: np.ndarray, com: np.ndarray) -> tuple[float, float]:
    """How far an object moved: ``(centre-of-mass displacement m, rotation deg)``."""
    c0 = before[:3, :3] @ com + before[:3, 3]
    c1 = after[:3, :3] @ com + after[:3, 3]
    r = after[:3, :3] @ before[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(c1 - c0)), float(angle)


def relation_key(rel: Relation) -> str:
    """A readable key of a relation (``plate->mug``, ``a<->b``)."""
    return f"{rel.parent}{'<->' if rel.kind == 'contact' else '->'}{rel.child}"


def format_table(correction: dict[str, Any]) -> str:
    """A short plain-text table of a correction report (what the CLI prints)."""
    lines = [f"{'relation':<36} {'kind':<18} {'pen mm':>13} {'gap mm':>13}"]
    for r in correction.get("relations", []):
        lines.append(
            f"{r['relation']:<36} {r['kind'] + '/' + r['detail']:<18} "
            f"{r['penetration_mm_before']:>5.1f} -> {r['penetration_mm_after']:<5.1f} "
            f"{r['gap_mm_before']:>5.1f} -> {r['gap_mm_after']:<5.1f}"
        )
    lines.append(f"{'object':<36} {'moved mm':>9} {'rotated deg':>12} {'underside mm':>13}")
    for name, o in correction.get("objects", {}).items():
        # How far the underside was reshaped along the normal (conform.py): + raised (cut
        # off), - lowered (extended); blank when the object was not reshaped.
        under = f"{o['conformed_mm']:>+13.2f}" if "conformed_mm" in o else ""
        lines.append(f"{name:<36} {o['moved_mm']:>9.2f} {o['rotated_deg']:>12.2f} {under}".rstrip())
    lines.append(
        f"iterations {correction.get('iterations', 0)}, {correction.get('seconds', 0.0):.2f} s"
    )
    return "\n".join(lines)
