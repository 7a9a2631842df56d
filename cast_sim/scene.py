"""The one data model every stage reads and returns, and its ``scene.json`` (version 1).

Stages are pure functions ``Scene -> Scene``; the dataclasses here are frozen and
updated with :func:`dataclasses.replace`. Meshes are :class:`trimesh.Trimesh` in
the object frame (origin at the bottom centre of the object's bounding box as
reconstructed, z up); ``world_from_object`` is a rigid 4x4 transform.

Conventions (see docs/conventions.md): metres, kilograms, seconds; camera frame OpenCV
(x right, y down, z forward); world frame z up with the support plane at z = 0.
"""

from __future__ import annotations

import json
import math
import os
import re
import reprlib
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np
import trimesh

from cast_sim import __version__
from cast_sim.errors import SceneFormatError
from cast_sim.geometry import intrinsics_matrix
from cast_sim.jsonfile import MAX_INT_DIGITS, JsonProblem, read_json

# ----------------------------------------------------------------------------- limits
# Object names become folder and file names (``objects/<name>/``, ``urdf/<name>.urdf``),
# which file systems cap at 255 bytes; every other bound keeps a hostile scene.json from
# asking for absurd allocations.

#: Longest slug :func:`slugify` returns, in characters (ASCII, so also bytes). It is cut
#: there; reconstruction appends ``_<k>`` to make the names unique.
MAX_SLUG_LENGTH = 64
#: Longest object name accepted (a capped slug, its ``_<k>`` suffix, and room to spare).
MAX_NAME_LENGTH = 128
#: Largest camera width or height, pixels.
MAX_IMAGE_SIDE = 16384
#: Largest ``mask_id``: ``masks.png`` is a 16-bit image.
MAX_MASK_ID = 65535
#: Largest integer count (``visible_points``) read from scene.json.
MAX_COUNT = 2**63 - 1
#: Tolerance of the rigid-transform check on poses (rotation orthonormal, det +1).
RIGID_TOL = 1e-4
#: Object names listed in an "unknown object" message before it is cut short.
MAX_NAMES_SHOWN = 20

SCENE_VERSION = 1
SCENE_FILE = "scene.json"
PLANE = "support_plane"
"""Reserved name of the support plane when it is the parent of a relation."""

RELATION_KINDS = ("support", "contact")
RELATION_DETAILS = ("stack", "lean", "hang", "clamped", "contained", "edge")
RELATION_SOURCES = ("geometry", "user", "vlm")

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_\-]*$")


def slugify(text: str) -> str:
    """Lower-case slug usable as an object name (``"Coffee Mug"`` -> ``"coffee_mug"``).

    Runs of anything but a-z and 0-9 become one ``_``; the slug is cut to
    :data:`MAX_SLUG_LENGTH` characters (no trailing ``_``) and is ``object`` when nothing
    is left.
    """
    slug = re.sub(r"[^a-z0-9]+", "_", text.strip().lower()).strip("_")
    return slug[:MAX_SLUG_LENGTH].rstrip("_") or "object"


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


# ----------------------------------------------------------------------------- field checks
# Each check takes a value read from scene.json and its JSON path (``objects[3].mass``),
# returns the value as the data model holds it, and raises _FieldError naming the path.

_MISSING: Any = object()
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = 48
_REPR.maxlist = _REPR.maxtuple = 6
_REPR.maxdict = 4
_REPR.maxlevel = 3


