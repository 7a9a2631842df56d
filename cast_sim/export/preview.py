"""``preview.png``: photo | reconstruction from the ``input`` camera | settled scene, annotated.

Panels, left to right, each titled in a banner along its top edge:

* ``photo``: the input photo with the mask-reprojection overlay: each object's input
  instance mask (``masks.png``, id = ``mask_id``) outlined in :data:`MASK_COLOUR`, the
  reconstruction's rendered silhouette outlined in :data:`SILHOUETTE_COLOUR` (resampled
  from MuJoCo's camera to the photo's, see :func:`render_to_photo`), and their IoU, at
  the panel's resolution, printed with the object's name.
* ``reconstruction``: MuJoCo's render of ``scene.xml`` at the exported poses, each object
  named at its projected centre.
* ``after settling (MuJoCo, N s)`` (when settled poses are given): the render at the
  MuJoCo-settled poses, each object named with its verdict per engine (green: stable, red:
  moved, with its drift); an object that moved in any engine is outlined in
  :data:`MOVED_COLOUR` (the outline of its segmentation mask in this render).

Rendered offscreen with MuJoCo from the written ``scene.xml``: EGL in this process, else
OSMesa in a child process (MuJoCo picks its GL backend once, at import); when neither
works the preview is skipped with a warning. The image is as tall as one panel and as wide
as the panels side by side: drawings overlay the panels, never add to the image size.
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")  # headless default; only effective before mujoco loads

import numpy as np

from cast_sim.export.mjcf import MJCF_FILE, quat_wxyz
from cast_sim.geometry import PIXEL_CENTER
from cast_sim.scene import Camera, Scene

log = logging.getLogger(__name__)

PREVIEW_FILE = "preview.png"

# ----------------------------------------------------------------------------- drawing
# Every size is in pixels of a panel; a panel has the photo's aspect ratio and is at most
# _PANEL_WIDTH wide. Colours are RGB; banner and label backgrounds are RGBA (translucent
# black, so they darken what is under them without changing its hue).

_PANEL_WIDTH = 480
"""Widest panel; a wider photo is shrunk to this width (the preview stays a few 100 kB)."""
_GAP = 4
"""White column between two panels."""
_GAP_COLOUR = (255, 255, 255)
_FONT_PER_HEIGHT = 1 / 28
"""Font size as a fraction of the panel height (13 px for a 360 px panel) ..."""
_FONT_MIN, _FONT_MAX = 8, 14
"""... clamped to this range."""
_MARGIN = 2
"""Padding between text and the edge of its banner or label background."""
_TEXT_STROKE = 1
"""Width of the black stroke around every glyph (legible on any background)."""
_BANNER = (0, 0, 0, 160)
"""Background of the title banner (top) and the legend banner (bottom) of a panel."""
_LABEL_BACKGROUND = (0, 0, 0, 110)
"""Background of an object's label."""
TEXT_COLOUR = (255, 255, 255)
"""Titles and object names."""
STABLE_COLOUR = (70, 230, 100)
"""An engine's verdict for an object that stayed put."""
MOVED_TEXT_COLOUR = (255, 110, 110)
"""An engine's verdict (and drift) for an object that moved."""
MOVED_COLOUR = (255, 0, 0)
"""Outline of an object that moved in any engine, in the settled panel. Drawn without
anti-aliasing, and no text is drawn in it, so its pixels are exactly this colour."""
MASK_COLOUR = (0, 230, 255)
"""Outline of an input instance mask on the photo panel."""
SILHOUETTE_COLOUR = (255, 0, 255)
"""Outline of the reconstruction's rendered silhouette on the photo panel."""
_OUTLINE_PER_WIDTH = 1 / 240
"""Outline thickness as a fraction of the panel width (2 px at 480), at least 1 px."""


class Verdict(NamedTuple):
    """One engine's judgement of one object (from the validation report)."""

    engine: str
    stable: bool
    translation_drift: float  # m
    rotation_drift_deg: float


# ----------------------------------------------------------------------------- rendering


