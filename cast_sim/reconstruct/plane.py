"""The support plane (table top or floor) from depth, and the world frame it defines.

The world frame of docs/conventions.md: z up along the plane normal, the plane at z = 0, the
origin on the plane below the centre of the objects, x the camera's viewing
direction projected on the plane. Camera frame is OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from cast_sim.errors import ReconstructError
from cast_sim.geometry import ransac_plane
from cast_sim.reconstruct.options import MIN_POINTS, PlaneOptions

log = logging.getLogger(__name__)

# Tuned constants of the support-plane fit.
MAX_OBJECT_POINTS = 20000
"""Object points (subsampled) that choose among the candidate planes."""
RESTING_FRACTION = 0.9
"""A candidate lies below the objects when this share of their points are on or above it
(within ``distance_threshold``)."""
REFINE_ROUNDS = 3
"""Least-squares refits of the chosen plane, each with a noise-adaptive inlier band."""
NOISE_BAND = 2.0
"""Residuals within this many inlier thresholds of the plane measure its noise."""
NOISE_SIGMAS = 3.0
"""The inlier band is this many noise sigmas (clipped, see ``PlaneOptions.max_threshold_factor``)."""
MAD_TO_SIGMA = 1.4826
"""Median absolute deviation -> standard deviation of a normal distribution."""


@dataclass(frozen=True)
class PlaneFit:
    """A plane fitted in the camera frame: points x with ``normal_camera . x = offset_camera``.

    Attributes:
        normal_camera: Unit normal, oriented towards the camera side (so ``offset_camera < 0``
            and the camera is at height ``-offset_camera`` above the plane).
        offset_camera: Plane offset, metres.
        inliers: H x W bool, pixels whose point lies on the plane.
        rms: RMS distance of the inliers to the plane, metres.
        threshold: Inlier band actually used, metres.
    """

    normal_camera: np.ndarray
    offset_camera: float
    inliers: np.ndarray
    rms: float
    threshold: float = 0.0

    def signed_distance(self, points_camera: np.ndarray) -> np.ndarray:
        """Height of camera-frame points above the plane (positive on the camera side)."""
        return np.asarray(points_camera) @ self.normal_camera - self.offset_camera


def fit_support_plane(
    points_camera: np.ndarray,
    exclude: np.ndarray | None = None,
    options: PlaneOptions = PlaneOptions(),
) -> PlaneFit:
    """Find the dominant support plane below the objects.

    Candidates are extracted by RANSAC (:func:`cast_sim.geometry.ransac_plane`) one after another
    from the valid points outside ``exclude``. The support is chosen among them by
    gravity: the camera is assumed roughly upright, so the support's normal is the one
    most opposed to the image-down direction (camera +y); walls and ceilings lose.
    Among candidates parallel to that one (table top vs floor), the plane the object
    points (``exclude``) lie right above wins; without object points the one nearest
    the camera (a table top rather than the floor around it). The winner is refined by least squares
    (SVD) and its inliers recomputed on the full image.

    Args:
        points_camera: H x W x 3 camera-frame points (NaN = missing), e.g. from
            :func:`cast_sim.geometry.backproject`.
        exclude: Optional H x W bool of pixels that are not support (object masks);
            they are also the object points the support must lie below.
        options: See :class:`PlaneOptions`.

    Returns:
        The fitted :class:`PlaneFit`.

    Raises:
        ReconstructError: Too few valid points, or no plane explains
            ``min_inlier_fraction`` of them.
    """
    pts = np.asarray(points_camera, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"points_camera must be H x W x 3, got shape {pts.shape}")
    valid, objects = _support_and_object_pixels(pts, exclude)
    idx = np.flatnonzero(valid)
    n_valid = idx.size
    if n_valid < MIN_POINTS:
        raise ReconstructError(
            f"support plane: only {n_valid} valid depth points outside the object masks; "
            "expected a visible table or floor"
        )
    flat = pts.reshape(-1, 3)
    sample_pts, object_pts = _subsample(flat, idx, objects, options)
    candidates = _candidates(sample_pts, options)
    need = options.min_inlier_fraction * len(sample_pts)
    big = [c for c in candidates if c[2] >= need]
    if not big:
        best = max((c[2] for c in candidates), default=0) / max(len(sample_pts), 1)
        raise ReconstructError(
            f"support plane: no plane explains {options.min_inlier_fraction:.0%} of the "
            f"{n_valid} valid depth points (best {best:.1%} within {options.distance_threshold * 1000:.1f} mm); "
            "expected a visible table or floor (raise distance_threshold for noisy depth)"
        )
    normal, offset = _choose(big, object_pts, options)
    all_pts = flat[idx]
    normal, offset, thr = _refine(all_pts, normal, offset, options)
    dist = all_pts @ normal - offset
    on = np.abs(dist) <= thr
    if on.sum() < options.min_inlier_fraction * n_valid:
        raise ReconstructError(
            f"support plane: the refined plane explains only {on.mean():.1%} of the valid depth "
            f"points; expected at least {options.min_inlier_fraction:.0%}"
        )
    inliers = np.zeros(valid.size, bool)
    inliers[idx[on]] = True
    rms = float(np.sqrt(np.mean(dist[on] ** 2)))
    log.debug(
        "support plane n=%s d=%.4f inliers=%d rms=%.4f thr=%.4f", normal, offset, on.sum(), rms, thr
    )
    return PlaneFit(
        normal_camera=normal,
        offset_camera=float(offset),
        inliers=inliers.reshape(valid.shape),
        rms=rms,
        threshold=thr,
    )


def _support_and_object_pixels(pts: np.ndarray, exclude: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """H x W bool of the valid points that may be support, and of the valid object points (``exclude``)."""
    valid = np.all(np.isfinite(pts), axis=-1)
    objects = np.zeros(valid.shape, bool)
    if exclude is not None:
        exclude = np.asarray(exclude, bool)
        if exclude.shape != valid.shape:
            raise ValueError(f"exclude must be {valid.shape}, got {exclude.shape}")
        objects = exclude & valid
        valid &= ~exclude
    return valid, objects


def _subsample(flat: np.ndarray, idx: np.ndarray, objects: np.ndarray,
               options: PlaneOptions) -> tuple[np.ndarray, np.ndarray]:
    """At most ``options.max_points`` support candidates for RANSAC and :data:`MAX_OBJECT_POINTS` object points."""
    rng = np.random.default_rng(options.seed)
    n_valid = idx.size
    sample = (
        idx if n_valid <= options.max_points else rng.choice(idx, options.max_points, replace=False)
    )
    sample_pts = flat[sample]
    object_pts = flat[objects.ravel()]
    if len(object_pts) > MAX_OBJECT_POINTS:
        object_pts = object_pts[rng.choice(len(object_pts), MAX_OBJECT_POINTS, replace=False)]
    return sample_pts, object_pts


def _refine(all_pts: np.ndarray, normal: np.ndarray, offset: float,
            options: PlaneOptions) -> tuple[np.ndarray, float, float]:
    """Least squares on the full image's inliers, with a band adapted to the measured noise.

    Returns the refined normal and offset, and the inlier band (metres): 3 sigma of the
    residuals near the plane, within [1, ``max_threshold_factor``] times ``distance_threshold``.
    """
    thr = options.distance_threshold
    for _ in range(REFINE_ROUNDS):
        dist = all_pts @ normal - offset
        near = np.abs(dist) <= thr
        if near.sum() < 3:
            break
        normal, offset = _svd_plane(all_pts[near], normal)
        dist = all_pts @ normal - offset
        band = np.abs(dist) <= NOISE_BAND * thr
        sigma = MAD_TO_SIGMA * float(np.median(np.abs(dist[band]))) if band.any() else 0.0
        thr = float(
            np.clip(
                NOISE_SIGMAS * sigma,
                options.distance_threshold,
                options.max_threshold_factor * options.distance_threshold,
            )
        )
    return normal, offset, thr


def _candidates(points: np.ndarray, options: PlaneOptions) -> list[tuple[np.ndarray, float, int]]:
    """Sequential RANSAC (:func:`cast_sim.geometry.ransac_plane`, seeded by
    ``options.seed``): (unit normal towards the camera, offset, inlier count) per plane."""
    rng = np.random.default_rng(options.seed)
    remaining = points
    out: list[tuple[np.ndarray, float, int]] = []
    need = options.min_inlier_fraction * len(points)
    for _ in range(options.max_planes):
        if len(remaining) < max(need, MIN_POINTS):
            break
        n, inliers = ransac_plane(remaining, options.distance_threshold, options.iterations, rng)
        inl = np.flatnonzero(inliers)
        if n is None or inl.size < 3:  # a plane needs three points
            break
        n, offset = _svd_plane(remaining[inl], n)
        out.append((n, offset, int(inl.size)))
        remaining = remaining[~inliers]
    return out


def _svd_plane(points: np.ndarray, hint: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through ``points``, normal oriented like ``hint`` then to the camera."""
    c = points.mean(axis=0)
    q = points - c
    # Smallest right singular vector of q, via the 3 x 3 scatter (no N x 3 U factor).
    _, vecs = np.linalg.eigh(q.T @ q)
    n = vecs[:, 0]
    if n @ hint < 0:
        n = -n
    offset = float(n @ c)
    if offset > 0:  # camera (the origin) must be on the positive side: -offset > 0
        n, offset = -n, -offset
    return n, offset