class _FieldError(SceneFormatError):
    """A field of ``scene.json`` is invalid; :func:`load` puts the file name in front."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}" if field else problem)


def _show(value: Any) -> str:
    """A short one-line rendering of a JSON value (strings escaped, long values cut)."""
    return _REPR.repr(value)


def _show_path(path: str | Path) -> str:
    """A file path for a one-line message (quoted and escaped when it holds control characters)."""
    text = str(path)
    return text if text.isprintable() else repr(text)


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _key(where: str, key: str | int) -> str:
    """The JSON path of ``key`` inside ``where`` (``objects[3]`` + ``mass``)."""
    if isinstance(key, int):
        return f"{where}[{key}]"
    if _KEY_RE.match(key):
        return f"{where}.{key}" if where else key
    return f"{where}[{_show(key)}]"


def _get(d: dict[str, Any], key: str, where: str, default: Any = _MISSING) -> tuple[Any, str]:
    """``(d[key], its JSON path)``; ``default`` when absent, an error when there is none."""
    path = _key(where, key)
    if key in d:
        return d[key], path
    if default is _MISSING:
        raise _FieldError(path, "missing (a required field)")
    return default, path


def _is_number(value: Any) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _field_number(
    value: Any, field: str, *, positive: bool = False, low: float | None = None, high: float | None = None
) -> float:
    """A finite number (``positive``: > 0; ``low``/``high``: inclusive bounds)."""
    if not _is_number(value):
        raise _FieldError(field, f"expected a finite number, got {_show(value)}")
    x = float(value)
    if positive and not x > 0:
        raise _FieldError(field, f"expected a number > 0, got {_show(value)}")
    if low is not None and x < low:
        bound = f"from {low:g} to {high:g}" if high is not None else f">= {low:g}"
        raise _FieldError(field, f"expected a number {bound}, got {_show(value)}")
    if high is not None and x > high:
        bound = f"from {low:g} to {high:g}" if low is not None else f"<= {high:g}"
        raise _FieldError(field, f"expected a number {bound}, got {_show(value)}")
    return x


def _field_optional_number(value: Any, field: str, *, positive: bool = False) -> float | None:
    return None if value is None else _field_number(value, field, positive=positive)


def _field_int(value: Any, field: str, low: int, high: int) -> int:
    """An integer (not a bool, not ``3.0``) from ``low`` to ``high``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise _FieldError(field, f"expected an integer, got {_show(value)}")
    if not low <= value <= high:
        raise _FieldError(field, f"expected an integer from {low} to {high}, got {_show(value)}")
    return int(value)


def _field_str(value: Any, field: str) -> str:
    if not isinstance(value, str):
        raise _FieldError(field, f"expected a string, got {_show(value)}")
    return value


def _field_choice(value: Any, field: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise _FieldError(field, f"expected one of {', '.join(choices)}, got {_show(value)}")
    return value


def _field_dict(value: Any, field: str, what: str = "an object") -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _FieldError(field, f"expected {what}, got {_show(value)}")
    return value


def _field_list(value: Any, field: str, what: str = "a list") -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise _FieldError(field, f"expected {what}, got {_show(value)}")
    return list(value)


def _field_vector(value: Any, field: str, n: int) -> tuple[float, ...]:
    """``n`` finite numbers."""
    if not isinstance(value, (list, tuple)) or len(value) != n or not all(_is_number(v) for v in value):
        raise _FieldError(field, f"expected {n} finite numbers, got {_show(value)}")
    return tuple(float(v) for v in value)


def _field_matrix(value: Any, field: str, rows: int, cols: int) -> np.ndarray:
    """A ``rows`` x ``cols`` matrix of finite numbers, as a list of rows."""
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == rows
        and all(
            isinstance(r, (list, tuple)) and len(r) == cols and all(_is_number(v) for v in r) for r in value
        )
    )
    if not ok:
        raise _FieldError(
            field,
            f"expected a {rows}x{cols} matrix ({rows} lists of {cols} finite numbers), got {_show(value)}",
        )
    return np.array([[float(v) for v in r] for r in value])


def _field_transform(value: Any, field: str) -> np.ndarray:
    """A rigid 4x4 transform (orthonormal rotation with det +1, last row ``0 0 0 1``)."""
    m = _field_matrix(value, field, 4, 4)
    with np.errstate(all="ignore"):
        rigid = bool(is_rigid(m, tol=RIGID_TOL))
    if not rigid:
        raise _FieldError(
            field, "expected a rigid transform (a rotation and a translation, no scale; last row 0 0 0 1)"
        )
    return m