def gl_intrinsics(gl_camera: Any, width: int, height: int) -> np.ndarray:
    """The 3x3 OpenCV intrinsics of a MuJoCo render of ``width`` x ``height`` pixels.

    Read from the ``mjvGLCamera`` the render used, so they hold however ``scene.xml``
    describes the camera (``fovy``, or focal length and principal point): MuJoCo's
    perspective frustum spans ``frustum_bottom..frustum_top`` at ``frustum_near`` and is
    as wide as the image's aspect, centred on ``frustum_center``; its pixels are square.
    """
    near, top, bottom = gl_camera.frustum_near, gl_camera.frustum_top, gl_camera.frustum_bottom
    f = near * height / (top - bottom)
    cx = width / 2.0 - gl_camera.frustum_center * f / near
    cy = top * height / (top - bottom)  # image rows grow downwards, GL y upwards
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def render_segmented(
    xml_path: Path, names: Sequence[str], qpos_sets: Sequence[np.ndarray], width: int, height: int
) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Render the model at each qpos from the ``input`` camera, colour and object ids.

    Args:
        xml_path: ``scene.xml``.
        names: The object names (body names of the MJCF); empty: no id images.
        qpos_sets: One qpos per render.
        width: Image width, pixels.
        height: Image height, pixels.

    Returns:
        ``(K, renders)``: the renders' 3x3 intrinsics (:func:`gl_intrinsics`) and per qpos
        ``(rgb, ids)``: H x W x 3 uint8, and H x W int32 holding the index in ``names`` of
        the object each pixel shows (-1: floor, background, or no ``names``).

    Raises:
        Exception: GL is unavailable (whatever MuJoCo raises).
    """
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(xml_path))
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    index = {name: k for k, name in enumerate(names)}
    body_object = np.array([index.get(model.body(b).name, -1) for b in range(model.nbody)])
    geom_object = body_object[model.geom_bodyid]
    K = np.eye(3)
    out = []
    with mujoco.Renderer(model, height, width) as renderer:
        for qpos in qpos_sets:
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera="input")
            K = gl_intrinsics(renderer.scene.camera[0], width, height)
            rgb = renderer.render().copy()
            ids = np.full((height, width), -1, np.int32)
            if names:
                renderer.enable_segmentation_rendering()
                renderer.update_scene(data, camera="input")
                seg = renderer.render()
                renderer.disable_segmentation_rendering()
                geom = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (seg[..., 0] >= 0)
                ids[geom] = geom_object[seg[..., 0][geom]]
            out.append((rgb, ids))
    return K, out


def render_views(xml_path: Path, qpos_sets: Sequence[np.ndarray], width: int, height: int) -> list[np.ndarray]:
    """Render the model at each qpos from the ``input`` camera (raises when GL is unavailable)."""
    return [rgb for rgb, _ in render_segmented(xml_path, (), qpos_sets, width, height)[1]]


def _render_in_child(
    xml_path: Path, names: Sequence[str], qpos_sets: Sequence[np.ndarray], width: int, height: int
) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    code = (
        "import pickle, sys; from cast_sim.export.preview import render_segmented; "
        "a = pickle.load(sys.stdin.buffer); sys.stdout.buffer.write(pickle.dumps(render_segmented(*a)))"
    )
    job = pickle.dumps((xml_path, list(names), list(qpos_sets), width, height))
    proc = subprocess.run(
        [sys.executable, "-c", code], input=job, capture_output=True, env=env, timeout=120, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr.decode(errors="replace").strip().splitlines()[-1:] or "osmesa failed")
    return pickle.loads(proc.stdout)


def _qpos(scene: Scene, poses: Mapping[str, np.ndarray]) -> np.ndarray:
    q: list[float] = []
    for o in scene.objects:
        t = np.asarray(poses.get(o.name, o.world_from_object), float)
        q += [*t[:3, 3].tolist(), *quat_wxyz(t[:3, :3])]
    return np.asarray(q)


# ----------------------------------------------------------------------------- geometry


def _panel_size(camera: Camera) -> tuple[int, int]:
    """``(width, height)`` of a panel: the photo's, shrunk to at most ``_PANEL_WIDTH`` wide."""
    width = min(_PANEL_WIDTH, camera.width)
    return width, max(1, round(camera.height * width / camera.width))  # same aspect keeps fovy exact


