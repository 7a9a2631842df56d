"""Photo only: intrinsics, instance masks and a synthetic metric depth map from one photo.

The embedded default when neither depth nor model weights are given. The result is
handed to the same RGB-D reconstruction as real depth, so nothing downstream is
special-cased; :attr:`PhotoEstimate.assumptions` records what was assumed so that
``scene.json`` can say the depth was estimated, how, and from what.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cast_sim import checks
from cast_sim.backends.options import MAX_CAMERA_HEIGHT_M, MIN_CAMERA_HEIGHT_M
from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import InputError
from cast_sim.geometry import intrinsics_matrix
from cast_sim.reconstruct.photo_only.intrinsics import (
    DEFAULT_FOV_DEG,
    detect_segments,
    estimate_focal,
    find_vanishing_points,
    normal_from_pitch_roll,
    normal_from_round_outline,
    pitch_roll_deg,
    support_normal,
)
from cast_sim.reconstruct.photo_only.metrology import Metrology, ObjectEstimate, synthesise_depth
from cast_sim.reconstruct.photo_only.segment import SupportSegmentation, segment_objects_on_support

__all__ = ["INTRINSICS_SOURCES", "PhotoEstimate", "PhotoOnlyOptions", "estimate_from_photo"]

log = logging.getLogger(__name__)

DEFAULT_PITCH_DEG = 40.0
INTRINSICS_SOURCES = ("exif", "fov", "file", "vanishing_points", "default")


@dataclass(frozen=True)
class PhotoOnlyOptions:
    """Options of the single-view estimate (no depth, no masks, no model)."""

    camera_height: float = 0.45
    """Camera height above the support surface, metres, when nothing better is known
    (0.45 m: a photo of a tabletop taken from a standing or sitting position), in
    [:data:`~cast_sim.backends.options.MIN_CAMERA_HEIGHT_M`,
    :data:`~cast_sim.backends.options.MAX_CAMERA_HEIGHT_M`]."""
    object_sizes: dict[str, float] = field(default_factory=dict)
    """``--object-size NAME=METRES``: a label or mask id -> its height in metres. The first
    that matches an object fixes the scale (the camera height is derived from it)."""
    fov_deg: float | None = None
    """Horizontal field of view in degrees; used when no intrinsics are given (overrides
    the vanishing-point estimate)."""
    min_pixels: int = 300
    """Segmented regions smaller than this many pixels are dropped."""
    seed: int = 0
    """Seed of every random choice (RANSAC, mixture fit, k-means)."""
    default_pitch_deg: float = DEFAULT_PITCH_DEG
    """Camera pitch (optical axis below the horizontal) assumed when no vanishing line
    or vertical vanishing point is found."""
    max_roll_disagreement_deg: float = 15.0
    """When the roll of the vanishing points' horizon and that read from a round object's
    elliptical outline differ by more than this, the outline wins (and the focal length
    from those vanishing points is dropped). The outline's own error is up to ~10 deg."""
    min_height: float = 0.008
    """No object comes out lower than this, metres (a saucer, a plate, a closed book)."""
    min_height_ratio: float = 0.08
    """Nor lower than this fraction of its footprint's largest extent: a flared rim
    overhangs its foot and collapses the measured height of a plate to ~0."""

    def __post_init__(self) -> None:
        owner = "PhotoOnlyOptions"
        checks.number(owner, "camera_height", self.camera_height, MIN_CAMERA_HEIGHT_M,
                      MAX_CAMERA_HEIGHT_M, note="metres")
        checks.instance(owner, "object_sizes", self.object_sizes, dict, "a dict NAME -> metres")
        for key, size in self.object_sizes.items():
            checks.text(owner, "object_sizes key", key)
            checks.number(owner, f"object_sizes[{key!r}]", size, 0.0, lo_open=True)
        if self.fov_deg is not None:
            checks.number(owner, "fov_deg", self.fov_deg, 1.0, 179.0, lo_open=True, hi_open=True)
        checks.integer(owner, "min_pixels", self.min_pixels, 1)
        checks.integer(owner, "seed", self.seed, 0)
        checks.number(owner, "default_pitch_deg", self.default_pitch_deg, 0.0, 90.0)
        checks.number(owner, "max_roll_disagreement_deg", self.max_roll_disagreement_deg, 0.0, 180.0)
        checks.number(owner, "min_height", self.min_height, 0.0)
        checks.number(owner, "min_height_ratio", self.min_height_ratio, 0.0)