def _field_name(value: Any, field: str) -> str:
    """An object name: a lower-case slug of at most :data:`MAX_NAME_LENGTH` characters."""
    valid = isinstance(value, str) and bool(_NAME_RE.match(value)) and len(value) <= MAX_NAME_LENGTH
    if not valid or value == PLANE:
        raise _FieldError(
            field,
            f"expected an object name (a lower-case slug of a-z, 0-9, _ or -, at most {MAX_NAME_LENGTH} "
            f"characters, not {PLANE!r}), got {_show(value)}",
        )
    return value


def _escape(root: Path, rel: str) -> str | None:
    """Why ``root / rel`` is not a file inside ``root`` (None when it is)."""
    if not rel:
        return "is empty"
    if "\x00" in rel:
        return "holds a NUL character"
    if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).anchor:
        return "is absolute; paths in scene.json are relative to the scene folder"
    depth = 0
    for part in re.split(r"[\\/]+", rel):
        depth += -1 if part == ".." else 0 if part in ("", ".") else 1
        if depth < 0:
            return "climbs out of the scene folder (..)"
    try:
        base = root.resolve()
        target = (root / rel).resolve()
    except (OSError, RuntimeError, ValueError) as e:
        return f"cannot be resolved ({_one_line(e)})"
    if not target.is_relative_to(base):
        return "leads outside the scene folder (through a symbolic link)"
    return None


