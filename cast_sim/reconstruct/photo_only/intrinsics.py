"""Vanishing points from straight lines: focal length, and the support plane's normal.

Line segments come from OpenCV's line segment detector (LSD); vanishing points are
found greedily by RANSAC over segment pairs and refined by least squares. Two
orthogonal vanishing points give the focal length (square pixels, principal point
at the image centre); the vanishing line of the support surface (two horizontal
vanishing points) or the vertical vanishing point gives the camera's pitch and roll.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)

DEFAULT_FOV_DEG = 60.0


@dataclass(frozen=True)
class VanishingPoint:
    """A vanishing point and the segments that support it.

    Attributes:
        point: Homogeneous image point (3,), unit norm (the last entry is ~0 at infinity).
        inliers: Indices of the supporting segments.
        support: Total length in pixels of the supporting segments.
    """

    point: np.ndarray
    inliers: np.ndarray
    support: float


def detect_segments(photo: np.ndarray, min_length: float | None = None) -> np.ndarray:
    """Straight line segments of a photo.

    Args:
        photo: H x W x 3 uint8 RGB (or H x W grey).
        min_length: Shortest segment kept, pixels; default 4 % of the image diagonal.

    Returns:
        N x 4 float array of ``(x1, y1, x2, y2)``.
    """
    grey = photo if photo.ndim == 2 else cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    if min_length is None:
        min_length = 0.04 * float(np.hypot(h, w))
    if hasattr(cv2, "createLineSegmentDetector"):
        lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
        lines = lsd.detect(grey)[0]
    else:  # builds without LSD: Canny + probabilistic Hough gives the same kind of segments
        edges = cv2.Canny(grey, 50, 150)
        lines = cv2.HoughLinesP(edges, 1, np.pi / 360, 40, minLineLength=int(min_length), maxLineGap=3)
    if lines is None:
        return np.zeros((0, 4))
    seg = lines.reshape(-1, 4).astype(float)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    return seg[length >= min_length]


def _segment_lines(seg: np.ndarray) -> np.ndarray:
    p1 = np.column_stack([seg[:, :2], np.ones(len(seg))])
    p2 = np.column_stack([seg[:, 2:], np.ones(len(seg))])
    lines = np.cross(p1, p2)
    return lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)


def _angular_error(seg: np.ndarray, vps: np.ndarray) -> np.ndarray:
    """Angle (rad) between each segment and the ray from its midpoint to each VP: (V, N)."""
    mid = (seg[:, :2] + seg[:, 2:]) / 2.0
    d = seg[:, 2:] - seg[:, :2]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    # Direction from midpoint to the VP, valid for finite and infinite points alike.
    to_vp = vps[:, None, :2] - mid[None] * vps[:, None, 2:3]
    norm = np.linalg.norm(to_vp, axis=2)
    cos = np.abs((to_vp * d[None]).sum(-1)) / np.maximum(norm, 1e-12)
    return np.arccos(np.clip(cos, 0.0, 1.0))


def find_vanishing_points(
    segments: np.ndarray,
    rng: np.random.Generator,
    max_points: int = 3,
    iterations: int = 600,
    inlier_deg: float = 1.5,
    min_segments: int = 6,
) -> list[VanishingPoint]:
    """Greedy RANSAC over segment pairs, strongest vanishing point first.

    Args:
        segments: N x 4 segments from :func:`detect_segments`.
        rng: Random generator (seeded by the caller).
        max_points: How many vanishing points to extract at most.
        iterations: Hypotheses per vanishing point.
        inlier_deg: A segment supports a VP when it points at it within this angle.
        min_segments: A VP needs at least this many supporting segments.

    Returns:
        The vanishing points found, by decreasing support.
    """
    found: list[VanishingPoint] = []
    if len(segments) < 2:
        return found
    lines = _segment_lines(segments)
    length = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1])
    remaining = np.arange(len(segments))
    thr = np.radians(inlier_deg)
    for _ in range(max_points):
        if len(remaining) < max(2, min_segments):
            break
        seg, lin, ln = segments[remaining], lines[remaining], length[remaining]
        p = ln / ln.sum()
        i = rng.choice(len(seg), size=iterations, p=p)
        j = rng.choice(len(seg), size=iterations, p=p)
        keep = i != j
        hyp = np.cross(lin[i[keep]], lin[j[keep]])
        norm = np.linalg.norm(hyp, axis=1)
        hyp = hyp[norm > 1e-12] / norm[norm > 1e-12, None]
        if not len(hyp):
            break
        err = _angular_error(seg, hyp)
        score = ((err < thr) * ln[None]).sum(1)
        best = hyp[int(np.argmax(score))]
        inl = _angular_error(seg, best[None])[0] < thr
        # Least-squares refinement: the point closest to all inlier lines, weighted by length.
        a = lin[inl] * ln[inl, None]
        _, _, vt = np.linalg.svd(a, full_matrices=False)
        refined = vt[-1] / np.linalg.norm(vt[-1])
        inl_r = _angular_error(seg, refined[None])[0] < thr
        if inl_r.sum() >= inl.sum():
            best, inl = refined, inl_r
        if inl.sum() < min_segments:
            break
        found.append(VanishingPoint(point=best, inliers=remaining[inl], support=float(ln[inl].sum())))
        remaining = remaining[~inl]
    return found


def focal_from_orthogonal(v1: np.ndarray, v2: np.ndarray, cx: float, cy: float) -> float | None:
    """Focal length (pixels) from two vanishing points of orthogonal directions.

    With square pixels and the principal point ``c``, ``(v1 - c) . (v2 - c) = -f^2``.
    Returns None when either point is (near) infinite or the product is not negative.
    """
    if abs(v1[2]) < 1e-9 or abs(v2[2]) < 1e-9:
        return None
    a = v1[:2] / v1[2] - (cx, cy)
    b = v2[:2] / v2[2] - (cx, cy)
    f2 = -float(a @ b)
    return float(np.sqrt(f2)) if f2 > 0 else None


def estimate_focal(
    vps: list[VanishingPoint], width: int, height: int, fov_range: tuple[float, float] = (25.0, 120.0)
) -> float | None:
    """The focal length from the best-supported orthogonal pair of vanishing points.

    Args:
        vps: Vanishing points (:func:`find_vanishing_points`).
        width: Image width, pixels.
        height: Image height, pixels.
        fov_range: Horizontal fields of view (deg) accepted as plausible.

    Returns:
        Focal length in pixels, or None when no pair gives a plausible one.
    """
    cx, cy = width / 2.0, height / 2.0
    best, best_score = None, 0.0
    for a in range(len(vps)):
        for b in range(a + 1, len(vps)):
            f = focal_from_orthogonal(vps[a].point, vps[b].point, cx, cy)
            if f is None:
                continue
            fov = np.degrees(2 * np.arctan(width / 2 / f))
            score = min(vps[a].support, vps[b].support)
            if fov_range[0] <= fov <= fov_range[1] and score > best_score:
                best, best_score = f, score
    return best


def _direction(vp: np.ndarray, K: np.ndarray) -> np.ndarray:  # noqa: N803
    d = np.linalg.solve(K, vp)
    return d / np.linalg.norm(d)


def support_normal(
    vps: list[VanishingPoint], K: np.ndarray, max_roll_deg: float = 45.0  # noqa: N803
) -> tuple[np.ndarray, str] | None:
    """The support surface's upward normal in the camera frame, from vanishing points.

    For a camera looking down at a table, a horizontal direction's camera y and z
    components have opposite signs and the vertical's have the same sign; so each
    VP is classed as horizontal or vertical without a threshold. Two orthogonal
    horizontal VPs span the vanishing line (``vanishing_line``); otherwise the
    vertical VP itself is the normal (``vertical_vanishing_point``).

    Args:
        vps: Vanishing points.
        K: 3x3 intrinsics.
        max_roll_deg: Normals implying a larger roll are rejected as implausible.

    Returns:
        ``(n_up, source)`` with ``n_up`` a unit 3-vector (camera frame, pointing up,
        so ``n_up[1] < 0``), or None when the VPs do not determine it.
    """
    dirs = [_direction(v.point, K) for v in vps]
    horizontal = [k for k, d in enumerate(dirs) if d[1] * d[2] < 0 or abs(d[1]) < 1e-6]
    vertical = [k for k, d in enumerate(dirs) if d[1] * d[2] > 0]

    def plausible(n: np.ndarray) -> np.ndarray | None:
        n = n / np.linalg.norm(n)
        if n[1] > 0:
            n = -n
        pitch = np.degrees(np.arcsin(np.clip(-n[2], -1, 1)))
        roll = np.degrees(np.arctan2(n[0], -n[1]))
        return n if 1.0 < pitch < 89.0 and abs(roll) <= max_roll_deg else None

    best: tuple[np.ndarray, str] | None = None
    best_score = 0.0
    for a in horizontal:
        for b in horizontal:
            if b <= a or abs(dirs[a] @ dirs[b]) > np.cos(np.radians(80.0)):
                continue
            n = plausible(np.cross(dirs[a], dirs[b]))
            score = min(vps[a].support, vps[b].support)
            if n is not None and score > best_score:
                best, best_score = (n, "vanishing_line"), score
    if best is not None:
        return best
    for k in vertical:
        n = plausible(dirs[k])
        if n is not None and vps[k].support > best_score:
            best, best_score = (n, "vertical_vanishing_point"), vps[k].support
    return best


def pitch_roll_deg(n_up: np.ndarray) -> tuple[float, float]:
    """Pitch (optical axis below the horizontal, deg) and roll (deg) from the up normal."""
    pitch = float(np.degrees(np.arcsin(np.clip(-n_up[2], -1.0, 1.0))))
    roll = float(np.degrees(np.arctan2(n_up[0], -n_up[1])))
    return pitch, roll


def normal_from_pitch_roll(pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Inverse of :func:`pitch_roll_deg`: the up normal in the camera frame."""
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    horiz = np.cos(p)
    return np.array([horiz * np.sin(r), -horiz * np.cos(r), -np.sin(p)])