def photo_intrinsics(camera: Camera, width: int, height: int) -> np.ndarray:
    """The 3x3 intrinsics of the photo scaled to ``width`` x ``height`` (the photo panel)."""
    return np.diag([width / camera.width, height / camera.height, 1.0]) @ camera.K


def projected_centres(
    scene: Scene, poses: Mapping[str, np.ndarray], K: np.ndarray, width: int, height: int
) -> dict[str, tuple[int, int]]:
    """Object name -> pixel ``(col, row)`` of its bounding-box centre, for objects in front.

    A centre outside the image is clipped to its edge. ``poses`` overrides
    ``world_from_object`` by name.
    """
    from cast_sim.reconstruct.voxels import project

    names, points = [], []
    for o in scene.objects:
        t = np.asarray(poses.get(o.name, o.world_from_object), float)
        centre = np.asarray(o.mesh.bounds, float).mean(axis=0)
        names.append(o.name)
        points.append(t[:3, :3] @ centre + t[:3, 3])
    if not points:
        return {}
    rows, cols, z, _ = project(np.asarray(points), K, scene.camera.world_from_camera, width, height)
    return {n: (int(c), int(r)) for n, r, c, zz in zip(names, rows, cols, z, strict=True) if zz > 1e-9}


def render_to_photo(ids: np.ndarray, camera: Camera, render_K: np.ndarray) -> np.ndarray:
    """An id image of a MuJoCo render (intrinsics ``render_K``) resampled to the photo panel.

    The two differ where MuJoCo cannot reproduce the photo's camera (``fx != fy``; an
    off-centre principal point when ``scene.xml`` gives only ``fovy``); pixels that see
    outside the render are -1.
    """
    height, width = ids.shape
    photo = photo_intrinsics(camera, width, height)
    x = ((np.arange(width) + PIXEL_CENTER) - photo[0, 2]) / photo[0, 0]
    y = ((np.arange(height) + PIXEL_CENTER) - photo[1, 2]) / photo[1, 1]
    cols = np.floor(x * render_K[0, 0] + render_K[0, 2]).astype(int)
    rows = np.floor(y * render_K[1, 1] + render_K[1, 2]).astype(int)
    inside = (rows[:, None] >= 0) & (rows[:, None] < height) & (cols[None] >= 0) & (cols[None] < width)
    out = ids[np.clip(rows, 0, height - 1)[:, None], np.clip(cols, 0, width - 1)[None]]
    return np.where(inside, out, -1)


def resample_masks(masks: np.ndarray, width: int, height: int) -> np.ndarray:
    """Instance masks (H x W ids) at ``width`` x ``height``, nearest pixel centre."""
    rows = np.minimum(((np.arange(height) + PIXEL_CENTER) * masks.shape[0] / height).astype(int), masks.shape[0] - 1)
    cols = np.minimum(((np.arange(width) + PIXEL_CENTER) * masks.shape[1] / width).astype(int), masks.shape[1] - 1)
    return masks[rows[:, None], cols[None]]


def mask_ious(scene: Scene, masks: np.ndarray, silhouettes: np.ndarray) -> dict[str, float]:
    """Object name -> IoU of its input mask and its rendered silhouette, same geometry.

    Args:
        scene: The scene (each object's ``mask_id``; index k of ``silhouettes`` = object k).
        masks: Input instance ids at the panel resolution (:func:`resample_masks`).
        silhouettes: Object indices at the same resolution, in the photo's geometry
            (:func:`render_to_photo`), -1 elsewhere.

    Returns:
        The objects with a ``mask_id`` > 0 whose mask or silhouette is non-empty.
    """
    out = {}
    for k, o in enumerate(scene.objects):
        if o.mask_id <= 0:
            continue
        a, b = masks == o.mask_id, silhouettes == k
        union = int(np.count_nonzero(a | b))
        if union:
            out[o.name] = float(np.count_nonzero(a & b) / union)
    return out