def _inside(root: Path, rel: Any, field: str) -> Path:
    """``root / rel`` for a path field, refused unless a string that stays inside ``root``.

    Absolute paths, ``..`` that climbs above ``root`` and symbolic links resolving outside
    it are refused.
    """
    if not isinstance(rel, str):
        raise _FieldError(field, f"expected a path relative to the scene folder, got {_show(rel)}")
    problem = _escape(root, rel)
    if problem is not None:
        raise _FieldError(field, f"{_show(rel)} {problem}")
    return root / rel


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):  # a name too long for the file system, say
        return False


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
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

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
    def from_json(cls, d: Any, where: str = "camera") -> Camera:
        """The camera of a ``scene.json`` ``camera`` object, every field checked.

        Raises:
            SceneFormatError: A field is missing or invalid; the message starts with its
                JSON path (``camera.fx``), ``where`` being the path of ``d``.
        """
        d = _field_dict(d, where, "an object {width, height, fx, fy, cx, cy, world_from_camera}")
        return cls(
            width=_field_int(*_get(d, "width", where), 1, MAX_IMAGE_SIDE),
            height=_field_int(*_get(d, "height", where), 1, MAX_IMAGE_SIDE),
            fx=_field_number(*_get(d, "fx", where), positive=True),
            fy=_field_number(*_get(d, "fy", where), positive=True),
            cx=_field_number(*_get(d, "cx", where)),
            cy=_field_number(*_get(d, "cy", where)),
            world_from_camera=_field_transform(*_get(d, "world_from_camera", where, np.eye(4).tolist())),
            intrinsics_source=_field_str(*_get(d, "intrinsics_source", where, "file")),
        )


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
    def from_json(cls, d: Any, where: str = "support_plane") -> SupportPlane:
        """The plane of a ``scene.json`` ``support_plane`` object, every field checked.

        Raises:
            SceneFormatError: A field is invalid; the message starts with its JSON path.
        """
        d = _field_dict(d, where, "an object {normal, offset}")
        value, path = _get(d, "normal", where, [0.0, 0.0, 1.0])
        n = _field_vector(value, path, 3)
        if not any(n):
            raise _FieldError(path, f"expected a non-zero normal, got {_show(value)}")
        offset = _field_number(*_get(d, "offset", where, 0.0))
        return cls(normal=n, offset=offset)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Relation:
    """A physical relation between two objects (or an object and the support plane).

    Attributes:
        parent: The supporting object (or :data:`PLANE`); for ``contact`` either side.
        child: The supported object.
        kind: ``support`` (directed: parent holds child, parent static while child is
            corrected) or ``contact`` (both ways, both move).
        detail: The fine relation (docs/method.md): ``stack``, ``lean``, ``hang``,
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
    def from_json(cls, d: Any, where: str = "relation") -> Relation:
        """The relation of a ``scene.json`` ``relations`` entry, every field checked.

        Which names exist is the caller's check (:func:`load` does it).

        Raises:
            SceneFormatError: A field is missing or invalid; the message starts with its
                JSON path (``relations[2].kind``), ``where`` being the path of ``d``.
        """
        d = _field_dict(d, where, "an object {parent, child, kind, detail, source}")
        parent = _field_str(*_get(d, "parent", where))
        child, child_path = _get(d, "child", where)
        child = _field_str(child, child_path)
        kind, kind_path = _get(d, "kind", where, "support")
        kind = _field_choice(kind, kind_path, RELATION_KINDS)
        detail = _field_choice(*_get(d, "detail", where, "stack"), RELATION_DETAILS)
        source = _field_choice(*_get(d, "source", where, "geometry"), RELATION_SOURCES)
        if child == PLANE:
            raise _FieldError(child_path, f"the support plane ({PLANE!r}) cannot be a child")
        if parent == child:
            raise _FieldError(child_path, f"{child!r} cannot relate to itself")
        if kind == "contact" and parent == PLANE:
            raise _FieldError(kind_path, f"the support plane ({PLANE!r}) can only be a support parent")
        try:
            return cls(parent=parent, child=child, kind=kind, detail=detail, source=source)
        except SceneFormatError as e:  # the data model's own checks
            raise _FieldError(where, str(e)) from None


_OBJECT_KEYS = {
    "name", "label", "mask_id", "mesh", "collision", "urdf", "world_from_object",
    "initial_world_from_object", "mass", "density", "friction", "completion",
    "visible_points", "color", "center_of_mass", "inertia", "collision_method",
    "collision_fit", "texture",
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
            ``profile`` (built from its profile about a vertical axis, CoACD skipped),
            ``hull-fallback`` (CoACD failed) or empty before export.
        collision_fit: How closely the decomposition follows the mesh (filled by export;
            emptied when the mesh changes): ``tolerance_mm``, ``worst_excess_mm`` (the farthest a part stands outside the
            mesh), ``excess_share`` (of the parts' area beyond the tolerance) and
            ``coverage`` (of the mesh's surface within the tolerance of a part).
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
    collision_fit: dict[str, float] = field(default_factory=dict)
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
        if not _NAME_RE.match(self.name) or self.name == PLANE or len(self.name) > MAX_NAME_LENGTH:
            raise SceneFormatError(
                f"object name {_show(self.name)}: expected a lower-case slug (a-z, 0-9, _ or -) of at "
                f"most {MAX_NAME_LENGTH} characters, not {PLANE!r}"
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
        "collision_fit": dict(o.collision_fit),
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


def _load_mesh(path: Path, field: str = "mesh") -> trimesh.Trimesh:
    """The OBJ at ``path`` (listed as ``field`` in scene.json), refused when missing or corrupt."""
    where = f"(listed as {field} in scene.json)"
    if not _is_file(path):
        raise SceneFormatError(f"{_show_path(path)}: mesh file is missing {where}")
    try:
        mesh = trimesh.load(path, file_type="obj", force="mesh", process=False, maintain_order=True)
    except Exception as e:  # noqa: BLE001 - the OBJ parser can fail in many ways on a corrupt file
        raise SceneFormatError(
            f"{_show_path(path)}: not a readable OBJ mesh ({_one_line(e)}) {where}"
        ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneFormatError(f"{_show_path(path)}: not a triangle mesh {where}")
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if not np.all(np.isfinite(vertices)):
        raise SceneFormatError(f"{_show_path(path)}: has vertices that are not finite numbers {where}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise SceneFormatError(f"{_show_path(path)}: has faces naming vertices it does not have {where}")
    return mesh


def _scene_file(root: Path, name: str) -> Path | None:
    """``root / name`` (``photo.png``, ...) when present; refused when it leads outside ``root``."""
    path = root / name
    if not _is_file(path):
        return None
    problem = _escape(root, name)
    if problem is not None:
        raise SceneFormatError(f"{_show_path(path)}: {problem}")
    return path


def _read_image(path: Path, size: tuple[int, int] | None, rgb: bool) -> np.ndarray:
    """Decode the image at ``path`` (as RGB when ``rgb``), refusing another ``(width, height)``."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            if size is not None and image.size != size:
                raise SceneFormatError(
                    f"{_show_path(path)}: {image.size[0]}x{image.size[1]} pixels, but the camera in "
                    f"scene.json is {size[0]}x{size[1]}"
                )
            return np.asarray(image.convert("RGB") if rgb else image)
    except SceneFormatError:
        raise
    except Exception as e:  # noqa: BLE001 - a corrupt image can fail anywhere in the decoder
        raise SceneFormatError(f"{_show_path(path)}: not a readable image ({_one_line(e)})") from None