def _choose(
    candidates: list[tuple[np.ndarray, float, int]], object_pts: np.ndarray, options: PlaneOptions
) -> tuple[np.ndarray, float]:
    image_down = np.array([0.0, 1.0, 0.0])
    upness = [-(n @ image_down) for n, _, _ in candidates]
    top = candidates[int(np.argmax(upness))][0]
    cos_par = np.cos(np.radians(options.parallel_deg))
    group = [c for c in candidates if c[0] @ top >= cos_par]
    if len(object_pts):
        below: list[tuple[float, tuple[np.ndarray, float, int]]] = []
        for c in group:
            h = object_pts @ c[0] - c[1]
            if np.mean(h >= -options.distance_threshold) >= RESTING_FRACTION:
                below.append((float(np.median(h)), c))
        if below:
            return min(below, key=lambda t: t[0])[1][:2]
    # No object points: a table top seen with the floor around it is the support, so the
    # plane nearest the camera wins (the objects of interest stand on the highest surface).
    n, d, _ = max(group, key=lambda c: c[1])
    return n, d


def world_from_camera_for_plane(
    plane: PlaneFit, object_points_camera: np.ndarray | None
) -> np.ndarray:
    """The world frame defined by the support plane, as a rigid ``world_from_camera``.

    z is the plane normal (up, the camera's side), the plane is z = 0, the origin is
    the projection on the plane of the centroid of ``object_points_camera`` (or, with
    no object points, of the point where the optical axis meets the plane, or the
    camera's foot point when it does not meet it in front), x is the camera's
    viewing direction projected on the plane (image-up when looking straight down),
    y = z x x.

    Args:
        plane: The support plane in the camera frame.
        object_points_camera: ... x 3 camera-frame object points (NaN rows ignored), or None.

    Returns:
        4 x 4 rigid transform from the OpenCV camera frame to the world frame.
    """
    n = np.asarray(plane.normal_camera, float)
    n = n / np.linalg.norm(n)
    d = float(plane.offset_camera)
    if d > 0:  # keep z on the camera's side whatever the caller passed
        n, d = -n, -d
    centre = None
    if object_points_camera is not None:
        p = np.asarray(object_points_camera, float).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p):
            centre = p.mean(axis=0)
    if centre is None:
        axis = np.array([0.0, 0.0, 1.0])
        t = d / n[2] if abs(n[2]) > 1e-9 else -1.0
        centre = t * axis if t > 0 else np.zeros(3)
    origin = centre - (centre @ n - d) * n

    x = np.array([0.0, 0.0, 1.0]) - n[2] * n
    if np.linalg.norm(x) < 1e-6:  # looking straight down: forward is the top of the image
        x = np.array([0.0, -1.0, 0.0]) - (-n[1]) * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    camera_from_world = np.eye(4)
    camera_from_world[:3, :3] = np.stack([x, y, n], axis=1)
    camera_from_world[:3, 3] = origin
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = camera_from_world[:3, :3].T
    world_from_camera[:3, 3] = -camera_from_world[:3, :3].T @ origin
    return world_from_camera