def reprojection_ious(out_dir: Path, scene: Scene) -> dict[str, float]:
    """What the photo panel prints: per object, the IoU of its input mask and its silhouette.

    Renders the exported ``scene.xml`` at the scene's poses at the preview's resolution
    (raises when GL is unavailable); {} without masks.
    """
    if scene.masks is None:
        return {}
    width, height = _panel_size(scene.camera)
    K, ((_, ids),) = render_segmented(Path(out_dir) / MJCF_FILE, [o.name for o in scene.objects],
                                      [_qpos(scene, {})], width, height)
    silhouettes = render_to_photo(ids, scene.camera, K)
    return mask_ious(scene, resample_masks(scene.masks, width, height), silhouettes)


def _outline(mask: np.ndarray, thickness: int, outside: bool = False) -> np.ndarray:
    """A band ``thickness`` pixels wide along the edge of ``mask`` (4-neighbourhood).

    The band lies inside the mask, or just outside it when ``outside``: two outlines of
    the same shape, one of each kind, lie side by side instead of over each other.
    """
    grown = mask.copy()
    for _ in range(thickness):
        p = np.pad(grown, 1, constant_values=False)
        near = (p[:-2, 1:-1], p[2:, 1:-1], p[1:-1, :-2], p[1:-1, 2:])
        grown = grown | np.logical_or.reduce(near) if outside else grown & np.logical_and.reduce(near)
    return grown & ~mask if outside else mask & ~grown


# ----------------------------------------------------------------------------- verdicts


def _field(record: Any, key: str) -> Any:
    """``record[key]`` of a JSON record, ``record.key`` of a dataclass; None when absent."""
    return record.get(key) if isinstance(record, Mapping) else getattr(record, key, None)


def _engine_reports(validation: Any) -> Mapping[str, Any]:
    """Engine -> report of a ``StabilityReport`` or an engine -> report mapping."""
    engines = getattr(validation, "engines", validation)
    return engines if isinstance(engines, Mapping) else {}


def verdicts(validation: Any) -> dict[str, list[Verdict]]:
    """Object name -> one :class:`Verdict` per engine, in the report's engine order.

    Args:
        validation: Engine -> its report: an ``EngineReport`` or its JSON form (what
            ``scene.json`` ``validation`` and ``report.json`` hold); or a
            ``StabilityReport``. Malformed entries are skipped.
    """
    out: dict[str, list[Verdict]] = {}
    for engine, report in _engine_reports(validation).items():
        rows = _field(report, "objects")
        for row in rows if isinstance(rows, Sequence) else ():
            name, stable = _field(row, "name"), _field(row, "stable")
            try:
                drifts = float(_field(row, "translation_drift")), float(_field(row, "rotation_drift_deg"))
            except (TypeError, ValueError):
                continue
            if isinstance(name, str) and isinstance(stable, bool):
                out.setdefault(name, []).append(Verdict(str(engine), stable, *drifts))
    return out


def _tolerance_text(validation: Any) -> str:
    """``(> 10 mm or > 5°)``: the tolerances the objects were judged with ("" if unknown)."""
    for report in _engine_reports(validation).values():
        tol = _field(report, "tolerances")  # the JSON form
        if isinstance(tol, Mapping):
            t, r = tol.get("translation"), tol.get("rotation_deg")
        else:  # an EngineReport
            t, r = _field(report, "translation_tol"), _field(report, "rotation_tol_deg")
        if isinstance(t, (int, float)) and isinstance(r, (int, float)):
            return f"(> {t * 1000:g} mm or > {r:g}°)"
    return ""


def _drift_text(v: Verdict) -> str:
    if not (math.isfinite(v.translation_drift) and math.isfinite(v.rotation_drift_deg)):
        return "lost"
    mm = v.translation_drift * 1000
    return f"{mm:.{0 if mm >= 10 else 1}f} mm {v.rotation_drift_deg:.0f}°"


def verdict_segments(vs: Sequence[Verdict]) -> list[tuple[str, tuple[int, int, int]]]:
    """The coloured text of one object's verdicts: ``mujoco ok  pybullet moved 12 mm 31°``."""
    out = []
    for k, v in enumerate(vs):
        text = f"{v.engine} ok" if v.stable else f"{v.engine} moved {_drift_text(v)}"
        out.append(("  " * (k > 0) + text, STABLE_COLOUR if v.stable else MOVED_TEXT_COLOUR))
    return out


