"""Instance segmentation of RGB-D points standing on the support plane (no masks given).

The embedded default when a depth map is given without masks. It works on the
world-frame point map (z up, the support plane at z = 0):

1. drop the plane (``z < plane_clearance``) and everything below it;
2. cluster the rest with open3d DBSCAN on a voxel grid and copy each voxel's
   label back to its pixels;
3. split clusters that hold several touching objects, each split guarded by a
   geometric coherence check so single objects stay whole:

   - depth discontinuities: image regions of a cluster separated by depth jumps
     that are each large and reach the cluster's outline (an object in front of
     another) become separate objects;
   - height layers: a horizontal surface at height ``h`` that extends well beyond
     the footprint of what rises above ``h`` is a support (plate, book) with an
     object standing on it;
   - paint: colour classes (k-means, as many as the BIC prefers, shades of one
     chromaticity joined) cut the cluster into regions continuous in depth; regions
     meeting across a smooth boundary or a convex crease (a two-tone body, the faces
     of one box), or of one paint at one level, are one object, and the rest meet at
     a step or a concave crease (a box on a box, fruit in a bowl, a can in a tray).
     Each object stands on the cluster's ground or over another's footprint; one that
     does neither (a handle, a band) rejoins its neighbour;

4. clean the label image (one connected component per id where possible, small
   holes filled) and drop clusters too small to simulate, with a warning.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.cluster.vq import ClusterError, kmeans2
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import InputError
from cast_sim.reconstruct.options import SegmentOptions

log = logging.getLogger(__name__)

# Tuned constants of the mask-free segmentation (lengths in metres).
EPS_SPACINGS = 4.0
"""The adaptive DBSCAN radius is this many neighbour spacings ..."""
EPS_RANGE = (0.008, 0.03)
"""... clamped to this range."""
DEFAULT_SPACING = 0.003
"""Neighbour spacing assumed when no two neighbouring pixels are both above the plane."""
MAX_SPLIT_DEPTH = 6
"""A cluster is split at most this many times over (each part may split again)."""
HORIZONTAL_NZ = 0.95
"""A pixel whose normal's z component exceeds this (in magnitude) is on a horizontal surface."""
LAYER_BIN = 0.003
"""Height histogram bin of the horizontal surfaces searched for a support layer."""
SUPPORT_RING_AREA = 0.3
"""A support's visible top around what stands on it covers at least this share of the
area of what stands on it (a mug handle's top or a bowl's inner floor do not)."""
SUPPORT_SURROUNDS = 0.25
"""At least this share of what stands on a support lies within the hull of its visible top."""
COLOUR_SAMPLES = 4000
"""Pixels (subsampled) the colour k-means is fitted on."""
MAX_COLOURS = 5
"""At most this many colour classes are fitted to one cluster (how many, the BIC says)."""
SAME_LEVEL = 0.5
"""Two pieces of one paint that do not meet are one object when their height ranges overlap
by this share of the shorter."""
RESTING_LOW = 10
"""A colour region's lowest this-percent of points are where it rests on what holds it."""
RESTING_SHARE = 0.5
"""A region rests on another when this share of its lowest points stands over the other's
footprint."""
SLIVER_RATIO = 10
"""A piece at most 1/this of its neighbour's size is a sliver of it (the tip of a handle)."""


@dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment_rgbd`.

    Attributes:
        masks: H x W uint16 label image: 0 = background or plane, 1..n objects,
            ids dense and ordered left to right by the mask's mean column.
        warnings: Human-readable notes about what was dropped or uncertain.
    """

    masks: np.ndarray
    warnings: tuple[str, ...]


@dataclass(frozen=True)
class _Context:
    """Per-image arrays shared by the splitters (flattened to H*W)."""

    shape: tuple[int, int]
    points: np.ndarray  # (H*W, 3) world points (NaN where invalid)
    normals: np.ndarray  # (H*W, 3) unit normals, NaN where not estimable
    colour: np.ndarray  # (H*W, 3) colour features
    jump: np.ndarray  # (H, W) bool: the pixel has a depth jump to a 4-neighbour
    above: np.ndarray  # (H, W) bool: valid point above the plane
    spacing: float  # median distance between neighbouring pixels' points (m)
    eps: float  # DBSCAN radius (m)
    options: SegmentOptions


def segment_rgbd(
    points_world: np.ndarray,
    photo: np.ndarray,
    valid: np.ndarray | None = None,
    options: SegmentOptions = SegmentOptions(),
) -> Segmentation:
    """Segment the objects standing on the support plane from a world-frame point map.

    Args:
        points_world: H x W x 3 points in the world frame (z up, support plane z = 0),
            NaN where depth is missing.
        photo: H x W x 3 uint8 RGB photo registered with the points.
        valid: Optional H x W bool; False marks pixels to ignore.
        options: Segmentation options.

    Returns:
        The label image and the warnings (dropped clusters and their sizes).

    Raises:
        InputError: The arrays do not have the expected shapes or types.
    """
    points, photo, valid = _check_inputs(points_world, photo, valid)
    h, w = points.shape[:2]
    diag = Diagnostics(log)
    ok = valid & np.isfinite(points).all(axis=2)
    above = ok & (points[..., 2] > options.plane_clearance)
    if not above.any():
        diag.warn("no depth points above the support plane: no object segmented")
        return Segmentation(np.zeros((h, w), np.uint16), diag.messages)

    pts = np.where(ok[..., None], points, np.nan)
    spacing = _neighbour_spacing(pts, above)
    eps = options.cluster_eps or float(np.clip(EPS_SPACINGS * spacing, EPS_RANGE[0], EPS_RANGE[1]))
    ctx = _Context(
        shape=(h, w),
        points=pts.reshape(-1, 3),
        normals=_pixel_normals(pts, eps).reshape(-1, 3),
        colour=_colour_features(photo).reshape(-1, 3),
        jump=_depth_jumps(pts, above, eps),
        above=above,
        spacing=spacing,
        eps=eps,
        options=options,
    )

    clusters, leftovers = _dbscan_clusters(ctx)
    segments = _leftover_blobs(ctx, leftovers)
    work = [(c, 0) for c in clusters]
    while work:
        idx, depth = work.pop()
        parts = _split(ctx, idx) if depth < MAX_SPLIT_DEPTH else None
        if parts is None:
            segments.append(idx)
        else:
            work.extend((p, depth + 1) for p in parts)

    labels = np.zeros(h * w, np.int32)
    for k, idx in enumerate(segments, start=1):
        labels[idx] = k
    labels = _clean(ctx, labels.reshape(h, w))
    masks = _filter_and_order(ctx, labels, diag)
    return Segmentation(masks, diag.messages)


# ----------------------------------------------------------------------------- inputs


def _check_inputs(
    points_world: np.ndarray, photo: np.ndarray, valid: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points = np.asarray(points_world, dtype=np.float64)
    if points.ndim != 3 or points.shape[2] != 3:
        raise InputError(None, f"points_world must be H x W x 3, got shape {points.shape}")
    photo = np.asarray(photo)
    if photo.shape[:2] != points.shape[:2] or photo.ndim != 3 or photo.shape[2] < 3:
        raise InputError(
            None, f"photo must be H x W x 3 matching points {points.shape[:2]}, got {photo.shape}"
        )
    if photo.dtype != np.uint8:
        raise InputError(None, f"photo must be uint8, got {photo.dtype}")
    if valid is None:
        valid = np.ones(points.shape[:2], bool)
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != points.shape[:2]:
        raise InputError(None, f"valid must be H x W {points.shape[:2]}, got {valid.shape}")
    return points, np.ascontiguousarray(photo[..., :3]), valid


# ------------------------------------------------------------------------ image features


def _neighbour_spacing(pts: np.ndarray, above: np.ndarray) -> float:
    d = np.linalg.norm(pts[:, 1:] - pts[:, :-1], axis=2)
    both = above[:, 1:] & above[:, :-1]
    d = d[both]
    return float(np.median(d)) if d.size else DEFAULT_SPACING


def _nan_box_mean(pts: np.ndarray, k: int) -> np.ndarray:
    ok = np.isfinite(pts).all(axis=2).astype(np.float32)
    filled = np.where(ok[..., None] > 0, pts, 0.0).astype(np.float32)
    num = cv2.boxFilter(filled, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(ok, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den[..., None]
    out[ok == 0] = np.nan
    return out.astype(np.float64)


def _pixel_normals(pts: np.ndarray, eps: float) -> np.ndarray:
    """Normals from central differences (2 px) of the smoothed point map.

    The cross product of the image-axis tangents has a consistent orientation for
    every visible surface (away from the camera, into the surface), so signed dot
    products compare them.
    """
    s = 2
    sm = _nan_box_mean(pts, 5)
    n = np.full_like(sm, np.nan)
    du = sm[s:-s, 2 * s:] - sm[s:-s, : -2 * s]
    dv = sm[2 * s:, s:-s] - sm[: -2 * s, s:-s]
    cr = np.cross(du, dv)
    norm = np.linalg.norm(cr, axis=2, keepdims=True)
    # A tangent longer than the DBSCAN radius straddles a depth jump: no normal there.
    bad = (np.linalg.norm(du, axis=2) > 2 * eps) | (np.linalg.norm(dv, axis=2) > 2 * eps)
    with np.errstate(invalid="ignore", divide="ignore"):
        cr = cr / norm
    cr[bad | ~np.isfinite(norm[..., 0]) | (norm[..., 0] == 0)] = np.nan
    n[s:-s, s:-s] = cr
    return n


def _colour_features(photo: np.ndarray) -> np.ndarray:
    """100 x rgb chromaticity (shading invariant) plus a quarter of CIE L*."""
    rgb = photo.astype(np.float32)
    total = rgb.sum(axis=2, keepdims=True) + 1.0
    chroma = 100.0 * rgb[..., :2] / total
    lab = cv2.cvtColor(rgb / 255.0, cv2.COLOR_RGB2Lab)
    return np.concatenate([chroma, 0.25 * lab[..., :1]], axis=2).astype(np.float64)


def _depth_jumps(pts: np.ndarray, above: np.ndarray, eps: float) -> np.ndarray:
    """Pixels whose 3D distance to a valid 4-neighbour exceeds the DBSCAN radius."""
    jump = np.zeros(above.shape, bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        d = np.linalg.norm(pts[tuple(a)] - pts[tuple(b)], axis=2)
        j = (d > eps) & above[tuple(a)] & above[tuple(b)]
        jump[tuple(a)] |= j
        jump[tuple(b)] |= j
    return jump


# ---------------------------------------------------------------------------- clustering


def _dbscan_clusters(ctx: _Context) -> tuple[list[np.ndarray], np.ndarray]:
    """DBSCAN on voxel centroids; returns pixel-index arrays per cluster and leftovers."""
    idx = np.flatnonzero(ctx.above.ravel())
    p = ctx.points[idx]
    voxel = ctx.eps / 2.0
    keys = np.floor(p / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse = np.unique(flat, return_inverse=True)
    n_vox = int(inverse.max()) + 1
    counts = np.bincount(inverse, minlength=n_vox).astype(float)
    centroids = np.stack(
        [np.bincount(inverse, weights=p[:, i], minlength=n_vox) / counts for i in range(3)], axis=1
    )
    import open3d as o3d  # lazily: docs/conventions.md, Imports

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centroids))
    vlab = np.asarray(pcd.cluster_dbscan(eps=ctx.eps, min_points=ctx.options.min_points))
    noise = vlab < 0
    if noise.any() and (~noise).any():
        # Border voxels DBSCAN left as noise join the nearest cluster when close enough.
        tree = cKDTree(centroids[~noise])
        dist, near = tree.query(centroids[noise], distance_upper_bound=2 * ctx.eps)
        fixed = np.where(np.isfinite(dist), vlab[~noise][np.minimum(near, (~noise).sum() - 1)], -1)
        vlab = vlab.copy()
        vlab[noise] = fixed
    plab = vlab[inverse]
    clusters = [idx[plab == k] for k in range(int(vlab.max()) + 1) if (plab == k).any()]
    return clusters, idx[plab < 0]


def _leftover_blobs(ctx: _Context, leftovers: np.ndarray) -> list[np.ndarray]:
    """Image blobs of DBSCAN noise large enough to deserve a verdict (and a warning)."""
    if leftovers.size == 0:
        return []
    m = _mask_of(ctx, leftovers).astype(np.uint8)
    n, comp = cv2.connectedComponents(m, connectivity=8)
    flat = comp.ravel()
    blobs = [np.flatnonzero(flat == c) for c in range(1, n)]
    keep = [b for b in blobs if b.size >= max(5, ctx.options.min_pixels // 10)]
    if len(keep) < len(blobs):
        log.debug("ignored %d isolated noise blobs", len(blobs) - len(keep))
    return keep


# ----------------------------------------------------------------------------- splitting


def _split(ctx: _Context, idx: np.ndarray) -> list[np.ndarray] | None:
    opts = ctx.options
    if idx.size < 2 * opts.min_pixels:
        return None
    if opts.split_by_depth and (parts := _split_depth(ctx, idx)) is not None:
        return parts
    if opts.split_by_height and (parts := _split_height(ctx, idx)) is not None:
        return parts
    if opts.split_by_colour and (parts := _split_colour(ctx, idx)) is not None:
        return parts
    return None


def _mask_of(ctx: _Context, idx: np.ndarray) -> np.ndarray:
    m = np.zeros(ctx.shape[0] * ctx.shape[1], bool)
    m[idx] = True
    return m.reshape(ctx.shape)


def _extent(points: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(points, [2, 98], axis=0)
    return hi - lo


def _assign_rest(ctx: _Context, idx: np.ndarray, parts: list[np.ndarray]) -> list[np.ndarray]:
    """Give every pixel of ``idx`` not in ``parts`` to the part nearest in 3D."""
    taken = np.concatenate(parts)
    rest = np.setdiff1d(idx, taken, assume_unique=True)
    if rest.size == 0:
        return parts
    owner = np.concatenate([np.full(p.size, k) for k, p in enumerate(parts)])
    _, near = cKDTree(ctx.points[taken]).query(ctx.points[rest])
    rest_owner = owner[near]
    return [np.concatenate([p, rest[rest_owner == k]]) for k, p in enumerate(parts)]


def _pixel_graph_components(ctx: _Context, idx: np.ndarray,
                             classes: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """Components of the cluster's 4-neighbour pixel graph, cut where depth jumps (and,
    given ``classes`` per pixel of ``idx``, where the class changes)."""
    h, w = ctx.shape
    pos = np.full(h * w, -1, np.int64)
    pos[idx] = np.arange(idx.size)
    v, u = np.divmod(idx, w)
    rows, cols = [], []
    for dv, du in ((0, 1), (1, 0)):
        ok = (v + dv < h) & (u + du < w)
        a = idx[ok]
        b = a + dv * w + du
        pb = pos[b]
        keep = pb >= 0
        a, b, pb = a[keep], b[keep], pb[keep]
        close = np.linalg.norm(ctx.points[a] - ctx.points[b], axis=1) <= ctx.eps
        if classes is not None:
            close &= classes[pos[a]] == classes[pb]
        rows.append(pos[a][close])
        cols.append(pb[close])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size, np.int8), (r, c)), shape=(idx.size, idx.size))
    return connected_components(graph, directed=False)


def _split_depth(ctx: _Context, idx: np.ndarray) -> list[np.ndarray] | None:
    """Split image regions of a cluster that only meet across depth jumps."""
    opts = ctx.options
    n, comp = _pixel_graph_components(ctx, idx)
    if n < 2:
        return None
    sizes = np.bincount(comp, minlength=n)
    big = [k for k in range(n) if sizes[k] >= max(opts.min_pixels, 0.2 * idx.size)]
    if len(big) < 2:
        return None
    outside = ~_mask_of(ctx, idx)
    kernel = np.ones((5, 5), np.uint8)
    majors = []
    for k in big:
        pix = idx[comp == k]
        region = _mask_of(ctx, pix)
        ring = cv2.dilate(region.astype(np.uint8), kernel).astype(bool) & ~region
        # A region enclosed by the rest of the cluster is seen through a hole (the
        # body behind a mug handle), not a separate object.
        open_ = ring.any() and (ring & outside).sum() >= 0.2 * ring.sum()
        if open_ and np.max(_extent(ctx.points[pix])) >= opts.min_extent:
            majors.append(pix)
    if len(majors) < 2:
        return None
    return _assign_rest(ctx, idx, majors)


def _in_hull(hull: ConvexHull, query: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Points inside the 2D convex hull (its facet half-planes), grown by ``margin``."""
    eq = hull.equations
    return (query @ eq[:, :2].T + eq[:, 2] <= margin).all(axis=1)


def _split_height(ctx: _Context, idx: np.ndarray) -> list[np.ndarray] | None:
    """Split an object standing on a wider flat support (a step in the height map)."""
    opts = ctx.options
    p = ctx.points[idx]
    nz = ctx.normals[idx, 2]
    horiz = np.abs(np.nan_to_num(nz)) > HORIZONTAL_NZ
    z = p[:, 2]
    if horiz.sum() < opts.min_pixels // 4:
        return None
    tol = max(0.004, 1.5 * ctx.spacing)
    bins = np.arange(opts.plane_clearance, z.max() + LAYER_BIN, LAYER_BIN)
    if bins.size < 4:
        return None
    hist, edges = np.histogram(z[horiz], bins=bins)
    smooth = np.convolve(hist, [1, 2, 1], mode="same") / 4.0
    peaks = [
        i for i in range(len(smooth))
        if smooth[i] >= max(30, opts.min_pixels / 4)
        and smooth[i] >= smooth[max(i - 1, 0)] and smooth[i] >= smooth[min(i + 1, len(smooth) - 1)]
    ]
    cell = max(0.005, 2 * ctx.spacing)
    for i in peaks:  # lowest support first; the parts are split again if needed
        h = 0.5 * (edges[i] + edges[i + 1])
        surface = horiz & (np.abs(z - h) < tol)
        upper = z > h + max(2 * tol, opts.plane_clearance)
        if upper.sum() < opts.min_pixels or z[upper].max() - h < opts.min_extent:
            continue
        up_xy = p[upper, :2]
        try:
            hull = ConvexHull(up_xy)
        except QhullError:
            continue
        hull_area = float(hull.volume)
        in_column = _in_hull(hull, p[:, :2])
        ring = surface & ~in_column
        if ring.sum() < opts.min_pixels / 2:
            continue
        cells = np.unique(np.floor(p[ring, :2] / cell).astype(np.int64), axis=0)
        ring_area = len(cells) * cell * cell
        # A support is wide: its visible top reaches well beyond what stands on it
        # (a mug handle's top or a bowl's inner floor do not).
        if ring_area < SUPPORT_RING_AREA * hull_area:
            continue
        # Something standing on a support stands within its outline, which the visible top
        # surrounds on several sides; an L-bracket's upright arm rises from the end of its
        # flat arm, beside the surface rather than within it.
        try:
            ring_hull = ConvexHull(p[ring, :2])
        except QhullError:
            continue
        if _in_hull(ring_hull, up_xy, margin=tol).mean() < SUPPORT_SURROUNDS:
            continue
        top = in_column & ~(surface & _joined_to(ctx, idx, surface, ring))
        lower = ~top
        if top.sum() < opts.min_pixels or lower.sum() < opts.min_pixels:
            continue
        if np.max(_extent(p[lower])[:2]) < opts.min_extent:
            continue
        return [idx[top], idx[lower]]
    return None


def _joined_to(ctx: _Context, idx: np.ndarray, region: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """The pixels of ``region`` (a mask over ``idx``) in image components that hold ``seed``.

    A support's top under what stands on it is hidden, so level surface seen inside the
    standing object's outline and cut off from the visible ring is that object's own (a
    mug's inner floor, level with the plate's top), not the support's.
    """
    labels, _ = ndimage.label(_mask_of(ctx, idx[region]), structure=np.ones((3, 3), bool))
    flat = labels.reshape(-1)
    keep = np.unique(flat[idx[seed & region]])
    return np.isin(flat[idx], keep[keep > 0])


def _gaussian_loglik(x: np.ndarray) -> float:
    n, d = x.shape
    cov = np.cov(x, rowvar=False) + 1e-3 * np.eye(d)
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * n * (d * np.log(2 * np.pi) + logdet + d)


def _split_colour(ctx: _Context, idx: np.ndarray) -> list[np.ndarray] | None:
    """Split a cluster into its colour regions where their boundaries are geometric ones.

    The colours are classes of a k-means (how many, the BIC says); each class's image
    regions that are continuous in depth are candidate objects. Regions whose common
    boundary is smooth or a convex crease (a two-tone body, a label, the faces of a box)
    are one object, and so are regions of one paint at one level (seen around what stands
    before them); the rest meet at a step or a concave crease. Each object must stand on
    the cluster's ground or over another's footprint (a box on a box, fruit in a bowl, a
    can in a tray); one that does neither (a handle, a band) rejoins the object it borders
    most.
    """
    opts = ctx.options
    classes = _colour_classes(ctx, idx)
    if classes is None:
        return None
    n, comp = _pixel_graph_components(ctx, idx, classes)
    sizes = np.bincount(comp, minlength=n)
    # Fragments (a strip of a box's top beside what stands on it) take part, specks do not.
    regions = [k for k in range(n) if sizes[k] >= max(opts.min_pixels // 10, 5)]
    if sum(sizes[k] >= opts.min_pixels for k in regions) < 2:
        return None
    pieces = [idx[comp == k] for k in regions]
    group = list(range(len(pieces)))

    def find(i: int) -> int:
        while group[i] != i:
            group[i] = group[group[i]]
            i = group[i]
        return i

    region_class = [int(np.bincount(classes[comp == k]).argmax()) for k in regions]
    heights = [np.percentile(ctx.points[p, 2], [2, 98]) for p in pieces]
    touching = _touching_pairs(ctx, pieces)
    for i in range(len(pieces)):
        for j in range(i + 1, len(pieces)):
            if (i, j) in touching:
                shared, disc = _boundary(ctx, pieces[i], pieces[j])
                if shared and disc < opts.min_discontinuous_boundary:
                    group[find(i)] = find(j)
            if region_class[i] == region_class[j] and _level(heights[i], heights[j]):
                group[find(i)] = find(j)
    objects = [o for o in _grouped(pieces, [find(i) for i in range(len(pieces))])
               if o.size >= opts.min_pixels and np.max(_extent(ctx.points[o])) >= opts.min_extent]
    if len(objects) < 2:
        return None
    objects = _rejoin_unsupported(ctx, idx, objects)
    if objects is None or len(objects) < 2:
        return None
    return _assign_rest(ctx, idx, objects)


def _colour_classes(ctx: _Context, idx: np.ndarray) -> np.ndarray | None:
    """Paint class per pixel of ``idx`` (k-means classes, k by BIC, those of one
    chromaticity joined, speckle at shading edges smoothed), or None for one paint."""
    opts = ctx.options
    feats = ctx.colour[idx]
    rng = np.random.default_rng(opts.seed)
    sample = feats[rng.choice(idx.size, size=min(idx.size, COLOUR_SAMPLES), replace=False)]
    d = sample.shape[1]
    per_class = d + d * (d + 1) / 2
    best_bic = -2 * _gaussian_loglik(sample) + per_class * np.log(len(sample))
    best = None
    distinct = len(np.unique(sample, axis=0))
    for k in range(2, min(MAX_COLOURS, distinct) + 1):
        try:
            centres, lab = kmeans2(sample, k, minit="++", seed=opts.seed, missing="raise")
        except ClusterError:  # a class emptied: the colours hold fewer than k
            break
        counts = np.bincount(lab, minlength=k)
        if counts.min() < 10:
            break
        ll = sum(_gaussian_loglik(sample[lab == c]) + counts[c] * np.log(counts[c] / len(sample))
                 for c in range(k))
        bic = -2 * ll + (k * per_class + k - 1) * np.log(len(sample))
        if bic >= best_bic:
            break
        best_bic, best = bic, centres
    if best is None:
        return None
    # Classes of one chromaticity are shades of one paint (lit and shadowed faces).
    paint = list(range(len(best)))
    for a in range(len(best)):
        for b in range(a + 1, len(best)):
            if np.linalg.norm(best[a, :2] - best[b, :2]) < opts.shade_chroma:
                old, new = paint[b], paint[a]
                paint = [new if p == old else p for p in paint]
    if len(set(paint)) < 2:
        return None
    _, paint_of = np.unique(paint, return_inverse=True)
    nearest = paint_of[np.argmin(np.linalg.norm(feats[:, None, :] - best[None], axis=2), axis=1)]
    # Majority over a 5x5 window inside the cluster removes speckle at shading edges.
    h, w = ctx.shape
    votes = []
    for c in range(int(paint_of.max()) + 1):
        v = np.zeros(h * w, np.float32)
        v[idx[nearest == c]] = 1.0
        votes.append(cv2.boxFilter(v.reshape(h, w), -1, (5, 5), normalize=False).ravel()[idx])
    return np.argmax(np.stack(votes, axis=1), axis=1)


def _touching_pairs(ctx: _Context, pieces: list[np.ndarray]) -> set[tuple[int, int]]:
    """Pairs (i < j) of pieces that are 8-neighbours somewhere in the image."""
    h, w = ctx.shape
    owner = np.full((h + 2, w + 2), -1, np.int64)
    for i, p in enumerate(pieces):
        v, u = np.divmod(p, w)
        owner[v + 1, u + 1] = i
    pairs: set[tuple[int, int]] = set()
    centre = owner[1:-1, 1:-1]
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        other = owner[1 + dv:h + 1 + dv, 1 + du:w + 1 + du]
        both = (centre >= 0) & (other >= 0) & (centre != other)
        a, b = centre[both], other[both]
        pairs.update(zip(np.minimum(a, b).tolist(), np.maximum(a, b).tolist(), strict=True))
    return pairs


def _level(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two height ranges (low, high) overlap by at least half the shorter: pieces of
    one paint at one level are one thing seen around what stands before it; a box of the
    paint of the book under its neighbour is not."""
    overlap = min(a[1], b[1]) - max(a[0], b[0])
    return bool(overlap >= SAME_LEVEL * min(a[1] - a[0], b[1] - b[0]))


def _grouped(pieces: list[np.ndarray], roots: list[int]) -> list[np.ndarray]:
    return [np.concatenate([p for p, r in zip(pieces, roots, strict=True) if r == root])
            for root in sorted(set(roots))]


def _rejoin_unsupported(ctx: _Context, idx: np.ndarray, objects: list[np.ndarray]) -> list[np.ndarray] | None:
    """Objects that stand on the cluster's ground or over another's footprint
    (:func:`_rests_on`); each other one joins the object it borders most (None when it
    borders none)."""
    z_floor = np.percentile(ctx.points[idx, 2], 2)
    height = np.percentile(ctx.points[idx, 2], 98) - z_floor
    objects = list(objects)
    changed = True
    while changed and len(objects) > 1:
        changed = False
        for i, part in enumerate(objects):
            if np.percentile(ctx.points[part, 2], 2) <= z_floor + max(0.01, 0.15 * height):
                continue
            others = [o for j, o in enumerate(objects) if j != i]
            if any(_rests_on(ctx, part, o) for o in others):
                continue
            shared = [_boundary(ctx, part, o)[0] for o in others]
            if max(shared) == 0:
                return None
            target = others[int(np.argmax(shared))]
            objects = [o for o in others if o is not target] + [np.concatenate([target, part])]
            changed = True
            break
    return objects


def _rests_on(ctx: _Context, upper: np.ndarray, lower: np.ndarray) -> bool:
    """Whether ``upper``'s lowest points stand over ``lower``'s footprint (the outline of
    its points seen from above, grown by the cluster radius), with ``lower`` reaching
    below them: a box on a box, fruit in a bowl. A handle stands out beside its cup."""
    p = ctx.points[upper]
    low = p[p[:, 2] <= np.percentile(p[:, 2], RESTING_LOW)]
    q = ctx.points[lower]
    if np.percentile(q[:, 2], RESTING_LOW) >= np.median(low[:, 2]):
        return False
    try:
        footprint = ConvexHull(q[:, :2])
    except QhullError:
        return False
    return bool(_in_hull(footprint, low[:, :2], margin=ctx.eps).mean() >= RESTING_SHARE)


def _boundary(ctx: _Context, a: np.ndarray, b: np.ndarray) -> tuple[int, float]:
    """The image boundary between regions a and b: its length in pixels (0 when they do
    not meet) and the fraction of it that is a step or a concave crease.

    A convex crease (each side's surface behind the other's plane: two faces of one box)
    joins the faces of one solid; a concave one (each in front of the other's: a box
    standing on another, a can against a tray's wall) or a step (one in front of the
    other's plane on both sides: an object before another) parts two.
    """
    h, w = ctx.shape
    k = (7, 7)
    # Only the window around the two regions (and the filters' reach) matters.
    v, u = np.divmod(np.concatenate([a, b]), w)
    rows = slice(max(int(v.min()) - 8, 0), min(int(v.max()) + 9, h))
    cols = slice(max(int(u.min()) - 8, 0), min(int(u.max()) + 9, w))
    pts = ctx.points.reshape(h, w, 3)[rows, cols]
    nrm = ctx.normals.reshape(h, w, 3)[rows, cols]
    nrm_ok = np.isfinite(nrm).all(axis=2)
    local = []
    for part in (a, b):
        m = np.zeros(pts.shape[:2], bool)
        pv, pu = np.divmod(part, w)
        m[pv - rows.start, pu - cols.start] = True
        mn = (m & nrm_ok).astype(np.float32)
        ns = cv2.boxFilter(np.where(mn[..., None] > 0, nrm, 0).astype(np.float32), -1, k,
                           normalize=False)
        ps = cv2.boxFilter(np.where(m[..., None], pts, 0).astype(np.float32), -1, k,
                           normalize=False)
        cnt_n = cv2.boxFilter(mn, -1, k, normalize=False)
        cnt_p = cv2.boxFilter(m.astype(np.float32), -1, k, normalize=False)
        local.append((m, ns, ps / np.maximum(cnt_p, 1)[..., None], cnt_n, cnt_p))
    ma, mb = local[0][0], local[1][0]
    kernel = np.ones((3, 3), np.uint8)
    border = (ma & cv2.dilate(mb.astype(np.uint8), kernel).astype(bool)) | (
        mb & cv2.dilate(ma.astype(np.uint8), kernel).astype(bool)
    )
    border &= (local[0][3] >= 5) & (local[1][3] >= 5) & (local[0][4] >= 5) & (local[1][4] >= 5)
    if border.sum() < 5:
        return 0, 0.0
    na = local[0][1][border]
    nb = local[1][1][border]
    na /= np.linalg.norm(na, axis=1, keepdims=True)
    nb /= np.linalg.norm(nb, axis=1, keepdims=True)
    cos = np.clip((na * nb).sum(axis=1), -1, 1)
    delta = local[1][2][border] - local[0][2][border]
    along_a, along_b = (na * delta).sum(axis=1), (nb * delta).sum(axis=1)
    offset = np.maximum(np.abs(along_a), np.abs(along_b))
    step = max(0.0025, ctx.spacing)
    # The normals point into the surfaces (away from the camera).
    convex = (along_a > 0) & (along_b < 0)
    disc = ~convex & ((cos < np.cos(np.radians(ctx.options.crease_angle_deg))) | (offset > step))
    return int(border.sum()), float(disc.mean())


# ------------------------------------------------------------------------------ cleanup


def _clean(ctx: _Context, labels: np.ndarray) -> np.ndarray:
    """One image component per id where possible, small holes filled."""
    opts = ctx.options
    out = labels.copy()
    kernel = np.ones((3, 3), np.uint8)
    sizes = np.bincount(out.ravel(), minlength=int(out.max()) + 1)
    for k in np.argsort(sizes):
        sliver_possible = SLIVER_RATIO * sizes[k] <= sizes[1:].max()
        if k == 0 or sizes[k] == 0 or (sizes[k] >= opts.min_pixels and not sliver_possible):
            continue
        # A small piece touching an object in the image and in 3D (a thin rim, a mug's
        # floor seen through its opening) belongs to it; an isolated speck stays alone.
        # A sliver much smaller than its neighbour (the tip of a handle seen past the
        # body) may be a little farther away in 3D.
        m = out == k
        ring = cv2.dilate(m.astype(np.uint8), kernel, iterations=2).astype(bool) & ~m
        flat_pts = ctx.points.reshape(*ctx.shape, 3)
        mine = flat_pts[m]
        best, best_d = 0, np.inf
        for j in np.unique(out[ring]):
            if j in (0, k):
                continue
            window = cv2.dilate(m.astype(np.uint8), kernel, iterations=8).astype(bool)
            theirs = flat_pts[window & (out == j)]
            d = float(cKDTree(theirs).query(mine)[0].min())
            sliver = SLIVER_RATIO * sizes[k] <= sizes[j]
            reach = 4.0 * ctx.eps if sliver else 2.0 * ctx.eps if sizes[k] < opts.min_pixels else 0.0
            if d < min(best_d, reach):
                best, best_d = int(j), d
        if best:
            out[m] = best
            sizes[best] += sizes[k]
            sizes[k] = 0
    for k in range(1, int(labels.max()) + 1):
        m = out == k
        if not m.any():
            continue
        n, comp, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
        if n > 2:
            main = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            for c in range(1, n):
                if c == main or stats[c, cv2.CC_STAT_AREA] >= opts.min_pixels:
                    continue  # large fragments are the same object seen past an occluder
                frag = comp == c
                ring = cv2.dilate(frag.astype(np.uint8), kernel).astype(bool) & ~frag
                neigh = out[ring]
                neigh = neigh[(neigh != 0) & (neigh != k)]
                out[frag] = np.bincount(neigh).argmax() if neigh.size else k
        # Fill holes made of missing depth or unlabelled points, never of visible plane.
        m = out == k
        vs, us = np.nonzero(m)
        if vs.size == 0:
            continue
        box = (slice(vs.min(), vs.max() + 1), slice(us.min(), us.max() + 1))
        holes = np.zeros_like(m)
        holes[box] = ndimage.binary_fill_holes(m[box]) & ~m[box]
        if holes.any():
            hn, hcomp = cv2.connectedComponents(holes.astype(np.uint8), connectivity=4)
            for c in range(1, hn):
                hole = hcomp == c
                if hole.sum() <= opts.min_pixels and not (ctx.above[hole] == 0).all() and (
                    out[hole] == 0
                ).all() and not _shows_plane(ctx, hole):
                    out[hole] = k
    return out


def _shows_plane(ctx: _Context, region: np.ndarray) -> bool:
    z = ctx.points.reshape(*ctx.shape, 3)[..., 2][region]
    z = z[np.isfinite(z)]
    return bool(z.size and (z <= ctx.options.plane_clearance).mean() > 0.5)


def _filter_and_order(ctx: _Context, labels: np.ndarray, diag: Diagnostics) -> np.ndarray:
    opts = ctx.options
    h, w = ctx.shape
    kept: list[tuple[float, float, np.ndarray]] = []
    crumbs = []
    for k in range(1, int(labels.max()) + 1):
        m = labels == k
        n = int(m.sum())
        if n == 0:
            continue
        if n < opts.min_pixels // 10:
            crumbs.append(n)  # slivers of occluded parts: one summary warning, not one each
            continue
        pix = ctx.points.reshape(h, w, 3)[m]
        pix = pix[np.isfinite(pix).all(axis=1)]
        vs, ucol = np.nonzero(m)
        where = f"around pixel (u={int(ucol.mean())}, v={int(vs.mean())})"
        if n < opts.min_pixels:
            diag.warn(f"dropped a cluster of {n} pixels {where}: fewer than "
                      f"min_pixels={opts.min_pixels}, too small to simulate")
            continue
        ext = _extent(pix) if len(pix) else np.zeros(3)
        size_cm = "x".join(f"{100 * e:.1f}" for e in ext)
        if ext.max() < opts.min_extent:
            diag.warn(f"dropped a cluster of {n} pixels {where}: {size_cm} cm, smaller "
                      f"than min_extent={100 * opts.min_extent:.1f} cm in every direction")
            continue
        if ext[:2].max() > opts.max_extent:
            diag.warn(f"dropped a cluster of {n} pixels {where}: {size_cm} cm, wider "
                      f"than max_extent={100 * opts.max_extent:.0f} cm (background?)")
            continue
        kept.append((float(ucol.mean()), float(vs.mean()), m))
    if crumbs:
        diag.warn(f"dropped {len(crumbs)} fragment(s) of {min(crumbs)}-{max(crumbs)} "
                  f"pixels (< min_pixels/10 = {opts.min_pixels // 10})")
    masks = np.zeros((h, w), np.uint16)
    for new_id, (_, _, m) in enumerate(sorted(kept, key=lambda t: (t[0], t[1])), start=1):
        masks[m] = new_id
    return masks