def _read_masks(path: Path, camera: Camera) -> np.ndarray:
    masks = _read_image(path, (camera.width, camera.height), rgb=False)
    if masks.ndim != 2 or masks.dtype.kind not in "ui":
        raise SceneFormatError(
            f"{_show_path(path)}: expected a single-channel integer image of instance ids, got "
            f"{masks.dtype} values in {masks.ndim} dimension(s)"
        )
    if masks.size and (int(masks.min()) < 0 or int(masks.max()) > MAX_MASK_ID):
        raise SceneFormatError(f"{_show_path(path)}: instance ids outside 0..{MAX_MASK_ID}")
    return masks.astype(np.uint16)


def _read_depth(path: Path, camera: Camera) -> np.ndarray:
    """``depth.npy``: a float array of the camera's shape, metres, NaN where missing."""
    expected = (camera.height, camera.width)
    try:
        with path.open("rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]}")
            if dtype.hasobject or dtype.kind != "f" or dtype.shape != ():
                raise SceneFormatError(
                    f"{_show_path(path)}: expected float depths in metres, got dtype {dtype}"
                )
            if tuple(shape) != expected:
                raise SceneFormatError(
                    f"{_show_path(path)}: expected shape {expected} (the camera's height x width), "
                    f"got {tuple(shape)}"
                )
            f.seek(0)
            depth = np.load(f, allow_pickle=False)
    except SceneFormatError:
        raise
    except Exception as e:  # noqa: BLE001 - a corrupt .npy can fail anywhere in the reader
        raise SceneFormatError(f"{_show_path(path)}: not a readable .npy array ({_one_line(e)})") from None
    depth = np.asarray(depth, dtype=np.float32)
    if np.any(np.isinf(depth)) or np.any(depth < 0):
        raise SceneFormatError(f"{_show_path(path)}: depths must be >= 0 metres, or NaN where missing")
    return depth


class _NotFinite:
    """Stands for a number :func:`read_json` refuses, to find where it is."""


def _bad_number_path(path: Path) -> str:
    """The JSON path of the first number :func:`read_json` refuses in ``path`` ("" if none)."""
    bad = _NotFinite()

    def floating(text: str) -> Any:
        return 0.0 if math.isfinite(float(text)) else bad

    def integer(text: str) -> Any:
        return bad if len(text.lstrip("-")) > MAX_INT_DIGITS else 0

    def find(value: Any, where: str) -> str | None:
        if value is bad:
            return where
        items: Any = ()
        if isinstance(value, dict):
            items = value.items()
        elif isinstance(value, list):
            items = enumerate(value)
        for k, v in items:
            found = find(v, _key(where, k))
            if found is not None:
                return found
        return None

    try:
        text = path.read_bytes().decode("utf-8-sig")
        doc = json.loads(text, parse_constant=lambda _name: bad, parse_float=floating, parse_int=integer)
        return find(doc, "") or ""
    except (OSError, ValueError, RecursionError):
        return ""