# ----------------------------------------------------------------------------- drawing

Segments = list[tuple[str, tuple[int, int, int]]]
"""One line of text in runs of one colour each."""
Box = tuple[int, int, int, int]
"""``(left, top, right, bottom)``, pixels, right and bottom exclusive."""


def _font(panel_height: int) -> Any:
    from PIL import ImageFont

    size = int(min(_FONT_MAX, max(_FONT_MIN, round(panel_height * _FONT_PER_HEIGHT))))
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError, ImportError):  # Pillow without FreeType: the bitmap font
        return ImageFont.load_default()


def _line_size(font: Any, line: Segments) -> tuple[int, int]:
    width = sum(font.getlength(t) for t, _ in line) + 2 * _TEXT_STROKE
    ascent, descent = font.getmetrics() if hasattr(font, "getmetrics") else (font.getbbox("Ag")[3], 0)
    return math.ceil(width), ascent + descent + 2 * _TEXT_STROKE


def _block_size(font: Any, lines: Sequence[Segments]) -> tuple[int, int]:
    """``(width, height)`` of a block of text lines with its margins."""
    sizes = [_line_size(font, line) for line in lines]
    return max(s[0] for s in sizes) + 2 * _MARGIN, sum(s[1] for s in sizes) + 2 * _MARGIN