@dataclass(frozen=True)
class PhotoEstimate:
    """What the photo-only estimate produced.

    Attributes:
        fx: Focal length x, pixels.
        fy: Focal length y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        intrinsics_source: ``exif``, ``fov``, ``file``, ``vanishing_points`` or ``default``.
        masks: H x W uint16 instance masks (0 = support/background).
        depth: H x W float32 metres along camera z, NaN where unknown.
        pitch_deg: Optical axis below the horizontal, degrees.
        roll_deg: Rotation of the horizon in the image, degrees.
        camera_height: Camera height above the support plane, metres.
        assumptions: What was assumed or estimated, JSON-ready, for ``scene.json``.
        warnings: Problems worth telling the user.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    intrinsics_source: str
    masks: np.ndarray
    depth: np.ndarray
    pitch_deg: float
    roll_deg: float
    camera_height: float
    assumptions: dict
    warnings: tuple[str, ...]


@dataclass(frozen=True)
class _Intrinsics:
    """Pinhole intrinsics (pixels) and where they came from (one of :data:`INTRINSICS_SOURCES`)."""

    fx: float
    fy: float
    cx: float
    cy: float
    source: str

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)


@dataclass(frozen=True)
class _Pose:
    """The support plane's up normal in the camera frame and where it came from."""

    n_up: np.ndarray
    source: str  # vanishing_points, round_outline or default


def _check(photo: np.ndarray) -> None:
    if photo.ndim != 3 or photo.shape[2] != 3 or photo.dtype != np.uint8:
        raise InputError(None, f"photo-only estimate expects an H x W x 3 uint8 RGB image, got "
                               f"{photo.dtype} {photo.shape}")


def estimate_from_photo(
    photo: np.ndarray,
    known_intrinsics: tuple[float, float, float, float] | None = None,
    intrinsics_source: str | None = None,
    options: PhotoOnlyOptions = PhotoOnlyOptions(),
    labels: dict[int, str] | None = None,
) -> PhotoEstimate:
    """Intrinsics, instance masks and a synthetic metric depth map from one photo.

    Args:
        photo: H x W x 3 uint8 RGB.
        known_intrinsics: ``(fx, fy, cx, cy)`` from EXIF, ``--fov`` or a file, or None.
        intrinsics_source: Where ``known_intrinsics`` came from (one of
            ``exif``, ``fov``, ``file``); default ``file``.
        options: See :class:`PhotoOnlyOptions`.
        labels: Mask id -> label, to match ``options.object_sizes`` by label.

    Returns:
        The :class:`PhotoEstimate`.

    Raises:
        InputError: The photo is not an H x W x 3 uint8 image.
    """
    _check(photo)
    diag = Diagnostics(log)
    warn = diag.warn
    rng = np.random.default_rng(options.seed)
    segments = detect_segments(photo)
    vps = find_vanishing_points(segments, rng)
    intr = _intrinsics(photo.shape[1], photo.shape[0], vps, known_intrinsics, intrinsics_source, options, warn)
    seg = segment_objects_on_support(photo, min_pixels=options.min_pixels, seed=options.seed)
    intr, pose = _support_pose(vps, seg.masks, photo.shape[1], intr, options, warn)
    pitch, roll = pitch_roll_deg(pose.n_up)
    diag.extend(seg.warnings)
    geo, height, height_source = _scaled_metrology(seg, intr.K, pose.n_up, options, labels, warn)
    diag.extend(geo.warnings)
    assumptions = {
        "depth": "estimated",
        "method": "single_view_metrology",
        "camera_height_m": float(height),
        "camera_height_source": height_source,
        "fov_deg": float(np.degrees(2 * np.arctan(photo.shape[1] / 2.0 / intr.fx))),
        "fov_source": intr.source,
        "pitch_deg": pitch,
        "roll_deg": roll,
        "pitch_roll_source": pose.source,
        "vanishing_points": len(vps),
        "line_segments": int(len(segments)),
        "segmentation": "classical_graph_based" if seg.textured else "classical_colour_model",
        "objects": [_object_assumptions(o) for o in geo.objects],
    }
    return PhotoEstimate(
        fx=float(intr.fx), fy=float(intr.fy), cx=float(intr.cx), cy=float(intr.cy), intrinsics_source=intr.source,
        masks=seg.masks, depth=geo.depth, pitch_deg=pitch, roll_deg=roll, camera_height=float(height),
        assumptions=assumptions, warnings=diag.messages,
    )


def _focal_from_fov(width: int, fov_deg: float) -> float:
    """Focal length (pixels) of a horizontal field of view over ``width`` pixels."""
    return width / 2.0 / np.tan(np.radians(fov_deg) / 2.0)


def _default_intrinsics(width: int, cx: float, cy: float, warn: Callable[[str], None], why: str) -> _Intrinsics:
    """The :data:`DEFAULT_FOV_DEG` intrinsics, with a warning that says ``why``."""
    f = _focal_from_fov(width, DEFAULT_FOV_DEG)
    warn(f"photo-only: {why}assuming a {DEFAULT_FOV_DEG:.0f} deg horizontal field of view "
         "(give --fov or --intrinsics)")
    return _Intrinsics(f, f, cx, cy, "default")


