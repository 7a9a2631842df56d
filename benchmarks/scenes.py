"""Procedural tabletop scenes with exact ground truth, settled and rendered in MuJoCo.

A scene is 3 to 7 household objects (:mod:`benchmarks.shapes`, each a set of convex
pieces) placed without overlap on a textured table, some stacked, some inside another
(fruit in a bowl), some leaning on another (a book against a box) and some pushed
against each other as clutter is, settled in MuJoCo until at rest (that resting state
is the ground truth), then rendered from a random camera with MuJoCo's offscreen
renderer: RGB, metric depth, instance masks. Everything is deterministic from the seed.

Some units are hard cases (:data:`benchmarks.shapes.HARD_UNITS`: a support hidden under
what it holds, colour-similar stacks, containers with contents, tapered bodies, shipped
free-form meshes), drawn from a stream of their own so that a scene without one is the
scene its seed gave before they existed. The camera knobs (image size, field of view,
elevation, distance, principal point) are what the benchmark's splits vary
(:mod:`benchmarks.splits`).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from shapely import MultiPoint, Polygon  # noqa: E402
from shapely.affinity import translate  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

from benchmarks import shapes  # noqa: E402
from cast_sim.errors import CastSimError  # noqa: E402
from cast_sim.geometry import PIXEL_CENTER  # pixel (u, v) is centred at (u + 0.5, v + 0.5)

log = logging.getLogger(__name__)

# MuJoCo's camera looks along its -z axis with y up; OpenCV looks along +z with y down.
# Right-multiplying a MuJoCo camera pose by this gives the OpenCV pose (same centre).
MUJOCO_FROM_OPENCV_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])

class SceneGenerationError(CastSimError):
    """No valid scene could be generated for a seed within the allowed attempts."""


@dataclass(frozen=True)
class SceneOptions:
    """How to generate a benchmark scene."""

    width: int = 640
    """Image width in pixels."""
    height: int = 480
    """Image height in pixels."""
    fovy_deg: float = 45.0
    """Vertical field of view of the camera, degrees."""
    min_objects: int = 3
    """Fewest objects in a scene (a stack counts as two)."""
    max_objects: int = 7
    """Most objects in a scene (a stack counts as two)."""
    stack_probability: float = 0.5
    """Chance that each placement unit is a stack rather than a single object."""
    touch_probability: float = 0.5
    """Chance that each placement unit after the first is put against one already placed
    (``touch_gap`` apart, as clutter on a real table touches) instead of ``clearance`` from all."""
    contained_probability: float = 0.2
    """Chance that a unit drawn as a stack is instead an object inside a container (fruit in a
    bowl). Drawn from a stream of its own, so scenes without one are as they were."""
    lean_probability: float = 0.3
    """Chance that a unit drawn as a stack is instead an object leaning on another (a book
    against a box), from the same separate stream."""
    lean_deg: tuple[float, float] = (22.0, 38.0)
    """Range of a leaning object's tilt from upright, degrees (raised where its own base
    would hold it upright: its centre of mass must lie beyond the edge it pivots on)."""
    touch_gap: tuple[float, float] = (0.0005, 0.002)
    """Range of the horizontal gap between the footprints of touching units, metres (settling
    closes or keeps it; placing them overlapping would make MuJoCo throw them apart)."""
    clearance: float = 0.012
    """Least gap between the footprint circles of units that are not put against each other, metres."""
    hard_probability: float = 0.0
    """Chance that each placement unit is instead a hard case (:data:`shapes.HARD_UNITS`), drawn
    from a stream of its own (class first, then unit), so scenes without one are as they were.
    Off by default, which keeps every scene of a seed as it was; the benchmark's splits turn
    it on (``benchmarks.splits.HARD_PROBABILITY``)."""
    hard_units: tuple[str, ...] = ()
    """Names of the hard units to draw from; empty draws from all of them."""
    elevation_deg: tuple[float, float] = (25.0, 60.0)
    """Range of the camera elevation above the table, degrees."""
    distance_scale: tuple[float, float] = (0.85, 1.05)
    """Range of the camera distance, as a multiple of the distance at which the objects'
    bounding sphere just fills the narrower field of view."""
    principal_offset: float = 0.0
    """Largest shift of the principal point from the image centre, as a fraction of the image
    width and height (drawn per camera); 0 keeps it centred and draws nothing."""
    table_half_size: float = 1.5
    """Half the side of the square table top, metres."""
    settle_max_s: float = 4.0
    """Longest settling simulation before the scene is rejected as still moving, seconds."""
    rest_speed: float = 2e-3
    """Every body slower than this (m/s, and rad/s x 0.05 m) counts as at rest."""
    min_visible_pixels: int = 150
    """Each object must show at least this many pixels, or another camera is drawn."""
    max_attempts: int = 8
    """Layouts (and cameras per layout) tried before giving up on a seed."""
    timestep: float = 0.002
    """MuJoCo timestep of the settling simulation, seconds."""


@dataclass(frozen=True)
class GTObject:
    """One ground-truth object.

    Attributes:
        name: Unique slug (``mug_2``), the suffix being ``mask_id``.
        label: Shape family (``mug``).
        mask_id: Id in the instance masks.
        mesh: Visual mesh (union of the pieces) in the object frame.
        pieces: Convex collision pieces in the object frame.
        world_from_object: Pose at rest.
        rgba: Colour used in the rendering.
        density: Density used in the settling simulation, kg/m^3.
        visible_pixels: How many pixels of the mask show it.
        unit: Name of the placement unit it belongs to (``single``, a key of ``shapes.STACKS``,
            ``CONTAINED``, ``LEANS`` or ``HARD_UNITS``).
    """

    name: str
    label: str
    mask_id: int
    mesh: trimesh.Trimesh
    pieces: tuple[trimesh.Trimesh, ...]
    world_from_object: np.ndarray
    rgba: tuple[float, float, float, float]
    density: float
    visible_pixels: int = 0
    unit: str = ""


@dataclass(frozen=True)
class GTScene:
    """A rendered scene with its ground truth.

    Attributes:
        seed: The seed it was generated from.
        rgb: H x W x 3 uint8.
        depth: H x W float32 metric depth along the OpenCV camera z axis; NaN = no hit.
        masks: H x W uint16 instance ids (0 = table/background).
        intrinsics: ``{fx, fy, cx, cy, width, height}`` (OpenCV, pixel centres at integers).
        world_from_camera: 4x4 OpenCV camera pose in the MuJoCo world (z up, table at z = 0).
        objects: The objects, ``mask_id`` = index + 1.
        relations: As built (before settling): ``{"parent", "child", "kind": "support", "detail":
            "stack"}`` for each stack and ``{..., "kind": "contact", "detail": "touching"}`` for each
            unit put against another (its bottom objects).
        settle_time: Simulated seconds until everything was at rest.
        attempts: Layouts tried.
        timings: Wall seconds per phase (build, settle, render).
    """

    seed: int
    rgb: np.ndarray
    depth: np.ndarray
    masks: np.ndarray
    intrinsics: dict[str, float]
    world_from_camera: np.ndarray
    objects: tuple[GTObject, ...]
    relations: tuple[dict[str, str], ...] = ()
    settle_time: float = 0.0
    attempts: int = 1
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        k = self.intrinsics
        return np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])

    def camera_from_object(self, obj: GTObject) -> np.ndarray:
        return np.linalg.inv(self.world_from_camera) @ obj.world_from_object


# ------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class _Placed:
    shape: shapes.Shape
    world_from_object: np.ndarray
    parent: int | None  # index of the object holding it (a stack, a container, what it leans on)
    detail: str = "stack"  # how the parent holds it: "stack", "contained" or "lean"
    colour_of: int | None = None  # index of the object whose colour it nearly takes
    unit: str = ""  # name of its placement unit


@dataclass(frozen=True)
class _Unit:
    shapes: tuple[shapes.Shape, ...]  # bottom first
    detail: str = "stack"  # how the bottom holds the second shape (unused for a single)
    name: str = "single"
    held: tuple[shapes.Held, ...] = ()  # a hard unit's placement of shapes[1:] on shapes[0]
    similar_colour: bool = False


def _yaw(theta: float, xyz: tuple[float, float, float]) -> np.ndarray:
    m = trimesh.transformations.rotation_matrix(theta, [0, 0, 1])
    m[:3, 3] = xyz
    return m


def _footprint(shape: shapes.Shape, world_from_object: np.ndarray) -> Polygon:
    """Convex outline of a shape on the table (conservative for concave shapes)."""
    v = np.concatenate([p.vertices for p in shape.pieces])
    xy = v @ world_from_object[:3, :3].T[:, :2] + world_from_object[:2, 3]
    return MultiPoint(xy).convex_hull


def _against(rng: np.random.Generator, unit: list[_Placed], anchor: Polygon, others: list[Polygon],
             opts: SceneOptions) -> np.ndarray | None:
    """A shift putting ``unit`` (laid out around the origin) ``touch_gap`` from ``anchor``.

    The unit slides in from a random direction until its outline is the drawn gap away;
    None when it would then come closer than the least touch gap to any other unit.
    """
    outline = unary_union([_footprint(p.shape, p.world_from_object) for p in unit]).convex_hull
    gap = float(rng.uniform(*opts.touch_gap))
    theta = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(theta), np.sin(theta)])
    centre = np.asarray(anchor.centroid.coords[0])
    far = np.sqrt(anchor.area) + np.sqrt(outline.area) + 1.0

    def distance(t: float) -> float:
        x, y = centre + t * direction
        return float(translate(outline, x, y).distance(anchor))

    lo, hi = 0.0, far
    # Two convex outlines separate monotonically along a ray from inside one of them.
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if distance(mid) >= gap else (mid, hi)
    shift = centre + hi * direction
    moved = translate(outline, *shift)
    if any(moved.distance(o) < opts.touch_gap[0] for o in others):
        return None
    return shift


def _unit_members(rng: np.random.Generator, unit: _Unit, first: int, opts: SceneOptions) -> list[_Placed]:
    """A unit laid out around the origin: its bottom at a random yaw, a top offset on it.

    ``first`` is the index the bottom will have in the scene (the top's parent).
    """
    if unit.held:
        return _held_members(rng, unit, first)
    yaw = rng.uniform(0, 2 * np.pi)
    members = [_Placed(unit.shapes[0], _yaw(yaw, (0.0, 0.0, 0.002)), None, unit=unit.name)]
    if len(unit.shapes) == 1:
        return members
    bottom, top = unit.shapes
    if unit.detail == "lean":
        members.append(_Placed(top, _yaw(yaw, (0.0, 0.0, 0.0)) @ _leaning(rng, bottom, top, opts), first, "lean",
                               unit=unit.name))
        return members
    slack = max(0.0, bottom.support_radius - top.footprint_radius) * 0.5
    off = rng.uniform(-slack, slack, 2) if slack > 0 else np.zeros(2)
    z = 0.002 + float(bottom.support_height) + 0.003
    members.append(_Placed(top, _yaw(rng.uniform(0, 2 * np.pi), (off[0], off[1], z)), first, unit.detail,
                           unit=unit.name))
    return members


def _held_members(rng: np.random.Generator, unit: _Unit, first: int) -> list[_Placed]:
    """A hard unit laid out around the origin: its holder at a random yaw, each held object
    at its offset and yaw in the holder's frame, a few millimetres above the holder's support."""
    holder = unit.shapes[0]
    yaw = rng.uniform(0, 2 * np.pi)
    members = [_Placed(holder, _yaw(yaw, (0.0, 0.0, 0.002)), None, unit=unit.name)]
    z = 0.002 + float(holder.support_height) + 0.003
    c, s = np.cos(yaw), np.sin(yaw)
    for held in unit.held:
        theta = yaw + held.yaw if held.yaw is not None else rng.uniform(0, 2 * np.pi)
        x, y = c * held.xy[0] - s * held.xy[1], s * held.xy[0] + c * held.xy[1]
        members.append(_Placed(held.shape, _yaw(theta, (x, y, z)), first, unit.detail,
                               colour_of=first if unit.similar_colour else None, unit=unit.name))
    return members


def _hard_unit(hard: np.random.Generator, room: int, opts: SceneOptions) -> _Unit | None:
    """A hard unit of a class drawn uniformly, then a unit of that class with at most ``room``
    objects; None when the class has none that fits."""
    names = sorted(n for n in shapes.HARD_UNITS if not opts.hard_units or n in opts.hard_units)
    classes = [c for c in shapes.FAILURE_CLASSES if any(shapes.HARD_UNITS[n].failure_class == c for n in names)]
    if not classes:
        return None
    cls = classes[int(hard.integers(len(classes)))]
    fits = [n for n in names if shapes.HARD_UNITS[n].failure_class == cls and shapes.HARD_UNITS[n].objects <= room]
    if not fits:
        return None
    name = fits[int(hard.integers(len(fits)))]
    spec = shapes.HARD_UNITS[name]
    holder, held = spec.build(hard)
    return _Unit((holder, *(h.shape for h in held)), spec.detail, name, held, spec.similar_colour)


def _leaning(rng: np.random.Generator, wall: shapes.Shape, leaner: shapes.Shape, opts: SceneOptions) -> np.ndarray:
    """Pose (in the wall's frame) of a flat object stood on a long edge, leaning on the wall's +x face.

    The leaner's object frame is a lying box (x length, y width, z thickness); standing, its
    length runs along the face, its width rises tilted toward the wall and its thickness faces
    away. It pivots on its bottom edge nearest the wall, so it leans only if its centre of mass
    lies beyond that edge: tan(tilt) > thickness / width.
    """
    v = np.concatenate([p.vertices for p in leaner.pieces])
    width, thick = float(np.ptp(v[:, 1])), float(np.ptp(v[:, 2]))
    half_x = float(np.concatenate([p.vertices for p in wall.pieces])[:, 0].max())
    least = np.degrees(np.arctan2(thick, width)) + 8.0
    tilt = np.radians(rng.uniform(max(opts.lean_deg[0], least), max(opts.lean_deg[1], least + 6.0)))
    c, s = np.cos(tilt), np.sin(tilt)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([[0.0, 1.0, 0.0], [-s, 0.0, c], [c, 0.0, s]])  # object x, y, z in the wall frame
    world = v @ m[:3, :3].T
    # Its inner face meets the wall's face, or the wall's top edge when it stands taller.
    reach = s * min(width, float(wall.height) / c)
    m[:3, 3] = [half_x + 0.0015 + reach - world[:, 0].min() - s * width, 0.0, 0.002 - world[:, 2].min()]
    return m


def _layout(rng: np.random.Generator, kinds: np.random.Generator, hard: np.random.Generator,
            opts: SceneOptions) -> tuple[list[_Placed], list[tuple[int, int]]]:
    """Objects placed without overlap, a few millimetres above their support.

    ``kinds`` draws only whether a stack becomes a container or a lean, and ``hard``
    only whether a unit is a hard case and which (it also builds it), so that scenes
    with none of those are the same as before they were added.

    Returns:
        The placed objects and the (earlier, later) indices of bottom objects put against
        each other.
    """
    target = int(rng.integers(opts.min_objects, opts.max_objects + 1))
    units: list[_Unit] = []
    count = 0
    while count < target:
        if opts.hard_probability > 0 and hard.random() < opts.hard_probability:
            unit = _hard_unit(hard, target - count, opts)
            if unit is not None:
                units.append(unit)
                count += len(unit.shapes)
                continue
        if target - count >= 2 and rng.random() < opts.stack_probability:
            u = kinds.random()
            if u < opts.contained_probability:
                container, content = shapes.CONTAINED[min(shapes.CONTAINED)]  # one kind of each so far
                units.append(_Unit((shapes.SINGLES[container](rng), content(rng)), "contained", min(shapes.CONTAINED)))
                count += 2
                continue
            if u < opts.contained_probability + opts.lean_probability:
                wall, leaner = shapes.LEANS[min(shapes.LEANS)]
                units.append(_Unit((wall(rng), shapes.SINGLES[leaner](rng)), "lean", min(shapes.LEANS)))
                count += 2
                continue
            stack_name = str(rng.choice(sorted(shapes.STACKS)))
            bottom_name, top_name = shapes.STACKS[stack_name]
            bottom = shapes.SINGLES[bottom_name](rng)
            if top_name == "box":
                top = shapes.small_box(rng, bottom.support_radius)
            else:
                top = shapes.SINGLES[top_name](rng)
            if top.footprint_radius > bottom.support_radius * 1.2:
                continue
            units.append(_Unit((bottom, top), name=stack_name))
            count += 2
        else:
            units.append(_Unit((shapes.SINGLES[rng.choice(sorted(shapes.SINGLES))](rng),)))
            count += 1
    placed: list[_Placed] = []
    touching: list[tuple[int, int]] = []
    centres: list[tuple[np.ndarray, float]] = []
    outlines: list[tuple[int, Polygon]] = []  # (index of the unit's bottom in placed, outline)
    half = 0.10 + 0.035 * count
    for unit in units:
        radius = max(s.footprint_radius for s in unit.shapes)
        if unit.detail == "lean":  # the leaner stands beside its wall, not on its axis
            width = max(float(np.ptp(p.vertices[:, 1])) for p in unit.shapes[1].pieces)
            radius = unit.shapes[0].footprint_radius + width
        members: list[_Placed] | None = None
        xy = None
        if outlines and opts.touch_probability > 0 and rng.random() < opts.touch_probability:
            members = _unit_members(rng, unit, len(placed), opts)
            for _ in range(20):
                k = int(rng.integers(len(outlines)))
                shift = _against(rng, members, outlines[k][1], [o for j, (_, o) in enumerate(outlines) if j != k], opts)
                if shift is not None and np.abs(shift).max() < opts.table_half_size - 0.3:
                    xy = shift
                    touching.append((outlines[k][0], len(placed)))
                    break
        if xy is None:
            for _ in range(200):
                xy = rng.uniform(-half, half, 2)
                if all(np.linalg.norm(xy - c) > radius + r + opts.clearance for c, r in centres):
                    break
            else:
                half *= 1.15
                continue
            if members is None:
                members = _unit_members(rng, unit, len(placed), opts)
        centres.append((xy, radius))
        for m in members:
            pose = m.world_from_object.copy()
            pose[:2, 3] += xy
            placed.append(replace(m, world_from_object=pose))
        outlines.append((len(placed) - len(members), unary_union(
            [_footprint(p.shape, p.world_from_object) for p in placed[-len(members):]]).convex_hull))
    return placed, touching


# ------------------------------------------------------------------------- MuJoCo model


def _random_rgba(rng: np.random.Generator) -> tuple[float, float, float, float]:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(40, 220), rng.uniform(70, 235)]]], np.uint8)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0)


def _similar_colours(placed: list[_Placed], rgba: list[tuple[float, float, float, float]],
                     hard: np.random.Generator) -> list[tuple[float, float, float, float]]:
    """Each object with a ``colour_of`` gets that object's colour moved by at most
    :data:`shapes.SIMILAR_HSV_STEP` in hue, saturation and value."""
    out = list(rgba)
    for i, p in enumerate(placed):
        if p.colour_of is None:
            continue
        rgb = np.array([[rgba[p.colour_of][:3]]], np.float32)
        hsv = cv2.cvtColor((rgb * 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(float)
        step = np.array(shapes.SIMILAR_HSV_STEP)
        hsv[0, 0] = np.clip(hsv[0, 0] + hard.uniform(-step, step), 0, [179, 255, 255])
        moved = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0] / 255.0
        out[i] = (float(moved[0]), float(moved[1]), float(moved[2]), 1.0)
    return out


def _wood_texture(rng: np.random.Generator, size: int = 256) -> bytes:
    """A procedural wood-grain image: warped bands of two random browns.

    Integer frequencies keep it tileable, so the repeats on the table show no seam.
    """
    y, x = np.mgrid[0:size, 0:size] / size
    warp = sum(rng.uniform(0.005, 0.03) * np.sin(2 * np.pi * (int(rng.integers(1, 4)) * y + rng.uniform(0, 1)))
               for _ in range(3))
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * int(rng.integers(6, 16)) * (x + warp))
    grain = grain ** rng.uniform(1.0, 3.0)
    c1 = np.array(_random_rgba(rng)[:3]) * 0.6 + np.array([0.45, 0.3, 0.15]) * 0.4
    c2 = c1 * rng.uniform(0.5, 0.8)
    img = c1[None, None] * (1 - grain[..., None]) + c2[None, None] * grain[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).tobytes()


def _build_spec(placed: list[_Placed], rgba: list[tuple[float, ...]], densities: list[float],
                rng: np.random.Generator, opts: SceneOptions) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = "benchmark_scene"
    spec.option.timestep = opts.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth = opts.width
    spec.visual.global_.offheight = opts.height
    spec.visual.quality.shadowsize = 4096
    spec.visual.map.znear = 0.005
    spec.visual.map.zfar = 20.0
    spec.stat.extent = 1.0
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]

    tex = spec.add_texture(name="table", type=mujoco.mjtTexture.mjTEXTURE_2D)
    kind = rng.choice(["checker", "gradient", "flat", "wood", "wood"])
    c1, c2 = _random_rgba(rng)[:3], _random_rgba(rng)[:3]
    if kind == "wood":
        tex.width = tex.height = 256
        tex.nchannel = 3
        tex.data = _wood_texture(rng)
    else:
        tex.builtin = {"checker": mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                       "gradient": mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                       "flat": mujoco.mjtBuiltin.mjBUILTIN_FLAT}[kind]
        tex.width = tex.height = 256
        tex.rgb1, tex.rgb2 = c1, c2
    mat = spec.add_material(name="table")
    textures = [""] * int(mujoco.mjtTextureRole.mjNTEXROLE)
    textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = "table"
    mat.textures = textures
    repeat = float(rng.uniform(0.8, 1.6) if kind == "wood" else rng.uniform(2, 8))
    mat.texrepeat = [repeat, repeat]
    mat.texuniform = True
    mat.reflectance = 0.0

    world = spec.worldbody
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE,
                   size=[opts.table_half_size, opts.table_half_size, 0.01], material="table",
                   friction=[0.8, 0.005, 0.0001])
    azim = rng.uniform(0, 2 * np.pi)
    light_dir = np.array([np.cos(azim) * 0.5, np.sin(azim) * 0.5, -1.0])
    # A spot light high above: its shadow map covers the objects at full resolution,
    # which a directional light's clip box over the whole table does not.
    world.add_light(name="lamp", type=mujoco.mjtLightType.mjLIGHT_SPOT, castshadow=True,
                    pos=(-light_dir * 2.5).tolist(), dir=(light_dir / np.linalg.norm(light_dir)).tolist(),
                    cutoff=70.0, exponent=2.0, attenuation=[1.0, 0.0, 0.0],
                    diffuse=[0.75, 0.75, 0.75], ambient=[0.15, 0.15, 0.15], specular=[0.2, 0.2, 0.2])

    for i, p in enumerate(placed):
        body = world.add_body(name=f"obj{i}", pos=p.world_from_object[:3, 3].tolist())
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, p.world_from_object[:3, :3].flatten())
        body.quat = quat.tolist()
        body.add_freejoint()
        for k, piece in enumerate(p.shape.pieces):
            mesh = spec.add_mesh(name=f"obj{i}_p{k}")
            mesh.uservert = piece.vertices.astype(np.float32).flatten().tolist()
            mesh.userface = piece.faces.astype(np.int32).flatten().tolist()
            geom = body.add_geom(name=f"obj{i}_g{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"obj{i}_p{k}",
                                 rgba=list(rgba[i]), density=densities[i], friction=[0.8, 0.005, 0.0001])
            if p.shape.visual is not None:
                geom.group = HIDDEN_GROUP
        if p.shape.visual is not None:
            _add_visual(spec, body, f"obj{i}", p.shape.visual, rgba[i])
    return spec


HIDDEN_GROUP = 3
"""Geom group of collision pieces that stand in for a visual mesh: MuJoCo's default
visualisation options hide groups 3-5, so the renderer shows (and segments) only the mesh."""


def _add_visual(spec: mujoco.MjSpec, body: mujoco.MjsBody, name: str, visual: trimesh.Trimesh,
                rgba: tuple[float, ...]) -> None:
    """A mesh that is rendered but neither collides nor weighs (its pieces do both)."""
    mesh = spec.add_mesh(name=f"{name}_visual")
    mesh.uservert = visual.vertices.astype(np.float32).flatten().tolist()
    mesh.userface = visual.faces.astype(np.int32).flatten().tolist()
    body.add_geom(name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_visual",
                  rgba=list(rgba), contype=0, conaffinity=0, density=0.0, group=0)


def _still_leaning(placed: _Placed, world_from_object: np.ndarray, opts: SceneOptions) -> bool:
    """A leaner that settled still leaning (not fallen flat, not stood upright on its edge)."""
    tilt = np.degrees(np.arccos(np.clip(world_from_object[2, 1], -1.0, 1.0)))  # its width axis from vertical
    least = float(np.degrees(np.arccos(np.clip(placed.world_from_object[2, 1], -1.0, 1.0))))
    return least - 10.0 <= tilt <= max(opts.lean_deg[1], least) + 10.0


def _body_pose(data: mujoco.MjData, body_id: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = data.xmat[body_id].reshape(3, 3)
    m[:3, 3] = data.xpos[body_id]
    return m


def _settle(model: mujoco.MjModel, data: mujoco.MjData, opts: SceneOptions) -> float | None:
    """Step until every body is at rest; the simulated time, or None if it never rests."""
    check_every = max(1, int(0.05 / model.opt.timestep))
    steps = int(opts.settle_max_s / model.opt.timestep)
    # At rest means slow at every check over a 0.5 s window: a body balancing on an
    # edge is slow at first too, but not for long.
    calm_needed, calm = 10, 0
    for step in range(1, steps + 1):
        mujoco.mj_step(model, data)
        if step % check_every == 0:
            v = data.qvel.reshape(-1, 6)
            slow = np.all(np.linalg.norm(v[:, :3], axis=1) < opts.rest_speed) and np.all(
                np.linalg.norm(v[:, 3:], axis=1) * 0.05 < opts.rest_speed
            )
            calm = calm + 1 if slow else 0
            if calm >= calm_needed and data.time > 0.5:
                return float(data.time)
    return None


# ------------------------------------------------------------------------- camera


def _camera_pose(rng: np.random.Generator, meshes: list[trimesh.Trimesh],
                 opts: SceneOptions) -> np.ndarray:
    """OpenCV ``world_from_camera`` looking at the objects from a random direction."""
    pts = np.concatenate([m.vertices for m in meshes])
    lo, hi = pts.min(0), pts.max(0)
    target = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2)
    aspect = opts.width / opts.height
    half_fov = np.radians(opts.fovy_deg) / 2
    half_fov = min(half_fov, np.arctan(np.tan(half_fov) * aspect))
    dist = radius / np.sin(half_fov) * rng.uniform(*opts.distance_scale)
    el = np.radians(rng.uniform(*opts.elevation_deg))
    az = rng.uniform(0, 2 * np.pi)
    eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = eye
    return m


def _add_view_camera(spec: mujoco.MjSpec, rng: np.random.Generator, opts: SceneOptions) -> dict[str, float]:
    """The rendering camera, and its OpenCV intrinsics.

    A centred principal point keeps MuJoCo's ``fovy`` camera (and draws nothing); an
    offset one (up to ``opts.principal_offset`` of the image size) takes MuJoCo's
    intrinsic camera, whose ``principal_pixel`` (dx, dy) moves the image of the scene by
    (-dx, -dy) pixels: the OpenCV principal point is the image centre minus (dx, dy).
    """
    intr = intrinsics_from_fovy(opts.width, opts.height, opts.fovy_deg)
    if opts.principal_offset <= 0:
        spec.worldbody.add_camera(name="view", fovy=opts.fovy_deg)
        return intr
    dx, dy = rng.uniform(-opts.principal_offset, opts.principal_offset, 2) * [opts.width, opts.height]
    cam = spec.worldbody.add_camera(name="view")
    pitch = 1e-5  # metres per pixel of the virtual sensor; only the ratios in pixels matter
    cam.resolution = [opts.width, opts.height]
    cam.sensor_size = [opts.width * pitch, opts.height * pitch]
    cam.focal_pixel = [intr["fx"], intr["fy"]]
    cam.principal_pixel = [float(dx), float(dy)]
    return {**intr, "cx": opts.width / 2.0 - float(dx), "cy": opts.height / 2.0 - float(dy)}


def silhouette(scene: GTScene, obj: GTObject) -> np.ndarray:
    """H x W bool: the pixels the object would cover if nothing were in front of it."""
    mesh = obj.mesh.copy().apply_transform(scene.camera_from_object(obj))
    v = mesh.vertices
    uv = (v[:, :2] / v[:, 2:3]) * [scene.K[0, 0], scene.K[1, 1]] + [scene.K[0, 2], scene.K[1, 2]] - PIXEL_CENTER
    out = np.zeros(scene.masks.shape, np.uint8)
    # One triangle at a time: fillPoly's even-odd rule would leave overlaps of several empty.
    for tri in np.round(uv[mesh.faces] * 16).astype(np.int32):  # 4 fractional bits
        cv2.fillConvexPoly(out, tri, 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def visible_fraction(scene: GTScene, obj: GTObject) -> float:
    """Share of the object's silhouette that the camera sees (its mask over its silhouette)."""
    area = int(np.count_nonzero(silhouette(scene, obj)))
    return float(np.count_nonzero(scene.masks == obj.mask_id)) / area if area else 0.0


def intrinsics_from_fovy(width: int, height: int, fovy_deg: float) -> dict[str, float]:
    """Pinhole intrinsics of a MuJoCo camera (square pixels, centred principal point).

    cast-sim puts the centre of pixel ``(u, v)`` at ``(u + 0.5, v + 0.5)``
    (``cast_sim.geometry.PIXEL_CENTER``), so the image centre is ``width / 2``.
    """
    fy = (height / 2.0) / np.tan(np.radians(fovy_deg) / 2.0)
    return {"fx": float(fy), "fy": float(fy), "cx": width / 2.0, "cy": height / 2.0,
            "width": int(width), "height": int(height)}


def _render(model: mujoco.MjModel, data: mujoco.MjData, body_of_object: dict[int, int],
            opts: SceneOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    renderer = mujoco.Renderer(model, opts.height, opts.width)
    try:
        renderer.update_scene(data, camera="view")
        rgb = renderer.render().copy()
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera="view")
        depth = renderer.render().astype(np.float32).copy()
        renderer.disable_depth_rendering()
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="view")
        seg = renderer.render().copy()
        renderer.disable_segmentation_rendering()
    finally:
        renderer.close()
    # The renderer's depth is already metric distance along the view axis (verified by
    # the back-projection test); past the far plane nothing was hit.
    depth[depth >= model.vis.map.zfar * model.stat.extent * 0.999] = np.nan
    masks = np.zeros(seg.shape[:2], np.uint16)
    geom = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (seg[..., 0] >= 0)
    body = np.full(model.ngeom, -1)
    body[:] = model.geom_bodyid
    lut = np.zeros(model.nbody, np.uint16)
    for mask_id, body_id in body_of_object.items():
        lut[body_id] = mask_id
    masks[geom] = lut[body[seg[..., 0][geom]]]
    return rgb, depth, masks


# ------------------------------------------------------------------------- entry point


def generate_scene(seed: int, options: SceneOptions | None = None) -> GTScene:
    """Generate, settle and render one scene.

    Args:
        seed: Seed of everything random (layout, shapes, colours, texture, camera).
        options: Generation options.

    Returns:
        The rendered scene with its ground truth.

    Raises:
        SceneGenerationError: No layout settled (or no camera saw every object) within
            ``options.max_attempts``.
    """
    import time

    opts = options or SceneOptions()
    rng = np.random.default_rng(seed)
    kinds = np.random.default_rng([seed, 1])
    hard = np.random.default_rng([seed, 2])
    timings = {"build": 0.0, "settle": 0.0, "render": 0.0}
    for attempt in range(1, opts.max_attempts + 1):
        t0 = time.perf_counter()
        placed, touching = _layout(rng, kinds, hard, opts)
        rgba = _similar_colours(placed, [_random_rgba(rng) for _ in placed], hard)
        densities = [float(rng.uniform(400, 900)) for _ in placed]
        spec = _build_spec(placed, rgba, densities, rng, opts)
        intr = _add_view_camera(spec, rng, opts)
        model = spec.compile()
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        t1 = time.perf_counter()
        settle_time = _settle(model, data, opts)
        t2 = time.perf_counter()
        timings["build"] += t1 - t0
        timings["settle"] += t2 - t1
        body_ids = [model.body(f"obj{i}").id for i in range(len(placed))]
        poses = [_body_pose(data, b) for b in body_ids]
        if settle_time is None:
            log.info("seed %d attempt %d: still moving after %.1f s", seed, attempt, opts.settle_max_s)
            continue
        fell = [i for i, m in enumerate(poses) if m[2, 3] < -0.01 or np.abs(m[:2, 3]).max() > opts.table_half_size]
        lost = [i for i, p in enumerate(placed) if p.parent is not None and (
            poses[i][2, 3] < 0.004 if p.detail != "lean" else not _still_leaning(p, poses[i], opts))]
        if fell or lost:
            log.info("seed %d attempt %d: objects fell (%s) or slid off their stack (%s)", seed, attempt, fell, lost)
            continue
        world_meshes = [p.shape.union().apply_transform(m) for p, m in zip(placed, poses)]
        for _ in range(opts.max_attempts):
            world_from_camera = _camera_pose(rng, world_meshes, opts)
            # OpenCV -> MuJoCo camera frame at the edge: MuJoCo looks along -z with y up.
            world_from_mjcam = world_from_camera @ MUJOCO_FROM_OPENCV_CAMERA
            cam_id = model.camera("view").id
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, world_from_mjcam[:3, :3].flatten())
            model.cam_pos[cam_id] = world_from_mjcam[:3, 3]
            model.cam_quat[cam_id] = quat
            mujoco.mj_forward(model, data)
            t3 = time.perf_counter()
            rgb, depth, masks = _render(model, data, {i + 1: b for i, b in enumerate(body_ids)}, opts)
            timings["render"] += time.perf_counter() - t3
            counts = np.bincount(masks.ravel(), minlength=len(placed) + 1)[1:]
            if counts.min() >= opts.min_visible_pixels:
                break
        else:
            log.info("seed %d attempt %d: no camera saw every object", seed, attempt)
            continue
        objects = []
        for i, p in enumerate(placed):
            mask_id = i + 1
            objects.append(GTObject(
                name=f"{p.shape.label}_{mask_id}", label=p.shape.label, mask_id=mask_id,
                mesh=world_meshes[i].copy().apply_transform(np.linalg.inv(poses[i])),
                pieces=p.shape.pieces, world_from_object=poses[i], rgba=rgba[i],
                density=densities[i], visible_pixels=int(counts[i]), unit=p.unit or "single",
            ))
        relations = tuple({"parent": objects[p.parent].name, "child": objects[i].name, "kind": "support",
                           "detail": p.detail} for i, p in enumerate(placed) if p.parent is not None) + tuple(
            {"parent": objects[a].name, "child": objects[b].name, "kind": "contact", "detail": "touching"}
            for a, b in touching)
        return GTScene(seed=seed, rgb=rgb, depth=depth, masks=masks, intrinsics=intr,
                       world_from_camera=world_from_camera, objects=tuple(objects), relations=relations,
                       settle_time=settle_time, attempts=attempt,
                       timings={k: round(v, 4) for k, v in timings.items()})
    raise SceneGenerationError(
        f"seed {seed}: no layout came to rest with every object visible in {opts.max_attempts} attempts; "
        "try another seed or raise SceneOptions.max_attempts"
    )


