"""The one data model every stage reads and returns, and its ``scene.json`` (version 1).

Stages are pure functions ``Scene -> Scene``; the dataclasses here are frozen and
updated with :func:`dataclasses.replace`. Meshes are :class:`trimesh.Trimesh` in
the object frame (origin at the bottom centre of the object's bounding box as
reconstructed, z up); ``world_from_object`` is a rigid 4x4 transform.

Conventions (see DESIGN.md): metres, kilograms, seconds; camera frame OpenCV
(x right, y down, z forward); world frame z up with the support plane at z = 0.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from cast_sim import __version__
from cast_sim.errors import SceneFormatError

SCENE_VERSION = 1
SCENE_FILE = "scene.json"
PLANE = "support_plane"
"""Reserved name of the support plane when it is the parent of a relation."""

RELATION_KINDS = ("support", "contact")
RELATION_DETAILS = ("stack", "lean", "hang", "clamped", "contained", "edge")
RELATION_SOURCES = ("geometry", "user", "vlm")

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_\-]*$")


def slugify(text: str) -> str:
    """Lower-case slug usable as an object name (``"Coffee Mug"`` -> ``"coffee_mug"``)."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.strip().lower()).strip("_")
    return slug or "object"


def _as_transform(value: Any, what: str) -> np.ndarray:
    m = np.asarray(value, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise SceneFormatError(f"{what}: expected a finite 4x4 matrix, got shape {m.shape}")
    return m


def is_rigid(m: np.ndarray, tol: float = 1e-5) -> bool:
    """True when ``m`` is a proper rigid transform (orthonormal rotation, det +1)."""
    r = m[:3, :3]
    return (
        np.allclose(r @ r.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(r) - 1.0) < tol
        and np.allclose(m[3], [0, 0, 0, 1])
    )


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in the OpenCV convention.

    Attributes:
        width: Image width in pixels.
        height: Image height in pixels.
        fx: Focal length along x, pixels.
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        world_from_camera: 4x4 rigid transform from the OpenCV camera frame to the world.
        intrinsics_source: Where the intrinsics came from: ``file``, ``fov``, ``exif``,
            ``vanishing_points``, ``default``, or a model name.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    intrinsics_source: str = "file"

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view in degrees (what MuJoCo's camera ``fovy`` takes)."""
        return float(np.degrees(2.0 * np.arctan2(self.height / 2.0, self.fy)))

    @property
    def fovx_deg(self) -> float:
        """Horizontal field of view in degrees."""
        return float(np.degrees(2.0 * np.arctan2(self.width / 2.0, self.fx)))

    def to_json(self) -> dict[str, Any]:
        return {
            "width": int(self.width),
            "height": int(self.height),
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "world_from_camera": np.asarray(self.world_from_camera).tolist(),
            "intrinsics_source": self.intrinsics_source,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Camera:
        try:
            return cls(
                width=int(d["width"]),
                height=int(d["height"]),
                fx=float(d["fx"]),
                fy=float(d["fy"]),
                cx=float(d["cx"]),
                cy=float(d["cy"]),
                world_from_camera=_as_transform(
                    d.get("world_from_camera", np.eye(4)), "camera.world_from_camera"
                ),
                intrinsics_source=str(d.get("intrinsics_source", "file")),
            )
        except KeyError as e:
            raise SceneFormatError(f"camera: missing field {e.args[0]!r}") from None


@dataclass(frozen=True)
class SupportPlane:
    """The dominant support surface: points x with ``normal . x = offset`` (world frame).

    After reconstruction it is always ``z = 0`` with the normal up; it is the floor in
    every exported format, never an object.
    """

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {"normal": [float(v) for v in self.normal], "offset": float(self.offset)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SupportPlane:
        n = tuple(float(v) for v in d.get("normal", (0.0, 0.0, 1.0)))
        if len(n) != 3:
            raise SceneFormatError("support_plane.normal: expected 3 numbers")
        return cls(normal=n, offset=float(d.get("offset", 0.0)))  # type: ignore[arg-type]


@dataclass(frozen=True)
class Relation:
    """A physical relation between two objects (or an object and the support plane).

    Attributes:
        parent: The supporting object (or :data:`PLANE`); for ``contact`` either side.
        child: The supported object.
        kind: ``support`` (directed: parent holds child, parent static while child is
            corrected) or ``contact`` (both ways, both move).
        detail: The fine relation of PAPER.md: ``stack``, ``lean``, ``hang``,
            ``clamped``, ``contained`` or ``edge``.
        source: Who said so: ``geometry``, ``user`` or ``vlm``.
    """

    parent: str
    child: str
    kind: str = "support"
    detail: str = "stack"
    source: str = "geometry"

    def __post_init__(self) -> None:
        if self.kind not in RELATION_KINDS:
            raise SceneFormatError(
                f"relation {self.parent}->{self.child}: kind {self.kind!r} is not one of "
                f"{', '.join(RELATION_KINDS)}"
            )
        if self.detail not in RELATION_DETAILS:
            raise SceneFormatError(
                f"relation {self.parent}->{self.child}: detail {self.detail!r} is not one of "
                f"{', '.join(RELATION_DETAILS)}"
            )
        if self.parent == self.child:
            raise SceneFormatError(f"relation {self.parent}->{self.child}: an object cannot relate to itself")

    def to_json(self) -> dict[str, Any]:
        return {
            "parent": self.parent,
            "child": self.child,
            "kind": self.kind,
            "detail": self.detail,
            "source": self.source,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Relation:
        try:
            return cls(
                parent=str(d["parent"]),
                child=str(d["child"]),
                kind=str(d.get("kind", "support")),
                detail=str(d.get("detail", "stack")),
                source=str(d.get("source", "geometry")),
            )
        except KeyError as e:
            raise SceneFormatError(f"relation: missing field {e.args[0]!r}") from None


_OBJECT_KEYS = {
    "name", "label", "mask_id", "mesh", "collision", "urdf", "world_from_object",
    "initial_world_from_object", "mass", "density", "friction", "completion",
    "visible_points", "color", "center_of_mass", "inertia", "collision_method",
    "texture",
}  # fmt: skip


@dataclass(frozen=True)
class SceneObject:
    """One rigid object of the scene.

    Attributes:
        name: Unique lower-case slug (``mug_2``).
        label: Free text (``object`` when unknown).
        mask_id: Id of the object in the scene's ``masks.png``.
        mesh: Watertight visual mesh in the object frame.
        world_from_object: The corrected pose (what simulators start from).
        initial_world_from_object: The pose before correction.
        collision: Convex parts in the object frame (filled by export).
        collision_method: ``coacd``, ``convex`` (already convex, CoACD skipped),
            ``hull-fallback`` (CoACD failed) or empty before export.
        mass: Mass in kg (None until export computes it).
        density: Density in kg/m^3.
        friction: Sliding friction coefficient.
        center_of_mass: Centre of mass in the object frame (None until export).
        inertia: 3x3 inertia tensor about the centre of mass, object axes (None until export).
        color: RGBA in [0, 1], the object's mean colour in the photo.
        completion: Which shape completion produced the mesh.
        visible_points: How many depth points the camera saw on the object.
        texture: Optional baked texture image (H x W x 3 uint8); UVs live on ``mesh``.
        extras: Unknown fields read from a newer ``scene.json``, written back untouched.
    """

    name: str
    label: str
    mask_id: int
    mesh: trimesh.Trimesh
    world_from_object: np.ndarray
    initial_world_from_object: np.ndarray
    collision: tuple[trimesh.Trimesh, ...] = ()
    collision_method: str = ""
    mass: float | None = None
    density: float = 500.0
    friction: float = 0.8
    center_of_mass: np.ndarray | None = None
    inertia: np.ndarray | None = None
    color: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    completion: str = ""
    visible_points: int = 0
    texture: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.name) or self.name == PLANE:
            raise SceneFormatError(
                f"object name {self.name!r}: expected a lower-case slug (a-z, 0-9, _ or -), "
                f"not {PLANE!r}"
            )
        for attr in ("world_from_object", "initial_world_from_object"):
            m = _as_transform(getattr(self, attr), f"{self.name}.{attr}")
            if not is_rigid(m, tol=1e-4):
                raise SceneFormatError(f"{self.name}.{attr}: expected a rigid transform (no scale)")
            object.__setattr__(self, attr, m)

    @property
    def world_mesh(self) -> trimesh.Trimesh:
        """The visual mesh placed at ``world_from_object``."""
        return self.mesh.copy().apply_transform(self.world_from_object)

    def mesh_path(self) -> str:
        return f"objects/{self.name}/visual.obj"

    def collision_paths(self) -> list[str]:
        return [f"objects/{self.name}/collision_{k}.obj" for k in range(len(self.collision))]


@dataclass(frozen=True)
class Scene:
    """A whole scene: camera, objects, relations and what each stage recorded.

    Attributes:
        camera: The input camera (intrinsics and ``world_from_camera``).
        objects: The objects, names unique.
        relations: Support and contact relations.
        support_plane: The support surface (z = 0 after reconstruction).
        gravity: Gravity vector in the world frame, m/s^2.
        photo: The input photo, H x W x 3 uint8 (written as ``photo.png``).
        masks: Instance masks, H x W uint16 (0 = background, k = ``mask_id``).
        depth: Metric depth along the camera z axis, H x W float32, NaN = missing.
        inputs: Where the inputs came from and how (paths, depth source, backends).
        files: Paths of the exported files, relative to the scene folder.
        correction: The correction report (per relation, per object, iterations, time).
        validation: The validation report per engine.
        timings: Seconds per stage.
        warnings: Warnings worth keeping with the scene (fallbacks, estimates).
        extras: Unknown top-level fields from a newer ``scene.json``, written back.
    """

    camera: Camera
    objects: tuple[SceneObject, ...] = ()
    relations: tuple[Relation, ...] = ()
    support_plane: SupportPlane = field(default_factory=SupportPlane)
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    photo: np.ndarray | None = None
    masks: np.ndarray | None = None
    depth: np.ndarray | None = None
    inputs: dict[str, Any] = field(default_factory=dict)
    files: dict[str, Any] = field(default_factory=dict)
    correction: dict[str, Any] = field(default_factory=dict)
    validation: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [o.name for o in self.objects]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SceneFormatError(f"object names must be unique; repeated: {', '.join(dup)}")

    def object(self, name: str) -> SceneObject:
        """The object called ``name``; raises with the list of valid names otherwise."""
        for o in self.objects:
            if o.name == name:
                return o
        valid = ", ".join(o.name for o in self.objects) or "(none)"
        raise KeyError(f"no object {name!r}; objects are: {valid}")

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objects]

    def with_objects(self, objects: list[SceneObject] | tuple[SceneObject, ...]) -> Scene:
        return replace(self, objects=tuple(objects))

    def with_timing(self, stage: str, seconds: float) -> Scene:
        return replace(self, timings={**self.timings, stage: round(float(seconds), 4)})

    def with_warning(self, message: str) -> Scene:
        return replace(self, warnings=(*self.warnings, message))


# ----------------------------------------------------------------------------- I/O

_TOP_KEYS = {
    "version", "generator", "inputs", "camera", "gravity", "support_plane", "files",
    "objects", "relations", "validation", "timings", "correction", "warnings",
}  # fmt: skip


def _object_to_json(o: SceneObject) -> dict[str, Any]:
    d: dict[str, Any] = {
        "name": o.name,
        "label": o.label,
        "mask_id": int(o.mask_id),
        "mesh": o.mesh_path(),
        "collision": o.collision_paths(),
        "collision_method": o.collision_method,
        "urdf": f"urdf/{o.name}.urdf",
        "world_from_object": o.world_from_object.tolist(),
        "initial_world_from_object": o.initial_world_from_object.tolist(),
        "mass": None if o.mass is None else float(o.mass),
        "density": float(o.density),
        "friction": float(o.friction),
        "center_of_mass": None if o.center_of_mass is None else np.asarray(o.center_of_mass).tolist(),
        "inertia": None if o.inertia is None else np.asarray(o.inertia).tolist(),
        "color": [float(c) for c in o.color],
        "completion": o.completion,
        "visible_points": int(o.visible_points),
    }
    if o.texture is not None:
        d["texture"] = f"objects/{o.name}/texture.png"
    d.update(o.extras)
    return d


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def scene_to_json(scene: Scene) -> dict[str, Any]:
    """The ``scene.json`` document of ``scene`` (paths relative to the scene folder)."""
    files = {"masks": "masks.png", **scene.files}
    doc: dict[str, Any] = {
        "version": SCENE_VERSION,
        "generator": f"cast-sim {__version__}",
        "inputs": scene.inputs,
        "camera": scene.camera.to_json(),
        "gravity": [float(g) for g in scene.gravity],
        "support_plane": scene.support_plane.to_json(),
        "files": files,
        "objects": [_object_to_json(o) for o in scene.objects],
        "relations": [r.to_json() for r in scene.relations],
        "correction": scene.correction,
        "validation": scene.validation,
        "timings": scene.timings,
        "warnings": list(scene.warnings),
    }
    doc.update(scene.extras)
    return _jsonable(doc)


def _write_image(path: Path, array: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(array).save(path)


def save(scene: Scene, out_dir: str | Path, *, meshes: bool = True) -> Path:
    """Write ``scene.json``, the meshes, ``photo.png``, ``depth.npy`` and ``masks.png``.

    Args:
        scene: The scene to write.
        out_dir: The scene folder (created if missing).
        meshes: Also write ``objects/<name>/visual.obj`` and the collision parts.

    Returns:
        The path of ``scene.json``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if scene.photo is not None:
        _write_image(out / "photo.png", np.asarray(scene.photo, dtype=np.uint8))
    if scene.masks is not None:
        _write_image(out / "masks.png", np.asarray(scene.masks, dtype=np.uint16))
    if scene.depth is not None:
        np.save(out / "depth.npy", np.asarray(scene.depth, dtype=np.float32))
    if meshes:
        for o in scene.objects:
            odir = out / "objects" / o.name
            odir.mkdir(parents=True, exist_ok=True)
            for stale in odir.glob("collision_*.obj"):
                stale.unlink()
            write_visual(o, odir)
            for k, part in enumerate(o.collision):
                part.export(odir / f"collision_{k}.obj", file_type="obj", include_normals=False)
    doc = scene_to_json(scene)
    inputs = dict(doc["inputs"])
    if scene.photo is not None:
        inputs.setdefault("photo", "photo.png")
    if scene.depth is not None:
        inputs.setdefault("depth", "depth.npy")
    if scene.masks is not None:
        inputs.setdefault("masks", "masks.png")
    doc["inputs"] = inputs
    path = out / SCENE_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)
    return path


def write_visual(o: SceneObject, odir: Path) -> None:
    """Write ``visual.obj`` (with ``visual.mtl`` and ``texture.png`` when textured)."""
    from PIL import Image

    mesh = o.mesh.copy()
    uv = getattr(mesh.visual, "uv", None)
    if o.texture is not None and isinstance(mesh.visual, trimesh.visual.TextureVisuals) and uv is not None:
        _write_textured_obj(odir, mesh, np.asarray(uv, float))
        Image.fromarray(o.texture).save(odir / "texture.png", compress_level=1)
    else:
        mesh.visual = trimesh.visual.ColorVisuals(mesh)
        mesh.export(odir / "visual.obj", file_type="obj", include_color=False, include_texture=False)


def _write_textured_obj(odir: Path, mesh: trimesh.Trimesh, uv: np.ndarray) -> None:
    """``visual.obj`` + ``visual.mtl`` mapping ``texture.png``: one texture file, named once.

    (trimesh's exporter writes the image again as ``material_0.png``, which doubled the
    slowest part of saving and left two copies of every texture.) Vertices, UVs and normals
    share one index, as texture seams already split the vertices.
    """
    def rows(line: str, values: np.ndarray) -> str:
        # One %-format over the whole array: per-row formatting in Python took seconds.
        return (line * len(values)) % tuple(values.ravel().tolist())

    faces = np.repeat(np.asarray(mesh.faces, np.int64) + 1, 3, axis=1)
    (odir / "visual.obj").write_text(
        "mtllib visual.mtl\nusemtl material_0\n"
        + rows("v %.8g %.8g %.8g\n", np.asarray(mesh.vertices, float))
        + rows("vt %.8g %.8g\n", uv)
        + rows("vn %.8g %.8g %.8g\n", np.asarray(mesh.vertex_normals, float))
        + rows("f %d/%d/%d %d/%d/%d %d/%d/%d\n", faces)
    )
    (odir / "visual.mtl").write_text(
        "newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd texture.png\n"
    )


def _load_mesh(path: Path) -> trimesh.Trimesh:
    if not path.is_file():
        raise SceneFormatError(f"{path}: mesh file listed in scene.json is missing")
    mesh = trimesh.load(path, file_type="obj", force="mesh", process=False, maintain_order=True)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneFormatError(f"{path}: not a triangle mesh")
    return mesh


def load(scene_dir: str | Path) -> Scene:
    """Read a scene folder written by :func:`save`.

    Unknown fields (from a newer cast-sim of the same version) are kept in
    ``extras`` and written back by :func:`save`; another ``version`` is rejected.
    """
    root = Path(scene_dir)
    path = root / SCENE_FILE if root.is_dir() else root
    root = path.parent
    if not path.is_file():
        raise SceneFormatError(f"{path}: no scene.json here (expected a folder written by cast-sim)")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SceneFormatError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise SceneFormatError(f"{path}: expected a JSON object")
    version = doc.get("version")
    if version != SCENE_VERSION:
        raise SceneFormatError(
            f"{path}: scene.json version {version!r} is not supported; this cast-sim reads version "
            f"{SCENE_VERSION}"
        )
    if "camera" not in doc:
        raise SceneFormatError(f"{path}: missing field 'camera'")
    from PIL import Image

    photo = masks = depth = None
    if (root / "photo.png").is_file():
        photo = np.asarray(Image.open(root / "photo.png").convert("RGB"))
    if (root / "masks.png").is_file():
        masks = np.asarray(Image.open(root / "masks.png")).astype(np.uint16)
    if (root / "depth.npy").is_file():
        depth = np.load(root / "depth.npy")

    objects = []
    for od in doc.get("objects", []):
        try:
            name = od["name"]
            mesh = _load_mesh(root / od["mesh"])
            collision = tuple(_load_mesh(root / p) for p in od.get("collision", []))
            texture = None
            if od.get("texture") and (root / od["texture"]).is_file():
                texture = np.asarray(Image.open(root / od["texture"]).convert("RGB"))
            obj = SceneObject(
                name=name,
                label=str(od.get("label", "object")),
                mask_id=int(od.get("mask_id", 0)),
                mesh=mesh,
                world_from_object=_as_transform(od["world_from_object"], f"{name}.world_from_object"),
                initial_world_from_object=_as_transform(
                    od.get("initial_world_from_object", od["world_from_object"]),
                    f"{name}.initial_world_from_object",
                ),
                collision=collision,
                collision_method=str(od.get("collision_method", "")),
                mass=None if od.get("mass") is None else float(od["mass"]),
                density=float(od.get("density", 500.0)),
                friction=float(od.get("friction", 0.8)),
                center_of_mass=None if od.get("center_of_mass") is None else np.asarray(od["center_of_mass"], float),
                inertia=None if od.get("inertia") is None else np.asarray(od["inertia"], float),
                color=tuple(float(c) for c in od.get("color", (0.7, 0.7, 0.7, 1.0))),  # type: ignore[arg-type]
                completion=str(od.get("completion", "")),
                visible_points=int(od.get("visible_points", 0)),
                texture=texture,
                extras={k: v for k, v in od.items() if k not in _OBJECT_KEYS},
            )
        except KeyError as e:
            raise SceneFormatError(f"{path}: an object is missing field {e.args[0]!r}") from None
        objects.append(obj)

    return Scene(
        camera=Camera.from_json(doc["camera"]),
        objects=tuple(objects),
        relations=tuple(Relation.from_json(r) for r in doc.get("relations", [])),
        support_plane=SupportPlane.from_json(doc.get("support_plane", {})),
        gravity=tuple(float(g) for g in doc.get("gravity", (0.0, 0.0, -9.81))),  # type: ignore[arg-type]
        photo=photo,
        masks=masks,
        depth=depth,
        inputs=dict(doc.get("inputs", {})),
        files={k: v for k, v in doc.get("files", {}).items() if k != "masks"},
        correction=dict(doc.get("correction", {})),
        validation=dict(doc.get("validation", {})),
        timings=dict(doc.get("timings", {})),
        warnings=tuple(doc.get("warnings", [])),
        extras={k: v for k, v in doc.items() if k not in _TOP_KEYS},
    )
