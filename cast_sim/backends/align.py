"""Alignment of a generated mesh (its own canonical frame) to the observed partial cloud.

This replaces the paper's learned AlignGen (a point-cloud diffusion model) with a
classical search: scale from extents, a closed-form Umeyama similarity inside a
scaled ICP, and several rotation hypotheses about gravity because symmetric or
partly seen objects have several plausible fits. The winner has the smallest
Chamfer distance to the visible points, weighted by silhouette IoU in the photo
when the camera and the mask are given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from cast_sim.backends.options import AlignOptions
from cast_sim.geometry import PIXEL_CENTER, Raycaster, pixel_rays


@dataclass(frozen=True)
class Alignment:
    """A similarity transform ``world = scale * R @ canonical + t``.

    Attributes:
        scale: Uniform scale.
        rotation: 3x3 rotation.
        translation: 3-vector, metres.
        chamfer: Mean distance of the visible points to the aligned surface, metres.
        silhouette_iou: IoU of the aligned mesh's silhouette with the mask (None if not given).
        hypotheses: How many start rotations were tried.
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    chamfer: float
    silhouette_iou: float | None
    hypotheses: int

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 similarity (scale included, so not a ``world_from_object`` pose)."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """A copy of ``mesh`` moved into the world by this similarity."""
        out = mesh.copy()
        out.apply_transform(self.matrix)
        return out


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), N x 3 each."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sig, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    r = u @ np.diag(d) @ vt
    var = float((a**2).sum() / len(src))
    s = float((sig * d).sum() / var) if with_scale and var > 0 else 1.0
    return s, r, mu_d - s * r @ mu_s


def _closest(scene: Raycaster, pts: np.ndarray) -> np.ndarray:
    return scene.closest(pts)["points"].astype(np.float64)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _scaled_icp(scene: Raycaster, visible: np.ndarray, s: float, r: np.ndarray, t: np.ndarray,
                options: AlignOptions, iterations: int, trim: float) -> tuple[float, np.ndarray, np.ndarray, float]:
    prev = np.inf
    keep = max(3, round(trim * len(visible)))
    err = np.inf
    for _ in range(iterations):
        canon = (visible - t) @ r / s  # visible points in the mesh's canonical frame
        near = _closest(scene, canon)
        dist = np.linalg.norm(canon - near, axis=1) * s
        idx = np.argsort(dist)[:keep]
        err = float(dist[idx].mean())
        s, r, t = umeyama(near[idx], visible[idx])
        if abs(prev - err) < options.tolerance:
            break
        prev = err
    canon = (visible - t) @ r / s
    err = float((np.linalg.norm(canon - _closest(scene, canon), axis=1) * s).mean())
    return s, r, t, err


def _rotvec(omega: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(omega).as_matrix()


def _plane_icp(scene: Raycaster, visible: np.ndarray, s: float, r: np.ndarray, t: np.ndarray,
               options: AlignOptions, eye: np.ndarray | None = None,
               ) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Scaled point-to-plane ICP: Gauss-Newton on the distances along the surface normals."""
    centre = visible.mean(axis=0)
    for _ in range(options.plane_iterations):
        canon = (visible - t) @ r / s
        ans = scene.closest(canon)
        q = s * ans["points"].astype(np.float64) @ r.T + t  # closest surface points, world
        n = ans["primitive_normals"].astype(np.float64) @ r.T
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        arm = q - centre
        a = np.hstack([np.cross(arm, n), n, (arm * n).sum(axis=1, keepdims=True)])
        b = -((q - visible) * n).sum(axis=1)
        if eye is not None and (facing := ((eye - q) * n).sum(axis=1) > 0).sum() >= 7:
            a, b = a[facing], b[facing]  # seen points lie on camera-facing surface
        step, *_ = np.linalg.lstsq(a, b, rcond=None)
        rot = _rotvec(step[:3])
        grow = 1.0 + step[6]
        s, r, t = s * grow, rot @ r, grow * rot @ (t - centre) + centre + step[3:6]
        if np.abs(step).max() < 1e-7:
            break
    canon = (visible - t) @ r / s
    err = float((np.linalg.norm(canon - _closest(scene, canon), axis=1) * s).mean())
    return s, r, t, err