# ------------------------------------------------------------------------- files


def write_scene(scene: GTScene, out_dir: str | Path, *, pieces: bool = False) -> Path:
    """Write a scene as the inputs cast-sim takes plus its ground truth.

    Writes ``rgb.png``, ``depth.png`` (uint16 millimetres, 0 = missing), ``masks.png``
    (uint16 labels), ``intrinsics.json``, ``labels.json``, ``ground_truth.json`` and
    ``meshes/<name>.obj`` (object frame); with ``pieces`` also the convex collision
    pieces as ``meshes/<name>/piece_<k>.obj``.

    Args:
        scene: The scene.
        out_dir: Folder to write (created).
        pieces: Also write the convex pieces.

    Returns:
        The folder.
    """
    out = Path(out_dir)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "rgb.png"), cv2.cvtColor(scene.rgb, cv2.COLOR_RGB2BGR))
    depth_mm = np.nan_to_num(scene.depth * 1000.0, nan=0.0)
    cv2.imwrite(str(out / "depth.png"), np.clip(np.round(depth_mm), 0, 65535).astype(np.uint16))
    cv2.imwrite(str(out / "masks.png"), scene.masks.astype(np.uint16))
    (out / "intrinsics.json").write_text(json.dumps(scene.intrinsics, indent=2) + "\n")
    labels = {str(o.mask_id): o.label for o in scene.objects}
    (out / "labels.json").write_text(json.dumps(labels, indent=2) + "\n")
    objects: list[dict[str, Any]] = []
    for o in scene.objects:
        mesh_path = f"meshes/{o.name}.obj"
        o.mesh.export(out / mesh_path)
        entry: dict[str, Any] = {
            "name": o.name, "label": o.label, "mask_id": o.mask_id, "mesh": mesh_path,
            "world_from_object": np.round(o.world_from_object, 7).tolist(),
            "camera_from_object": np.round(scene.camera_from_object(o), 7).tolist(),
            "rgba": [round(c, 4) for c in o.rgba], "density": round(o.density, 2),
            "visible_pixels": o.visible_pixels,
        }
        if pieces:
            (out / "meshes" / o.name).mkdir(exist_ok=True)
            entry["pieces"] = []
            for k, piece in enumerate(o.pieces):
                rel = f"meshes/{o.name}/piece_{k}.obj"
                piece.export(out / rel)
                entry["pieces"].append(rel)
        objects.append(entry)
    gt = {
        "seed": scene.seed,
        "conventions": "metres; world z up with the table at z = 0; camera frame OpenCV "
                       "(x right, y down, z forward); object frame origin at the bottom centre, z up",
        "camera": {**scene.intrinsics, "world_from_camera": np.round(scene.world_from_camera, 7).tolist()},
        "objects": objects,
        "relations": list(scene.relations),
        "settle_time": scene.settle_time,
    }
    (out / "ground_truth.json").write_text(json.dumps(gt, indent=2) + "\n")
    return out


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:  # noqa: N803
    """Camera-frame points (N x 3) of the valid depth pixels (inside ``mask`` if given).

    Pixel centres at ``index + PIXEL_CENTER``, as everywhere in cast-sim.
    """
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0) & (True if mask is None else mask))
    z = depth[v, u].astype(float)
    x = (u + PIXEL_CENTER - K[0, 2]) * z / K[0, 0]
    y = (v + PIXEL_CENTER - K[1, 2]) * z / K[1, 1]
    return np.column_stack([x, y, z])