def _read_doc(path: Path) -> dict[str, Any]:
    try:
        doc = read_json(path)
    except JsonProblem as e:
        where = _bad_number_path(path)
        raise SceneFormatError(f"{_show_path(path)}: {where + ': ' if where else ''}{e}") from None
    except OSError as e:
        raise SceneFormatError(f"{_show_path(path)}: cannot be read ({e.strerror or _one_line(e)})") from None
    if not isinstance(doc, dict):
        raise SceneFormatError(
            f"{_show_path(path)}: expected a JSON object {{version, camera, objects, ...}}, got {_show(doc)}"
        )
    return doc


def _object_from_json(od: Any, where: str, root: Path) -> SceneObject:
    """One ``objects`` entry, every field checked, its meshes and texture read."""
    od = _field_dict(od, where, "an object {name, mesh, world_from_object, ...}")
    name = _field_name(*_get(od, "name", where))
    label = _field_str(*_get(od, "label", where, "object"))
    mask_id = _field_int(*_get(od, "mask_id", where, 0), 0, MAX_MASK_ID)
    world_value, world_path = _get(od, "world_from_object", where)
    world = _field_transform(world_value, world_path)
    initial = _field_transform(*_get(od, "initial_world_from_object", where, world_value))
    mass = _field_optional_number(*_get(od, "mass", where, None), positive=True)
    density = _field_number(*_get(od, "density", where, 500.0), positive=True)
    friction = _field_number(*_get(od, "friction", where, 0.8), low=0.0)
    com_value, com_path = _get(od, "center_of_mass", where, None)
    com = None if com_value is None else np.array(_field_vector(com_value, com_path, 3))
    inertia_value, inertia_path = _get(od, "inertia", where, None)
    inertia = None if inertia_value is None else _field_matrix(inertia_value, inertia_path, 3, 3)
    color_value, color_path = _get(od, "color", where, [0.7, 0.7, 0.7, 1.0])
    color = _field_vector(color_value, color_path, 4)
    for k, c in enumerate(color_value):
        _field_number(c, f"{color_path}[{k}]", low=0.0, high=1.0)
    completion = _field_str(*_get(od, "completion", where, ""))
    collision_method = _field_str(*_get(od, "collision_method", where, ""))
    fit_value, fit_path = _get(od, "collision_fit", where, {})
    collision_fit = {str(k): _field_number(v, f"{fit_path}.{k}")
                     for k, v in _field_dict(fit_value, fit_path).items()}
    visible_points = _field_int(*_get(od, "visible_points", where, 0), 0, MAX_COUNT)

    mesh_value, mesh_path = _get(od, "mesh", where)
    mesh_file = _inside(root, mesh_value, mesh_path)
    parts_value, parts_path = _get(od, "collision", where, [])
    part_files = [
        (_inside(root, p, f"{parts_path}[{k}]"), f"{parts_path}[{k}]")
        for k, p in enumerate(_field_list(parts_value, parts_path, "a list of paths"))
    ]
    if "urdf" in od:
        _inside(root, *_get(od, "urdf", where))
    texture_value, texture_path = _get(od, "texture", where, None)
    texture_file = None if texture_value in (None, "") else _inside(root, texture_value, texture_path)

    mesh = _load_mesh(mesh_file, mesh_path)
    collision = tuple(_load_mesh(f, p) for f, p in part_files)
    texture = None
    if texture_file is not None and _is_file(texture_file):
        texture = _read_image(texture_file, None, rgb=True)
    try:
        return SceneObject(
            name=name,
            label=label,
            mask_id=mask_id,
            mesh=mesh,
            world_from_object=world,
            initial_world_from_object=initial,
            collision=collision,
            collision_method=collision_method,
            collision_fit=collision_fit,
            mass=mass,
            density=density,
            friction=friction,
            center_of_mass=com,
            inertia=inertia,
            color=color,  # type: ignore[arg-type]
            completion=completion,
            visible_points=visible_points,
            texture=texture,
            extras={k: v for k, v in od.items() if k not in _OBJECT_KEYS},
        )
    except (SceneFormatError, ValueError) as e:  # the data model's own checks
        raise _FieldError(where, _one_line(e)) from None


