"""Photo only: intrinsics, instance masks and a synthetic metric depth map from one photo.

The embedded default when neither depth nor model weights are given. The result is
handed to the same RGB-D reconstruction as real depth, so nothing downstream is
special-cased; :attr:`PhotoEstimate.assumptions` records what was assumed so that
``scene.json`` can say the depth was estimated, how, and from what.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from cast_sim.errors import InputError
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
from cast_sim.reconstruct.photo_only.metrology import synthesise_depth
from cast_sim.reconstruct.photo_only.segment import segment_photo

__all__ = ["INTRINSICS_SOURCES", "PhotoEstimate", "PhotoOnlyOptions", "estimate_from_photo"]

log = logging.getLogger(__name__)

DEFAULT_PITCH_DEG = 40.0
INTRINSICS_SOURCES = ("exif", "fov", "file", "vanishing_points", "default")


@dataclass(frozen=True)
class PhotoOnlyOptions:
    """Options of the single-view estimate (no depth, no masks, no model)."""

    camera_height: float = 0.45
    """Camera height above the support surface, metres, when nothing better is known
    (0.45 m: a photo of a tabletop taken from a standing or sitting position)."""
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


def _check(photo: np.ndarray, options: PhotoOnlyOptions) -> None:
    if photo.ndim != 3 or photo.shape[2] != 3 or photo.dtype != np.uint8:
        raise InputError(None, f"photo-only estimate expects an H x W x 3 uint8 RGB image, got "
                               f"{photo.dtype} {photo.shape}")
    if not options.camera_height > 0:
        raise InputError(None, f"--camera-height must be positive metres, got {options.camera_height}")
    for key, size in options.object_sizes.items():
        if not size > 0:
            raise InputError(None, f"--object-size {key}={size}: the size must be positive metres")
    if options.min_height < 0 or options.min_height_ratio < 0:
        raise InputError(None, f"min_height ({options.min_height}) and min_height_ratio "
                               f"({options.min_height_ratio}) must be >= 0")
    if options.fov_deg is not None and not 1.0 < options.fov_deg < 179.0:
        raise InputError(None, f"--fov must be between 1 and 179 degrees, got {options.fov_deg}")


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
        InputError: The photo or an option is invalid.
    """
    _check(photo, options)
    h, w = photo.shape[:2]
    warnings: list[str] = []

    def warn(msg: str) -> None:
        log.warning(msg)
        warnings.append(msg)

    rng = np.random.default_rng(options.seed)
    segments = detect_segments(photo)
    vps = find_vanishing_points(segments, rng)
    cx, cy = w / 2.0, h / 2.0
    if known_intrinsics is not None:
        fx, fy, cx, cy = (float(x) for x in known_intrinsics)
        source = intrinsics_source or "file"
    elif options.fov_deg is not None:
        fx = fy = w / 2.0 / np.tan(np.radians(options.fov_deg) / 2.0)
        source = "fov"
    else:
        f = estimate_focal(vps, w, h)
        if f is not None:
            fx = fy = f
            source = "vanishing_points"
        else:
            fx = fy = w / 2.0 / np.tan(np.radians(DEFAULT_FOV_DEG) / 2.0)
            source = "default"
            warn(f"photo-only: no two orthogonal vanishing points; assuming a {DEFAULT_FOV_DEG:.0f} deg "
                 "horizontal field of view (give --fov or --intrinsics)")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])  # noqa: N806

    seg = segment_photo(photo, min_pixels=options.min_pixels, seed=options.seed)
    found = support_normal(vps, K)
    if found is not None:
        # Lines on a real table are mostly one family (wood grain, plank joints): a second
        # vanishing point can come from the objects and tilt the horizon. A round object
        # lying on the support shows the horizon's tilt directly; when the two disagree
        # grossly, the vanishing points are wrong, and so is the focal length from them.
        cue = normal_from_round_outline(seg.masks, K)
        if cue is not None:
            roll_vp = pitch_roll_deg(found[0])[1]
            roll_cue = pitch_roll_deg(cue[0])[1]
            if abs(roll_vp - roll_cue) > options.max_roll_disagreement_deg:
                warn(f"photo-only: the vanishing points' horizon (roll {roll_vp:.0f} deg) disagrees with the "
                     f"round outline of object {cue[1]} (roll {roll_cue:.0f} deg); using the outline")
                if source == "vanishing_points":
                    fx = fy = w / 2.0 / np.tan(np.radians(DEFAULT_FOV_DEG) / 2.0)
                    source = "default"
                    warn(f"photo-only: so the focal length from them is dropped too; assuming a "
                         f"{DEFAULT_FOV_DEG:.0f} deg horizontal field of view (give --fov or --intrinsics)")
                    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])  # noqa: N806
                    cue = normal_from_round_outline(seg.masks, K)
                found = None if cue is None else (cue[0], "round_outline")
    if found is not None:
        n_up, pose_source = found
    else:
        n_up, pose_source = normal_from_pitch_roll(options.default_pitch_deg), "default"
        warn(f"photo-only: no vanishing line of the support surface found; assuming the camera looks "
             f"{options.default_pitch_deg:.0f} deg down with no roll")
    pitch, roll = pitch_roll_deg(n_up)
    warnings.extend(seg.warnings)

    height, height_source = options.camera_height, (
        "default" if options.camera_height == PhotoOnlyOptions.camera_height else "option")
    geo = synthesise_depth(seg.masks, seg.support, K, n_up, height, options.min_height,
                           options.min_height_ratio)
    if options.object_sizes:
        names = {str(o.mask_id): o for o in geo.objects}
        for mid, label in (labels or {}).items():
            if str(mid) in names:
                names.setdefault(label, names[str(mid)])
        key = next((k for k in options.object_sizes if k in names), None)
        if key is None:
            warn(f"photo-only: --object-size names {sorted(options.object_sizes)} match no object "
                 f"(valid: {sorted(names)}); keeping camera height {height:.2f} m")
        else:
            # Everything in single-view metrology scales with the camera height.
            height = height * options.object_sizes[key] / names[key].height
            height_source = f"object_size:{key}"
            geo = synthesise_depth(seg.masks, seg.support, K, n_up, height, options.min_height,
                           options.min_height_ratio)
    warnings.extend(geo.warnings)

    fov = float(np.degrees(2 * np.arctan(w / 2.0 / fx)))
    assumptions = {
        "depth": "estimated",
        "method": "single_view_metrology",
        "camera_height_m": float(height),
        "camera_height_source": height_source,
        "fov_deg": fov,
        "fov_source": source,
        "pitch_deg": pitch,
        "roll_deg": roll,
        "pitch_roll_source": pose_source,
        "vanishing_points": len(vps),
        "line_segments": int(len(segments)),
        "segmentation": "classical_graph_based" if seg.textured else "classical_colour_model",
        "objects": [
            {"mask_id": o.mask_id, "shape_prior": o.shape, "height_m": float(o.height),
             "height_source": "plausible_minimum" if o.height_clamped else "measured",
             "stands_on": o.supported_by, "contact_columns": o.contact_points}
            for o in geo.objects
        ],
    }
    return PhotoEstimate(
        fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), intrinsics_source=source,
        masks=seg.masks, depth=geo.depth, pitch_deg=pitch, roll_deg=roll, camera_height=float(height),
        assumptions=assumptions, warnings=tuple(warnings),
    )


