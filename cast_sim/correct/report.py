"""The correction report: typed records of what the correction measured and did.

:class:`CorrectionReport` is what :func:`cast_sim.correct.optimize.correct_poses` builds;
``to_json()`` is what ``scene.json`` holds under ``correction`` (``Scene.correction``),
``from_json()`` reads it back. The values are stored as written (millimetres and degrees,
rounded), so a report read back writes the same JSON. This module imports neither torch
nor open3d: the CLI reads reports without loading the optimiser.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from cast_sim.scene import Relation, Scene

if TYPE_CHECKING:
    from cast_sim.correct.relations import Override


def relation_key(rel: Relation) -> str:
    """A readable key of a relation (``plate->mug``, ``a<->b``)."""
    return f"{rel.parent}{'<->' if rel.kind == 'contact' else '->'}{rel.child}"


@dataclass(frozen=True)
class RelationCorrection:
    """Penetration and gap of one related pair before and after the correction (mm, >= 0).

    Attributes:
        relation: :func:`relation_key` of the relation.
        parent, child, kind, detail, source: The relation's fields.
        penetration_mm_before, gap_mm_before: At the observed poses and shapes.
        penetration_mm_after, gap_mm_after: At the corrected poses and shapes.
    """

    relation: str
    parent: str
    child: str
    kind: str
    detail: str
    source: str
    penetration_mm_before: float
    gap_mm_before: float
    penetration_mm_after: float
    gap_mm_after: float

    def to_json(self) -> dict[str, Any]:
        return {
            "relation": self.relation, "parent": self.parent, "child": self.child,
            "kind": self.kind, "detail": self.detail, "source": self.source,
            "penetration_mm_before": self.penetration_mm_before, "gap_mm_before": self.gap_mm_before,
            "penetration_mm_after": self.penetration_mm_after, "gap_mm_after": self.gap_mm_after,
        }  # fmt: skip

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> RelationCorrection:
        return cls(**{k: doc[k] for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class Stability:
    """How a corrected object rests on a flat support.

    Attributes:
        facet_tilt_deg: Tilt of its resting facet from the support normal.
        com_inside_support: The centre of mass projects inside the contact polygon (None:
            fewer than three contact points, no polygon).
        com_margin_mm: Distance of that projection inside the polygon's edges (negative:
            outside; None: no polygon).
    """

    facet_tilt_deg: float
    com_inside_support: bool | None
    com_margin_mm: float | None

    def to_json(self) -> dict[str, Any]:
        return {
            "facet_tilt_deg": self.facet_tilt_deg,
            "com_inside_support": self.com_inside_support,
            "com_margin_mm": self.com_margin_mm,
        }


FACTS = ("aligned_deg", "separated_mm", "conformed_mm", "stability", "snap_mm")
"""What the correction may record of an object (:class:`ObjectFacts`), in a level's order."""

_STABILITY_KEYS = ("facet_tilt_deg", "com_inside_support", "com_margin_mm")


@dataclass(frozen=True)
class ObjectFacts:
    """What the correction did to one object beyond moving it; None: not done.

    Attributes:
        aligned_deg: Its resting facet was turned flush with its flat support by this angle.
        separated_mm: It was pushed apart from a neighbour, across the support normal, by this.
        conformed_mm: Its underside was reshaped by this along the support normal (+ raised,
            cut off; - lowered, extended).
        stability: How it rests on its flat support.
        snap_mm: The snap onto its support moved it by this along the support normal.
        order: The facts recorded, in the order the correction recorded them (``scene.json``
            lists them so): a stacked object pushed along with its support at a lower level
            is ``separated`` before its own level turns it flush.
    """

    aligned_deg: float | None = None
    separated_mm: float | None = None
    conformed_mm: float | None = None
    stability: Stability | None = None
    snap_mm: float | None = None
    order: tuple[str, ...] = ()

    def with_facts(self, **facts: Any) -> ObjectFacts:
        """These facts recorded (a fact recorded again keeps its place in ``order``)."""
        unknown = set(facts) - set(FACTS)
        if unknown:
            raise ValueError(f"unknown facts {sorted(unknown)}; facts are: {', '.join(FACTS)}")
        order = self.order + tuple(k for k in facts if k not in self.order)
        return replace(self, order=order, **facts)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key in self.order:
            value = getattr(self, key)
            if key == "stability":
                out.update(value.to_json())
            else:
                out[key] = value
        return out

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> ObjectFacts:
        facts: dict[str, Any] = {}
        for key, value in doc.items():
            if key in _STABILITY_KEYS:
                facts.setdefault("stability", Stability(*(doc.get(k) for k in _STABILITY_KEYS)))
            elif key in FACTS:
                facts[key] = value
        return cls().with_facts(**facts)