def _files_from_json(value: Any, root: Path) -> dict[str, Any]:
    """``files``: format -> a path, or a list of paths, inside the scene folder."""
    files = _field_dict(value, "files", "an object {format: path or list of paths}")
    for key, paths in files.items():
        path = _key("files", key)
        if isinstance(paths, list):
            for k, p in enumerate(paths):
                _inside(root, p, f"{path}[{k}]")
        elif isinstance(paths, str):
            _inside(root, paths, path)
        else:
            raise _FieldError(path, f"expected a path or a list of paths, got {_show(paths)}")
    return {k: v for k, v in files.items() if k != "masks"}


def _unknown_name(name: str, names: list[str]) -> str:
    shown = ", ".join(names[:MAX_NAMES_SHOWN]) or "(none)"
    more = f" and {len(names) - MAX_NAMES_SHOWN} more" if len(names) > MAX_NAMES_SHOWN else ""
    return f"unknown object {_show(name)} (objects are: {shown}{more}; or {PLANE!r} as a parent)"


def _scene_from_doc(doc: dict[str, Any], root: Path) -> Scene:
    version = doc.get("version", _MISSING)
    if version is _MISSING:
        raise _FieldError("version", f"missing; this cast-sim reads scene.json version {SCENE_VERSION}")
    if isinstance(version, bool) or not isinstance(version, int) or version != SCENE_VERSION:
        raise _FieldError(
            "version",
            f"{_show(version)} is not supported; this cast-sim reads scene.json version {SCENE_VERSION}",
        )
    camera = Camera.from_json(*_get(doc, "camera", ""))
    gravity = _field_vector(*_get(doc, "gravity", "", [0.0, 0.0, -9.81]), 3)
    support_plane = SupportPlane.from_json(*_get(doc, "support_plane", "", {}))
    inputs = _field_dict(*_get(doc, "inputs", "", {}))
    files = _files_from_json(doc.get("files", {}), root)
    correction = _field_dict(*_get(doc, "correction", "", {}))
    validation = _field_dict(*_get(doc, "validation", "", {}))
    timings = _field_dict(*_get(doc, "timings", "", {}), "an object {stage: seconds}")
    for stage, seconds in timings.items():
        _field_number(seconds, _key("timings", stage))
    warnings = _field_list(*_get(doc, "warnings", "", []), "a list of strings")
    for k, w in enumerate(warnings):
        _field_str(w, f"warnings[{k}]")

    entries = _field_list(*_get(doc, "objects", "", []), "a list of objects")
    relation_entries = _field_list(*_get(doc, "relations", "", []), "a list of relations")
    relations = tuple(Relation.from_json(r, f"relations[{i}]") for i, r in enumerate(relation_entries))
    # Names first, so that a wrong name is reported before any mesh is read.
    seen: dict[str, int] = {}
    for i, od in enumerate(entries):
        od = _field_dict(od, f"objects[{i}]", "an object {name, mesh, world_from_object, ...}")
        name = _field_name(*_get(od, "name", f"objects[{i}]"))
        if name in seen:
            raise _FieldError(f"objects[{i}].name", f"{name!r} is already the name of objects[{seen[name]}]")
        seen[name] = i
    names = list(seen)
    for i, r in enumerate(relations):
        if r.parent != PLANE and r.parent not in seen:
            raise _FieldError(f"relations[{i}].parent", _unknown_name(r.parent, names))
        if r.child not in seen:
            raise _FieldError(f"relations[{i}].child", _unknown_name(r.child, names))

    photo = masks = depth = None
    if (found := _scene_file(root, "photo.png")) is not None:
        photo = _read_image(found, (camera.width, camera.height), rgb=True)
    if (found := _scene_file(root, "masks.png")) is not None:
        masks = _read_masks(found, camera)
    if (found := _scene_file(root, "depth.npy")) is not None:
        depth = _read_depth(found, camera)
    objects = tuple(_object_from_json(od, f"objects[{i}]", root) for i, od in enumerate(entries))
    try:
        return Scene(
            camera=camera,
            objects=objects,
            relations=relations,
            support_plane=support_plane,
            gravity=gravity,  # type: ignore[arg-type]
            photo=photo,
            masks=masks,
            depth=depth,
            inputs=dict(inputs),
            files=files,
            correction=dict(correction),
            validation=dict(validation),
            timings=dict(timings),
            warnings=tuple(warnings),
            extras={k: v for k, v in doc.items() if k not in _TOP_KEYS},
        )
    except (SceneFormatError, ValueError) as e:  # the data model's own checks
        raise _FieldError("objects", _one_line(e)) from None


