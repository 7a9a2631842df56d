"""Fit an upright prism (a cylinder or a box) to an object's silhouette from one view.

The contact curve (where the mask meets the surface below) fixes the front of an
object's footprint but says nothing of how far back it reaches, and the height then
solved from the mask's top grows as the footprint shrinks: a shallow footprint gives
a tall, thin solid that topples. The whole silhouette constrains both. Seen from
above the horizon, an upright prism's outline is the convex hull of its projected
bottom and top outlines, so its position, size and height are fitted by maximising
that hull's overlap with the mask. Pixels of other objects are neutral (they may
hide this one), at a small cost so that nothing grows into them unasked.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import minimize

_OCCLUDED_COST = 0.25  # cost of a projected pixel on another object's mask, relative to the background
_MAX_SIDE = 160  # the fit works on the mask's box scaled so that its longer side is at most this


@dataclass(frozen=True)
class PrismFit:
    """An upright prism fitted to a silhouette, in the plane frame.

    Attributes:
        shape: ``round`` (cylinder) or ``box``.
        footprint: K x 2 outline (48 points for a circle, 4 corners for a box), metres.
        height: Height above the base, metres.
        iou: Occlusion-tolerant overlap of its projection with the mask, in [0, 1].
    """

    shape: str
    footprint: np.ndarray
    height: float
    iou: float


class _Window:
    """The mask's neighbourhood at a bounded resolution, and the projection into it."""

    def __init__(self, own: np.ndarray, others: np.ndarray, K: np.ndarray,  # noqa: N803
                 cam_from_plane: np.ndarray) -> None:
        ys, xs = np.nonzero(own)
        h, w = own.shape
        pad = int(0.6 * max(np.ptp(ys) + 1, np.ptp(xs) + 1)) + 4
        self.y0, self.x0 = max(0, ys.min() - pad), max(0, xs.min() - pad)
        y1, x1 = min(h, ys.max() + pad + 1), min(w, xs.max() + pad + 1)
        self.scale = min(1.0, _MAX_SIDE / max(y1 - self.y0, x1 - self.x0))
        size = (max(1, round((x1 - self.x0) * self.scale)), max(1, round((y1 - self.y0) * self.scale)))
        crop = lambda m: cv2.resize(m[self.y0:y1, self.x0:x1].astype(np.uint8), size,  # noqa: E731
                                    interpolation=cv2.INTER_AREA) > 0
        self.own = crop(own)
        self.other = crop(others) & ~self.own
        self.background = ~self.own & ~self.other
        # Beyond the photo's border nothing is known: a solid may reach past it for free.
        self.clipped = self.y0 == 0 or self.x0 == 0 or y1 == h or x1 == w
        self.n_own = float(self.own.sum())
        self.K, self.cam_from_plane = K, cam_from_plane
        self.canvas = np.zeros(self.own.shape, np.uint8)

    def pixels(self, pts: np.ndarray) -> np.ndarray | None:
        """Window pixel coordinates of plane-frame points (N x 3), None if any is behind the camera."""
        p = pts @ self.cam_from_plane[:3, :3].T + self.cam_from_plane[:3, 3]
        if (p[:, 2] < 1e-3).any():
            return None
        u = self.K[0, 0] * p[:, 0] / p[:, 2] + self.K[0, 2]
        v = self.K[1, 1] * p[:, 1] / p[:, 2] + self.K[1, 2]
        return np.column_stack([(u - self.x0) * self.scale, (v - self.y0) * self.scale])

    def iou(self, pts: np.ndarray) -> float:
        """Occlusion-tolerant IoU of the convex hull of the projected points with the mask."""
        uv = self.pixels(pts)
        if uv is None or not np.isfinite(uv).all() or np.abs(uv).max() > 1e5:
            return 0.0
        self.canvas[:] = 0
        hull = cv2.convexHull(np.round(uv * 4).astype(np.int32))
        cv2.fillConvexPoly(self.canvas, hull, 1, lineType=cv2.LINE_8, shift=2)
        proj = self.canvas.astype(bool)
        tp = float((proj & self.own).sum())
        fp = float((proj & self.background).sum()) + _OCCLUDED_COST * float((proj & self.other).sum())
        # The hull may leave the window (the window is the mask's box grown by 60 %): count
        # what falls outside as background, estimated from the hull's area.
        outside = 0.0
        ch, cw = self.canvas.shape
        if not self.clipped and (uv.min() < 0 or uv[:, 0].max() > cw or uv[:, 1].max() > ch):
            outside = max(0.0, cv2.contourArea(hull.astype(np.float32) / 4.0) - float(proj.sum()))
        return tp / (self.n_own + fp + outside + 1e-9) if self.n_own else 0.0


def _circle(c: np.ndarray, r: float, n: int = 48) -> np.ndarray:
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return c + r * np.column_stack([np.cos(theta), np.sin(theta)])