def _draw_lines(image: Any, font: Any, x: int, y: int, lines: Sequence[Segments]) -> None:
    """Draw ``lines`` (their margins included) with the top-left corner at ``(x, y)``."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(image)
    top = y + _MARGIN
    for line in lines:
        left = float(x + _MARGIN + _TEXT_STROKE)
        for text, colour in line:
            draw.text((left, top + _TEXT_STROKE), text, font=font, fill=colour,
                      stroke_width=_TEXT_STROKE, stroke_fill=(0, 0, 0))
            left += font.getlength(text)
        top += _line_size(font, line)[1]


def _shade(image: Any, boxes: Sequence[Box], fill: tuple[int, int, int, int]) -> None:
    """Darken ``boxes`` of the RGBA ``image`` with the translucent ``fill`` (once where they overlap)."""
    from PIL import Image, ImageDraw

    shade = Image.new("RGBA", image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(shade)
    for box in boxes:
        draw.rectangle((box[0], box[1], box[2] - 1, box[3] - 1), fill=fill)
    image.alpha_composite(shade)


def _banner(image: Any, font: Any, line: Segments, bottom: bool = False) -> int:
    """A full-width banner with ``line`` along the top (or bottom) edge; returns its height."""
    h = _block_size(font, [line])[1]
    y = image.size[1] - h if bottom else 0
    _shade(image, [(0, y, image.size[0], y + h)], _BANNER)
    _draw_lines(image, font, 0, y, [line])
    return h


def _overlap(box: Box, placed: Sequence[Box]) -> int:
    """Pixels of ``box`` covered by the boxes ``placed`` (counted once per box)."""
    return sum(max(0, min(box[2], p[2]) - max(box[0], p[0])) * max(0, min(box[3], p[3]) - max(box[1], p[1]))
               for p in placed)


def _place_labels(font: Any, labels: Sequence[tuple[tuple[int, int], list[Segments]]],
                  width: int, height: int, top: int, bottom: int) -> list[Box]:
    """A box per label, centred on its anchor, inside ``top..bottom``, overlapping little.

    Labels are placed in the given order (the first ones sit on their anchors): a block
    that would overlap one already placed moves up or down by half its height at a time,
    to the nearest free spot, or where none is free to the one it overlaps least.
    """
    placed: list[Box] = []
    for (cx, cy), lines in labels:
        w, h = _block_size(font, lines)
        x = int(min(max(cx - w // 2, 0), max(width - w, 0)))
        step = max(1, h // 2)
        ys = [cy - h // 2 + sign * k * step for k in range(height // step + 1) for sign in (1, -1)]
        boxes = [(x, y, x + w, y + h) for y in (int(min(max(y, top), max(bottom - h, top))) for y in ys)]
        placed.append(min(boxes, key=lambda b: _overlap(b, placed)))  # min keeps the nearest of equals
    return placed


def _annotate(image: Any, font: Any, labels: Sequence[tuple[tuple[int, int], list[Segments]]],
              outlines: Sequence[tuple[np.ndarray, tuple[int, int, int]]], top: int, bottom: int) -> np.ndarray:
    """The RGB pixels of the titled RGBA ``image`` with its labels and outlines.

    Layers, bottom to top: label backgrounds, outlines (between the banners ``top`` and
    ``bottom``, exactly their colour), label text.
    """
    from PIL import Image

    boxes = _place_labels(font, labels, image.size[0], image.size[1], top, bottom)
    _shade(image, boxes, _LABEL_BACKGROUND)
    panel = np.asarray(image.convert("RGB")).copy()
    between = np.zeros(panel.shape[:2], bool)
    between[top:bottom] = True
    for mask, colour in outlines:
        panel[mask & between] = colour
    out = Image.fromarray(panel)
    for box, (_, lines) in zip(boxes, labels, strict=True):
        _draw_lines(out, font, box[0], box[1], lines)
    return np.asarray(out)


def _photo_panel(scene: Scene, photo: np.ndarray, silhouettes: np.ndarray, font: Any) -> np.ndarray:
    """The photo with input-mask and rendered-silhouette outlines and each object's IoU."""
    from PIL import Image

    height, width = silhouettes.shape
    thickness = max(1, round(width * _OUTLINE_PER_WIDTH))
    masks = None if scene.masks is None else resample_masks(scene.masks, width, height)
    ious = {} if masks is None else mask_ious(scene, masks, silhouettes)
    outlines = []
    for k, o in enumerate(scene.objects):
        outlines.append((_outline(silhouettes == k, thickness, outside=True), SILHOUETTE_COLOUR))
        if masks is not None and o.mask_id > 0:
            outlines.append((_outline(masks == o.mask_id, thickness), MASK_COLOUR))
    image = Image.fromarray(photo).convert("RGBA")
    top = _banner(image, font, [("photo", TEXT_COLOUR)])
    legend: Segments = [("reconstruction", SILHOUETTE_COLOUR)]
    if masks is not None:
        legend = [("input mask", MASK_COLOUR), (" vs ", TEXT_COLOUR), *legend, (" (IoU)", TEXT_COLOUR)]
    bottom = image.size[1] - _banner(image, font, legend, bottom=True)
    centres = projected_centres(scene, {}, photo_intrinsics(scene.camera, width, height), width, height)
    labels = []
    for o in scene.objects:
        if o.name in centres:
            line: Segments = [(o.name, TEXT_COLOUR)]
            if o.name in ious:
                line.append((f" IoU {ious[o.name]:.2f}", TEXT_COLOUR))
            labels.append((ious.get(o.name, 1.0), (centres[o.name], [line])))
    # The worst-aligned objects' labels are placed first, on their centres.
    ordered = [label for _, label in sorted(labels, key=lambda item: item[0])]
    return _annotate(image, font, ordered, outlines, top, bottom)


def _render_panel(scene: Scene, render_K: np.ndarray, rgb: np.ndarray, ids: np.ndarray,
                  font: Any, title: str, poses: Mapping[str, np.ndarray],
                  judged: Mapping[str, list[Verdict]] | None, tolerances: str) -> np.ndarray:
    """A MuJoCo render titled, its objects named (with verdicts and moved outlines when judged)."""
    from PIL import Image

    height, width = ids.shape
    thickness = max(1, round(width * _OUTLINE_PER_WIDTH))
    moved = {n for n, vs in (judged or {}).items() if any(not v.stable for v in vs)}
    outlines = [(_outline(ids == k, thickness), MOVED_COLOUR)
                for k, o in enumerate(scene.objects) if o.name in moved]
    image = Image.fromarray(rgb).convert("RGBA")
    top = _banner(image, font, [(title, TEXT_COLOUR)])
    bottom = image.size[1]
    if judged:
        legend: Segments = [("outlined", MOVED_TEXT_COLOUR), (f": moved {tolerances}", TEXT_COLOUR)]
        bottom -= _banner(image, font, legend if moved else [("every object stayed put", STABLE_COLOUR)],
                          bottom=True)
    centres = projected_centres(scene, poses, render_K, width, height)
    labels = []
    for o in scene.objects:
        if o.name in centres:
            lines: list[Segments] = [[(o.name, TEXT_COLOUR)]]
            if judged and o.name in judged:
                verdict = verdict_segments(judged[o.name])
                if _block_size(font, [verdict])[0] <= width:
                    lines.append(verdict)
                else:  # too wide for the panel: one engine per line
                    lines += [[(text.strip(), colour)] for text, colour in verdict]
            labels.append((o.name not in moved, (centres[o.name], lines)))
    # The moved objects' labels are placed first, on their centres.
    ordered = [label for _, label in sorted(labels, key=lambda item: item[0])]
    return _annotate(image, font, ordered, outlines, top, bottom)