@dataclass(frozen=True)
class ObjectCorrection:
    """How far the correction moved one object, and what else it did to it.

    Attributes:
        moved_mm: Displacement of its centre of mass.
        rotated_deg: Rotation angle.
        geometry: ``collision`` or ``visual``: the geometry the correction used.
        facts: What else it did.
    """

    moved_mm: float
    rotated_deg: float
    geometry: str
    facts: ObjectFacts = field(default_factory=ObjectFacts)

    def to_json(self) -> dict[str, Any]:
        return {"moved_mm": self.moved_mm, "rotated_deg": self.rotated_deg, "geometry": self.geometry,
                **self.facts.to_json()}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> ObjectCorrection:
        return cls(doc["moved_mm"], doc["rotated_deg"], doc["geometry"], ObjectFacts.from_json(doc))


@dataclass(frozen=True)
class LevelCorrection:
    """One level of the support graph as the optimiser solved it.

    Attributes:
        level: The level (0: on the plane or free).
        objects: The objects moved at this level.
        iterations: Optimiser steps taken.
        loss: The best loss reached (rounded to 1e-8).
    """

    level: int
    objects: tuple[str, ...]
    iterations: int
    loss: float

    def to_json(self) -> dict[str, Any]:
        return {"level": self.level, "objects": list(self.objects), "iterations": self.iterations,
                "loss": self.loss}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> LevelCorrection:
        return cls(doc["level"], tuple(doc["objects"]), doc["iterations"], doc["loss"])


@dataclass(frozen=True)
class VlmRecord:
    """The vision-language model asked for the relation graph.

    Attributes:
        url: Its endpoint, credentials redacted.
        model: The model's name.
        samples: Answers sampled (majority-voted).
        relations: Relations it gave.
    """

    url: str
    model: str
    samples: int
    relations: int

    def to_json(self) -> dict[str, Any]:
        return {"url": self.url, "model": self.model, "samples": self.samples, "relations": self.relations}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> VlmRecord:
        return cls(doc["url"], doc["model"], doc["samples"], doc["relations"])


@dataclass(frozen=True)
class CorrectionReport:
    """The correction of a scene (``scene.json``'s ``correction``).

    Attributes:
        relations: Per relation, penetration and gap before and after.
        objects: Per object (scene order), its motion and what else was done to it.
        levels: The support levels, bottom up.
        iterations: Optimiser steps over all levels.
        seconds: Wall time of the correction.
        messages: Where a stated relation (the user's, the VLM's) overrode another.
        options: The options used (``relation_options`` and ``vlm`` left out; paths as text).
        vlm: The VLM asked for the relation graph (None: geometry only).
    """

    relations: tuple[RelationCorrection, ...]
    objects: dict[str, ObjectCorrection]
    levels: tuple[LevelCorrection, ...]
    iterations: int
    seconds: float
    messages: tuple[str, ...]
    options: dict[str, Any]
    vlm: VlmRecord | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "relations": [r.to_json() for r in self.relations],
            "objects": {name: o.to_json() for name, o in self.objects.items()},
            "levels": [lv.to_json() for lv in self.levels],
            "iterations": self.iterations,
            "seconds": self.seconds,
            "messages": list(self.messages),
            "options": dict(self.options),
        }
        if self.vlm is not None:
            out["vlm"] = self.vlm.to_json()
        return out

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> CorrectionReport:
        """Read back what :meth:`to_json` wrote.

        Raises:
            KeyError, TypeError, ValueError: ``doc`` is not such a report.
        """
        return cls(
            relations=tuple(RelationCorrection.from_json(r) for r in doc["relations"]),
            objects={name: ObjectCorrection.from_json(o) for name, o in doc["objects"].items()},
            levels=tuple(LevelCorrection.from_json(lv) for lv in doc["levels"]),
            iterations=doc["iterations"],
            seconds=doc["seconds"],
            messages=tuple(doc["messages"]),
            options=dict(doc["options"]),
            vlm=None if doc.get("vlm") is None else VlmRecord.from_json(doc["vlm"]),
        )


@dataclass(frozen=True)
class Corrected:
    """What :func:`cast_sim.correct.optimize.correct_poses` returns.

    Attributes:
        scene: The corrected scene; its ``correction`` is ``report.to_json()``.
        report: The correction report.
        overrides: Each stated relation that replaced a different geometric one, in the
            order of ``report.messages``.
    """

    scene: Scene
    report: CorrectionReport
    overrides: tuple[Override, ...] = ()


def format_table(correction: dict[str, Any]) -> str:
    """A short plain-text table of a correction report (``scene.json``'s ``correction``)."""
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