def _upright_icp(scene: Raycaster, visible: np.ndarray, s: float, yaw: float, t_xy: np.ndarray,
                 bottom: float, rest_z: float, iterations: int, trim: float,
                 eye: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Upright scaled point-to-plane ICP: Gauss-Newton over (yaw, x, y, log scale).

    The pose is ``world = s Rz(yaw) c + (x, y, rest_z - s * bottom)``: the canonical bottom
    height ``bottom`` stays on ``rest_z`` whatever the scale. Each step is linearised about
    the point under the current centre on the support, so scale and yaw leave the bottom
    where it is. With the camera centre ``eye``, a point is only matched to surface facing
    the camera: it was seen, so it cannot lie on the inside of a thin wall (a mug's or a
    bowl's), where the closest point often is after a few millimetres of offset.
    """
    keep = max(4, round(trim * len(visible)))
    t_xy = np.asarray(t_xy, float).copy()
    step_cap = np.array([np.radians(10.0), 0.01, 0.01, 0.1])  # yaw, x, y, log-scale per step
    for _ in range(iterations):
        r = _rot_z(yaw)
        t = np.array([t_xy[0], t_xy[1], rest_z - s * bottom])
        canon = (visible - t) @ r / s
        ans = scene.closest(canon)
        q = s * ans["points"].astype(np.float64) @ r.T + t
        n = ans["primitive_normals"].astype(np.float64) @ r.T
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        resid = ((q - visible) * n).sum(axis=1)
        order = np.argsort(np.abs(resid))
        if eye is not None:
            facing = ((eye - q) * n).sum(axis=1) > 0
            order = order[facing[order]] if facing.sum() >= 4 else order
        idx = order[:keep]
        pivot = np.array([*visible[:, :2].mean(axis=0), rest_z])
        arm = q - pivot
        # d q = dyaw * z x arm + (dx, dy, 0) + dlog_s * arm
        a = np.stack([n[:, 1] * arm[:, 0] - n[:, 0] * arm[:, 1], n[:, 0], n[:, 1],
                      (n * arm).sum(axis=1)], axis=1)
        step, *_ = np.linalg.lstsq(a[idx], -resid[idx], rcond=None)
        step = np.clip(step, -step_cap, step_cap)
        dyaw, grow = float(step[0]), float(np.exp(step[3]))
        # Apply about the pivot: p' = grow * Rz(dyaw) (p - pivot) + pivot + (dx, dy, 0).
        rz = _rot_z(dyaw)
        new_t = grow * rz @ (t - pivot) + pivot + np.array([step[1], step[2], 0.0])
        s, yaw, t_xy = s * grow, yaw + dyaw, new_t[:2]
        if np.abs(step).max() < 1e-7:
            break
    r = _rot_z(yaw)
    t = np.array([t_xy[0], t_xy[1], rest_z - s * bottom])
    canon = (visible - t) @ r / s
    err = float((np.linalg.norm(canon - _closest(scene, canon), axis=1) * s).mean())
    return s, r, t, err


def _yaw_of(r: np.ndarray) -> float:
    return float(np.arctan2(r[1, 0], r[0, 0]))


def _yaw_refine(mesh: trimesh.Trimesh, scene: Raycaster, visible: np.ndarray, s: float, r: np.ndarray,
                t: np.ndarray, options: AlignOptions, camera: tuple[np.ndarray, np.ndarray],
                mask: np.ndarray, extent: float, upright: tuple[float, float] | None = None,
                ) -> tuple[float, np.ndarray, np.ndarray, float]:
    def score(s: float, r: np.ndarray, t: np.ndarray, err: float) -> float:
        moved = mesh.copy()
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = s * r, t
        moved.apply_transform(m)
        return err / extent + options.silhouette_weight * (1.0 - silhouette_iou(moved, camera[0], camera[1], mask))

    pivot = visible.mean(axis=0)
    canon = (visible - t) @ r / s
    err0 = float((np.linalg.norm(canon - _closest(scene, canon), axis=1) * s).mean())
    best = (score(s, r, t, err0), s, r, t, err0)
    for d in np.radians(np.linspace(-options.yaw_refine_deg, options.yaw_refine_deg, 13)):
        if d == 0:
            continue
        rz = _rot_z(float(d))
        if upright is not None:
            bottom, rest_z = upright
            cand = _upright_icp(scene, visible, s, _yaw_of(rz @ r), (rz @ (t - pivot) + pivot)[:2],
                                bottom, rest_z, 15, 1.0, eye=camera[1][:3, 3])
            sc = score(*cand)
            if sc < best[0]:
                best = (sc, *cand)
            continue
        cand = _plane_icp(scene, visible, s, rz @ r, rz @ (t - pivot) + pivot,
                          AlignOptions(plane_iterations=15), camera[1][:3, 3]) if options.plane_iterations else (
            s, rz @ r, rz @ (t - pivot) + pivot, err0)
        sc = score(*cand)
        if sc < best[0]:
            best = (sc, *cand)
    return best[1], best[2], best[3], best[4]


def silhouette_iou(mesh_world: trimesh.Trimesh, K: np.ndarray, world_from_camera: np.ndarray,
                   mask: np.ndarray) -> float:
    """IoU of the mesh's silhouette seen by the camera with ``mask`` (H x W bool)."""
    h, w = mask.shape
    u, v = np.meshgrid(np.arange(w) + PIXEL_CENTER, np.arange(h) + PIXEL_CENTER)
    dirs = pixel_rays(u, v, K) @ world_from_camera[:3, :3].T
    origins = np.broadcast_to(world_from_camera[:3, 3], dirs.shape)
    rays = np.concatenate([origins, dirs], -1).astype(np.float32)
    hit = np.isfinite(Raycaster([mesh_world]).first_hit(rays))
    union = np.logical_or(hit, mask).sum()
    return float(np.logical_and(hit, mask).sum() / union) if union else 0.0


def align_to_points(
    mesh: trimesh.Trimesh,
    visible: np.ndarray,
    options: AlignOptions = AlignOptions(),  # noqa: B008 - frozen, shared
    camera: tuple[np.ndarray, np.ndarray] | None = None,
    mask: np.ndarray | None = None,
    rest_z: float | None = None,
) -> Alignment:
    """Fit a generated mesh (canonical frame, z up) to the visible world points.

    Args:
        mesh: The generator's mesh in its own canonical frame, z up.
        visible: N x 3 world points of the object seen by the camera (z up, support z = 0).
        options: See :class:`AlignOptions`.
        camera: Optional ``(K, world_from_camera)`` for the silhouette term.
        mask: Optional H x W bool object mask for the silhouette term.
        rest_z: Height of the surface the object rests on, for ``options.upright`` (None =
            the lowest visible point: where the object meets its support).

    Returns:
        The best :class:`Alignment` over all hypotheses.
    """
    visible = np.asarray(visible, dtype=np.float64)
    scene = Raycaster([mesh])
    lo, hi = mesh.bounds
    vlo, vhi = visible.min(axis=0), visible.max(axis=0)
    # Objects on a table are usually seen over their whole height; horizontal extents
    # of a partial view are only lower bounds.
    s0 = float((vhi[2] - vlo[2]) / max(hi[2] - lo[2], 1e-9))
    s0 = max(s0, float(np.max(vhi[:2] - vlo[:2]) / max(np.max(hi[:2] - lo[:2]), 1e-9)))
    centre = (lo + hi) / 2
    target = np.array([*visible[:, :2].mean(axis=0), vlo[2]])
    eye = None if camera is None else np.asarray(camera[1], float)[:3, 3]
    upright = (float(lo[2]), float(vlo[2]) if rest_z is None else float(rest_z)) if options.upright else None
    if upright is not None:
        target[2] = upright[1]
    results = []
    for k in range(options.yaw_hypotheses):
        r0 = _rot_z(2 * np.pi * k / options.yaw_hypotheses)
        t0 = target - s0 * r0 @ np.array([centre[0], centre[1], lo[2]])
        if upright is not None:
            results.append(_upright_icp(scene, visible, s0, _yaw_of(r0), t0[:2], *upright,
                                        options.icp_iterations, options.trim_fraction, eye))
        else:
            results.append(_scaled_icp(scene, visible, s0, r0, t0, options, options.icp_iterations,
                                       options.trim_fraction))
    results.sort(key=lambda res: res[3])
    if upright is not None:
        results = [_upright_icp(scene, visible, s, _yaw_of(r), t[:2], *upright,
                                options.refine_iterations, 1.0, eye)
                   for s, r, t, _ in results[: options.refine_best]]
    else:
        results = [_scaled_icp(scene, visible, s, r, t, options, options.refine_iterations, 1.0)
                   for s, r, t, _ in results[: options.refine_best]]
        if options.plane_iterations:
            results = [_plane_icp(scene, visible, s, r, t, options, eye) for s, r, t, _ in results]
    extent = float(np.linalg.norm(vhi - vlo)) or 1.0
    if camera is not None and mask is not None and options.yaw_refine_deg > 0:
        results = [_yaw_refine(mesh, scene, visible, s, r, t, options, camera, mask, extent, upright)
                   for s, r, t, _ in results]
    best = None
    for s, r, t, err in results:
        iou = None
        score = err / extent
        if camera is not None and mask is not None:
            moved = mesh.copy()
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = s * r, t
            moved.apply_transform(m)
            iou = silhouette_iou(moved, camera[0], camera[1], mask)
            score += options.silhouette_weight * (1.0 - iou)
        if best is None or score < best[0]:
            best = (score, Alignment(float(s), r, t, err, iou, options.yaw_hypotheses))
    assert best is not None
    return best[1]