def load(scene_dir: str | Path) -> Scene:
    """Read a scene folder written by :func:`save`, checking every field and file.

    Unknown fields (from a newer cast-sim of the same version) are kept in ``extras`` and
    written back by :func:`save`; another ``version`` is rejected. Every path in
    ``scene.json`` must be relative and stay inside the scene folder (symbolic links
    included).

    Raises:
        SceneFormatError: ``scene.json``, or a file of the folder, is missing, unreadable
            or malformed. The message is one line naming the file and, for a field of
            ``scene.json``, its JSON path
            (``out/s/scene.json: objects[3].mass: expected a number > 0, got -1``).
    """
    root = Path(scene_dir)
    try:
        path = root / SCENE_FILE if root.is_dir() else root
    except (OSError, ValueError):
        path = root
    root = path.parent
    if not _is_file(path):
        raise SceneFormatError(
            f"{_show_path(path)}: no scene.json here (expected a folder written by cast-sim)"
        )
    doc = _read_doc(path)
    try:
        return _scene_from_doc(doc, root)
    except _FieldError as e:
        raise SceneFormatError(f"{_show_path(path)}: {e}") from None


OBJECT_FILE_FIELDS = ("mesh", "urdf", "texture")
"""The fields of an ``objects`` entry that name one file of the folder (``collision`` names
a list of them)."""


def listed_files(scene_dir: str | Path) -> dict[str, str]:
    """The files ``scene.json`` lists, by where it lists them, without reading any of them:
    ``{"files.mjcf": "scene.xml", "objects.mug_0.mesh": "objects/mug_0/mesh.obj",
    "objects.mug_0.collision[0]": ..., ...}``. Entries that are not non-empty strings are left
    out; a present file is not checked (see :func:`load` for that).

    Raises:
        SceneFormatError: ``scene.json`` is missing, unreadable or not a JSON object.
    """
    path = Path(scene_dir) / SCENE_FILE
    if not _is_file(path):
        raise SceneFormatError(f"{_show_path(path)}: no scene.json here (expected a folder written by cast-sim)")
    doc = _read_doc(path)
    listed: dict[str, Any] = {}
    files = doc.get("files")
    if isinstance(files, dict):
        listed.update({f"files.{key}": value for key, value in files.items()})
    for k, o in enumerate(doc.get("objects") if isinstance(doc.get("objects"), list) else []):
        if not isinstance(o, dict):
            continue
        name = o.get("name") if isinstance(o.get("name"), str) else str(k)
        listed.update({f"objects.{name}.{key}": o.get(key) for key in OBJECT_FILE_FIELDS})
        parts = o.get("collision") if isinstance(o.get("collision"), list) else []
        listed.update({f"objects.{name}.collision[{i}]": p for i, p in enumerate(parts)})
    return {where: p for where, p in listed.items() if isinstance(p, str) and p}