def _intrinsics(w: int, h: int, vps: list, known: tuple[float, float, float, float] | None,
                known_source: str | None, options: PhotoOnlyOptions, warn: Callable[[str], None]) -> _Intrinsics:
    """The intrinsics given, else from ``options.fov_deg``, else from two orthogonal vanishing points."""
    cx, cy = w / 2.0, h / 2.0
    if known is not None:
        fx, fy, cx, cy = (float(x) for x in known)
        return _Intrinsics(fx, fy, cx, cy, known_source or "file")
    if options.fov_deg is not None:
        f = _focal_from_fov(w, options.fov_deg)
        return _Intrinsics(f, f, cx, cy, "fov")
    f = estimate_focal(vps, w, h)
    if f is not None:
        return _Intrinsics(f, f, cx, cy, "vanishing_points")
    return _default_intrinsics(w, cx, cy, warn, "no two orthogonal vanishing points; ")


def _support_pose(vps: list, masks: np.ndarray, width: int, intr: _Intrinsics, options: PhotoOnlyOptions,
                  warn: Callable[[str], None]) -> tuple[_Intrinsics, _Pose]:
    """The support's up normal (and the intrinsics, which lose a focal length from wrong vanishing points).

    Lines on a real table are mostly one family (wood grain, plank joints): a second
    vanishing point can come from the objects and tilt the horizon. A round object
    lying on the support shows the horizon's tilt directly; when the two disagree
    grossly, the vanishing points are wrong, and so is the focal length from them.
    """
    found = support_normal(vps, intr.K)
    if found is not None:
        cue = normal_from_round_outline(masks, intr.K)
        if cue is not None:
            roll_vp = pitch_roll_deg(found[0])[1]
            roll_cue = pitch_roll_deg(cue[0])[1]
            if abs(roll_vp - roll_cue) > options.max_roll_disagreement_deg:
                warn(f"photo-only: the vanishing points' horizon (roll {roll_vp:.0f} deg) disagrees with the "
                     f"round outline of object {cue[1]} (roll {roll_cue:.0f} deg); using the outline")
                if intr.source == "vanishing_points":
                    intr = _default_intrinsics(width, intr.cx, intr.cy, warn,
                                               "so the focal length from them is dropped too; ")
                    cue = normal_from_round_outline(masks, intr.K)
                found = None if cue is None else (cue[0], "round_outline")
    if found is not None:
        return intr, _Pose(found[0], found[1])
    warn(f"photo-only: no vanishing line of the support surface found; assuming the camera looks "
         f"{options.default_pitch_deg:.0f} deg down with no roll")
    return intr, _Pose(normal_from_pitch_roll(options.default_pitch_deg), "default")


def _scaled_metrology(seg: SupportSegmentation, K: np.ndarray, n_up: np.ndarray,  # noqa: N803
                      options: PhotoOnlyOptions, labels: dict[int, str] | None,
                      warn: Callable[[str], None]) -> tuple[Metrology, float, str]:
    """The metrology at the camera height, rescaled by the first ``options.object_sizes`` that matches.

    Everything in single-view metrology scales with the camera height, so a known object
    height fixes it. Returns the metrology, the camera height and where that came from.
    """
    height = options.camera_height
    height_source = "default" if options.camera_height == PhotoOnlyOptions.camera_height else "option"
    geo = synthesise_depth(seg.masks, seg.support, K, n_up, height, options.min_height, options.min_height_ratio)
    if not options.object_sizes:
        return geo, height, height_source
    names = {str(o.mask_id): o for o in geo.objects}
    for mid, label in (labels or {}).items():
        if str(mid) in names:
            names.setdefault(label, names[str(mid)])
    key = next((k for k in options.object_sizes if k in names), None)
    if key is None:
        warn(f"photo-only: --object-size names {sorted(options.object_sizes)} match no object "
             f"(valid: {sorted(names)}); keeping camera height {height:.2f} m")
        return geo, height, height_source
    height = height * options.object_sizes[key] / names[key].height
    geo = synthesise_depth(seg.masks, seg.support, K, n_up, height, options.min_height, options.min_height_ratio)
    return geo, height, f"object_size:{key}"


def _object_assumptions(o: ObjectEstimate) -> dict:
    """What ``scene.json`` records of one object's single-view estimate."""
    return {"mask_id": o.mask_id, "shape_prior": o.shape, "height_m": float(o.height),
            "height_source": "plausible_minimum" if o.height_clamped else "measured",
            "stands_on": o.supported_by, "contact_columns": o.contact_points}