def _rect(c: np.ndarray, yaw: float, w: float, d: float) -> np.ndarray:
    a = np.array([np.cos(yaw), np.sin(yaw)])
    b = np.array([-a[1], a[0]])
    return c + np.array([s * w / 2 * a + t * d / 2 * b for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def _prism(outline: np.ndarray, base_z: float, height: float) -> np.ndarray:
    n = len(outline)
    return np.vstack([np.column_stack([outline, np.full(n, base_z)]),
                      np.column_stack([outline, np.full(n, base_z + height)])])


def fit_prism(shape: str, footprint: np.ndarray, height: float, base_z: float, own: np.ndarray,
              others: np.ndarray, K: np.ndarray, cam_from_plane: np.ndarray,  # noqa: N803
              window: _Window | None = None) -> PrismFit:
    """Refine an upright prism's footprint and height so that its projection matches the mask.

    Args:
        shape: ``round`` or ``box``.
        footprint: Initial outline (plane frame, metres), e.g. from the contact curve.
        height: Initial height above ``base_z``, metres.
        base_z: Height of the surface it stands on (kept fixed), metres.
        own: H x W bool, the object's mask.
        others: H x W bool, the other objects' masks (they may hide part of this one).
        K: 3 x 3 intrinsics.
        cam_from_plane: 4 x 4 plane frame -> OpenCV camera.
        window: A precomputed window of ``own`` (internal, to share it between shapes).

    Returns:
        The :class:`PrismFit` (the initial prism when nothing fits better).
    """
    win = window or _Window(own, others, K, cam_from_plane)
    c0 = footprint.mean(0)
    size = float(np.ptp(footprint, axis=0).max())
    scale = max(size, height, 1e-3)
    if shape == "round":
        r0 = float(np.linalg.norm(footprint - c0, axis=1).mean())
        x0 = np.array([c0[0] / scale, c0[1] / scale, np.log(max(r0, 1e-4)), np.log(max(height, 1e-4))])

        def build(x: np.ndarray) -> tuple[np.ndarray, float]:
            return _circle(x[:2] * scale, float(np.exp(x[2])), 24), float(np.exp(x[3]))
        starts = [x0, x0 + np.array([0.0, 0.0, 0.0, np.log(0.6)])]
    else:
        edge = footprint[1] - footprint[0]
        yaw = float(np.arctan2(edge[1], edge[0]))
        w0 = float(np.linalg.norm(edge))
        d0 = float(np.linalg.norm(footprint[2] - footprint[1])) if len(footprint) > 2 else w0
        x0 = np.array([c0[0] / scale, c0[1] / scale, yaw, np.log(max(w0, 1e-4)), np.log(max(d0, 1e-4)),
                       np.log(max(height, 1e-4))])

        def build(x: np.ndarray) -> tuple[np.ndarray, float]:
            return _rect(x[:2] * scale, float(x[2]), float(np.exp(x[3])), float(np.exp(x[4]))), float(np.exp(x[5]))
        # The contact curve tends to underestimate how far back a box reaches: also start deeper
        # and lower, and from the square footprint.
        deeper = x0.copy()
        deeper[4] = np.log(max(d0, w0)) + np.log(1.5)
        deeper[5] = x0[5] + np.log(0.6)
        starts = [x0, deeper]

    def cost(x: np.ndarray) -> float:
        outline, h = build(x)
        return 1.0 - win.iou(_prism(outline, base_z, h))

    best_x, best_c = x0, cost(x0)
    for s in starts:
        simplex_step = np.full(len(s), 0.15)
        simplex_step[:2] = 0.1
        init = np.vstack([s] + [s + np.eye(len(s))[k] * simplex_step[k] for k in range(len(s))])
        res = minimize(cost, s, method="Nelder-Mead",
                       options={"initial_simplex": init, "xatol": 1e-3, "fatol": 1e-4, "maxfev": 400})
        if res.fun < best_c:
            best_x, best_c = res.x, float(res.fun)
    outline, h = build(best_x)
    if shape == "round":
        outline = _circle(best_x[:2] * scale, float(np.exp(best_x[2])))
    return PrismFit(shape=shape, footprint=outline, height=h, iou=1.0 - best_c)


def fit_best_prism(initial: dict[str, tuple[np.ndarray, float]], base_z: float, own: np.ndarray,
                   others: np.ndarray, K: np.ndarray, cam_from_plane: np.ndarray,  # noqa: N803
                   round_margin: float = 0.02) -> PrismFit:
    """Fit each candidate shape and keep the one whose projection matches the mask best.

    Args:
        initial: Shape (``round``, ``box``) -> (initial footprint, initial height).
        base_z: Height of the surface it stands on, metres.
        own: H x W bool, the object's mask.
        others: H x W bool, the other objects' masks.
        K: 3 x 3 intrinsics.
        cam_from_plane: 4 x 4 plane frame -> OpenCV camera.
        round_margin: A box must beat the cylinder by this much IoU to be chosen (it has
            two more degrees of freedom, so it fits any silhouette a little better).

    Returns:
        The best :class:`PrismFit`.
    """
    win = _Window(own, others, K, cam_from_plane)
    fits = {s: fit_prism(s, fp, h, base_z, own, others, K, cam_from_plane, win) for s, (fp, h) in initial.items()}
    if "round" in fits and "box" in fits:
        return fits["box"] if fits["box"].iou > fits["round"].iou + round_margin else fits["round"]
    return next(iter(fits.values()))