def normal_from_round_outline(masks: np.ndarray, K: np.ndarray, min_iou: float = 0.9,  # noqa: N803
                              min_pixels: int = 2000, max_roll_deg: float = 45.0) -> tuple[np.ndarray, int] | None:
    """The support's up normal from the elliptical outline of a round object lying on it.

    A circle parallel to the support (a saucer, a plate, a coaster) images as an ellipse
    whose minor axis points along the image of the vertical: its major axis's angle is the
    camera's roll, and its axis ratio is the sine of the angle at which the ray to its
    centre meets the plane. Only objects whose mask's convex hull is an ellipse (IoU with
    the ellipse of the same moments at least ``min_iou``) and wider than tall count; the
    largest one is used.

    Args:
        masks: H x W instance masks (0 = none).
        K: 3x3 intrinsics.
        min_iou: How elliptical a mask must be.
        min_pixels: Smaller masks are too coarse to measure.
        max_roll_deg: Major axes steeper than this are not a circle lying on the support.

    Returns:
        ``(n_up, mask_id)``, or None when no mask is a clearly foreshortened ellipse.
    """
    best: tuple[int, np.ndarray, int] | None = None
    for i in (int(k) for k in np.unique(masks) if k != 0):
        # The convex hull: what stands on a saucer breaks its outline, never widens it.
        pts = cv2.findNonZero((masks == i).astype(np.uint8))
        hull = np.zeros(masks.shape, np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
        m = hull > 0
        area = int(m.sum())
        if area < min_pixels or (best is not None and area <= best[0]):
            continue
        ys, xs = np.nonzero(m)
        c = np.array([xs.mean(), ys.mean()])
        evals, evecs = np.linalg.eigh(np.cov(np.stack([xs, ys])))
        ratio = float(np.sqrt(max(evals[0], 0.0) / evals[1]))
        if not 0.15 < ratio < 0.97:
            continue  # edge-on, or seen from straight above: no direction to read
        major = evecs[:, 1]
        angle = float(np.degrees(np.arctan2(major[1], major[0])))
        angle = (angle + 90.0) % 180.0 - 90.0
        if abs(angle) > max_roll_deg:
            continue  # taller than wide: a standing object's side, not a circle lying flat
        ell = np.zeros(m.shape, np.uint8)
        axes = (round(2 * float(np.sqrt(evals[1]))), round(2 * float(np.sqrt(evals[0]))))
        cv2.ellipse(ell, (round(float(c[0])), round(float(c[1]))), axes, angle, 0, 360, 1, -1)
        inter = float((m & (ell > 0)).sum())
        if inter / float((m | (ell > 0)).sum()) < min_iou:
            continue
        r = np.radians(angle)
        du, dv = c[0] - K[0, 2], c[1] - K[1, 2]
        # Row offset of the centre in the roll-corrected image: rays further down are steeper.
        dv_level = -np.sin(r) * du + np.cos(r) * dv
        elevation = np.degrees(np.arcsin(ratio))
        pitch = elevation - np.degrees(np.arctan2(dv_level, K[1, 1]))
        if not 1.0 < pitch < 89.0:
            continue
        best = (area, normal_from_pitch_roll(pitch, angle), i)
    return None if best is None else (best[1], best[2])