def write_preview(
    out_dir: Path,
    scene: Scene,
    settled_world_from_object: dict[str, np.ndarray] | None = None,
    validation: Mapping[str, Any] | None = None,
) -> Path | None:
    """Write ``out_dir/preview.png`` side by side: photo, reconstruction, settled (when given).

    Args:
        out_dir: An exported scene folder (with ``scene.xml``).
        scene: The exported scene (object order = the MJCF's joint order).
        settled_world_from_object: Object name -> pose after settling in MuJoCo; adds the
            third panel.
        validation: Engine -> report of the run the settled poses come from (an
            ``EngineReport`` or its JSON form, see :func:`verdicts`); None:
            ``scene.validation``. Its verdicts annotate the settled panel; without settled
            poses it is not read.

    Returns:
        The preview's path, or None (with a logged warning) when it could not be rendered.
    """
    from PIL import Image

    out_dir = Path(out_dir)
    xml = out_dir / MJCF_FILE
    if not xml.is_file():
        log.warning("preview skipped: %s is missing (export the mjcf format)", xml)
        return None
    cam = scene.camera
    width, height = _panel_size(cam)
    names = [o.name for o in scene.objects]
    qpos_sets = [_qpos(scene, {})]
    if settled_world_from_object is not None:
        qpos_sets.append(_qpos(scene, settled_world_from_object))
    try:
        render_K, renders = render_segmented(xml, names, qpos_sets, width, height)
    except Exception as egl_error:  # noqa: BLE001 - no GL here: try OSMesa in a clean process
        try:
            render_K, renders = _render_in_child(xml, names, qpos_sets, width, height)
        except Exception as osmesa_error:  # noqa: BLE001
            log.warning(
                "preview skipped: MuJoCo offscreen rendering failed with EGL (%s) and OSMesa (%s)",
                egl_error, osmesa_error,
            )
            return None
    font = _font(height)
    panels = []
    (rgb, ids), *settled = renders
    if scene.photo is not None:
        photo = Image.fromarray(np.asarray(scene.photo, np.uint8)[..., :3]).resize((width, height))
        panels.append(_photo_panel(scene, np.asarray(photo), render_to_photo(ids, cam, render_K), font))
    panels.append(_render_panel(scene, render_K, rgb, ids, font, "reconstruction", {}, None, ""))
    if settled:
        report = scene.validation if validation is None else validation
        seconds = _field(_engine_reports(report).get("mujoco"), "sim_seconds")
        title = f"after settling (MuJoCo, {seconds:g} s)" if isinstance(seconds, (int, float)) else (
            "after settling (MuJoCo)")
        (settled_rgb, settled_ids), = settled
        panels.append(_render_panel(scene, render_K, settled_rgb, settled_ids, font, title,
                                    settled_world_from_object or {}, verdicts(report),
                                    _tolerance_text(report)))
    row = Image.new("RGB", (len(panels) * (width + _GAP) - _GAP, height), _GAP_COLOUR)
    for k, p in enumerate(panels):
        row.paste(Image.fromarray(p), (k * (width + _GAP), 0))
    path = out_dir / PREVIEW_FILE
    row.save(path)
    return path
