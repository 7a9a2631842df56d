"""Instance masks of the objects on a support surface, from the photo alone (no model).

The support surface is modelled by a Gaussian mixture over colour (Lab) and local
texture energy, sampled along the lower image border and refitted on the support
region it finds. What differs from it, minus shadows and highlights (same
chromaticity as the support, darker or brighter), forms connected components;
each is refined by GrabCut from its box, then split into objects: by colour when
one region nests inside another (a cup on a saucer) or when both stand on the
support side by side, and by a distance-transform watershed when same-coloured
objects touch. On a strongly textured support (wood grain, patterned cloth) the
decision is made per Felzenszwalb region instead of per pixel, and texture counts as
well as colour: a region far smoother than the table's grain (glaze, paint, plastic) is
an object even in the table's colour, and is kept out of the support's samples when the
photo's lower border cuts it. There a component whose lower silhouette is one smooth
base (a saucer) is split into the base and what stands inside its outline (a cup).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from skimage.feature import peak_local_max
from skimage.segmentation import felzenszwalb, watershed

from cast_sim.diagnostics import Diagnostics

log = logging.getLogger(__name__)

_GMM_COMPONENTS = 3
_CHI2_4_999 = 18.47  # chi-square 99.9 % quantile, 4 degrees of freedom: "looks like the support"
_TEXTURED_ENERGY = 6.0  # median local std of L (0-255) above which the support counts as textured
_SHADOW_CHROMA = 0.012  # chromaticity distance within which a darker/brighter pixel is the support
_SHADOW_REGION_CHROMA = 0.05  # median chromaticity distance within which a whole dark region is a shadow
_SPLIT_CHROMA = 0.06  # chromaticity distance between two colour clusters that makes them two objects
_SMOOTH_FRACTION = 0.3  # grain energy below this share of the support's is a smooth (glazed, painted) surface
_HOLE_GRAIN = 0.6  # share of the support's grain energy an enclosed hole needs to count as table
_BASE_SILHOUETTE = 0.05  # share of a component's lower silhouette a region needs to be part of its base
_SLIVER = 0.05  # a region this small next to a base's outline is part of the base (its rim)
_ABOVE_BAND = 3.0  # a region this many times larger than its part in the seed band reaches up into the photo


@dataclass(frozen=True)
class SupportSegmentation:
    """Result of :func:`segment_objects_on_support`.

    Attributes:
        masks: H x W uint16, 0 = support/background, k = object k.
        support: H x W bool, the support surface's pixels.
        textured: Whether the support was judged strongly textured (graph-based path).
        warnings: Problems worth telling the user.
    """

    masks: np.ndarray
    support: np.ndarray
    textured: bool
    warnings: tuple[str, ...]


def _features(photo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel features ``[0.5 L, a, b, texture]``, chromaticity (r, g) and intensity."""
    blur = cv2.GaussianBlur(photo, (3, 3), 0)
    lab = cv2.cvtColor(blur, cv2.COLOR_RGB2LAB).astype(np.float32)
    lum = lab[..., 0]
    mean = cv2.blur(lum, (7, 7))
    sq = cv2.blur(lum * lum, (7, 7))
    tex = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    # Lightness is down-weighted: illumination changes it across the table far more than hue.
    feat = np.dstack([0.5 * lum, lab[..., 1], lab[..., 2], tex])
    rgb = blur.astype(np.float32) + 1.0
    s = rgb.sum(-1)
    chroma = np.dstack([rgb[..., 0] / s, rgb[..., 1] / s])
    return feat, chroma, s / 3.0


@dataclass(frozen=True)
class _Gmm:
    means: np.ndarray  # K x D
    inv_covs: np.ndarray  # K x D x D
    log_norm: np.ndarray  # K

    def loglik(self, x: np.ndarray) -> np.ndarray:
        """Minus the smallest squared Mahalanobis distance to a component, rows of ``x`` (N x D).

        A per-component test rather than the mixture density: a wide component (mixed
        pixels of tile grout) must not make a bright object look like the table.
        """
        best = np.full(len(x), np.inf)
        for m, ic in zip(self.means, self.inv_covs):
            d = x - m
            best = np.minimum(best, np.einsum("nd,de,ne->n", d, ic, d))
        return -best

    def nearest(self, x: np.ndarray) -> np.ndarray:
        """Index of the most likely component for each row of ``x``."""
        scores = []
        for m, ic, ln in zip(self.means, self.inv_covs, self.log_norm):
            d = x - m
            scores.append(ln - 0.5 * np.einsum("nd,de,ne->n", d, ic, d))
        return np.argmax(np.stack(scores, 1), 1)


def _fit_gmm(samples: np.ndarray, seed: int, iterations: int = 15) -> _Gmm:
    # OpenCV 5 moved cv2.ml (its EM) to contrib and scikit-learn is not a dependency, so
    # this is a small EM initialised by cv2.kmeans.
    x = samples.astype(np.float64)
    n, d = x.shape
    k = _GMM_COMPONENTS if n >= 60 * _GMM_COMPONENTS else 1
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3)
    _, lab, _ = cv2.kmeans(x.astype(np.float32), k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    resp = np.eye(k)[lab.ravel()]
    # A floor on the covariance: a flat synthetic table would otherwise reject any noise.
    floor = np.eye(d) * 4.0
    for _ in range(iterations):
        nk = resp.sum(0) + 1e-9
        weights = nk / n
        means = (resp.T @ x) / nk[:, None]
        covs = np.stack([((resp[:, j, None] * (x - means[j])).T @ (x - means[j])) / nk[j] + floor
                         for j in range(k)])
        inv = np.linalg.inv(covs)
        log_norm = np.log(weights) - 0.5 * np.linalg.slogdet(covs)[1]
        dev = x[:, None, :] - means[None]
        logp = log_norm[None] - 0.5 * np.einsum("nkd,kde,nke->nk", dev, inv, dev)
        logp -= logp.max(1, keepdims=True)
        resp = np.exp(logp)
        resp /= resp.sum(1, keepdims=True)
    return _Gmm(means=means, inv_covs=inv, log_norm=log_norm)


def _seed_region(h: int, w: int) -> np.ndarray:
    seed = np.zeros((h, w), bool)
    seed[int(h * 0.94):, :] = True
    bw = max(2, int(w * 0.02))
    seed[int(h * 0.6):, :bw] = True
    seed[int(h * 0.6):, w - bw:] = True
    return seed


def _sample(mask: np.ndarray, rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    idx = np.flatnonzero(mask)
    if len(idx) > n:
        idx = rng.choice(idx, n, replace=False)
    return idx


def _support_model(feat: np.ndarray, seed: np.ndarray, rng: np.random.Generator, seed_int: int,
                   exclude: np.ndarray | None = None) -> tuple[_Gmm, np.ndarray, float]:
    """Fit, threshold, grow to the connected support, refit. Returns (gmm, loglik map, thr).

    ``exclude`` pixels are never sampled for the refit (regions already judged objects).
    """
    h, w, d = feat.shape
    flat = feat.reshape(-1, d)
    idx = _sample(seed, rng)
    gmm = _fit_gmm(flat[idx], seed_int)
    for _ in range(2):
        ll = gmm.loglik(flat).reshape(h, w)
        thr = -_CHI2_4_999
        like = ll > thr
        lab, _ = ndimage.label(like)
        touching = np.unique(lab[seed & like])
        support = np.isin(lab, touching[touching > 0])
        if exclude is not None:
            support &= ~exclude
        idx = _sample(support, rng)
        if len(idx) < 100:
            break
        gmm = _fit_gmm(flat[idx], seed_int)
    ll = gmm.loglik(flat).reshape(h, w)
    thr = -_CHI2_4_999
    return gmm, ll, thr


def _shadow_highlight(support: np.ndarray, chroma: np.ndarray, intensity: np.ndarray, seed: int = 0,
                      clusters: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Pixels with the support's chromaticity that are darker (shadow) or brighter (highlight).

    A textured support (a two-colour checker, wood grain) has several chromaticities: each
    pixel is compared with the nearest of a few k-means centres of the support's own
    chromaticity, and its intensity with that centre's median intensity.
    """
    if not support.any():
        z = np.zeros(support.shape, bool)
        return z, z
    centres, ref_i = _support_colours(support, chroma, intensity, seed, clusters)
    dist = np.linalg.norm(chroma[..., None, :] - centres[None, None], axis=-1)  # H x W x k
    near = np.argmin(dist, axis=-1)
    same = np.take_along_axis(dist, near[..., None], -1)[..., 0] < _SHADOW_CHROMA
    ratio = intensity / np.maximum(ref_i[near], 1.0)
    return same & (ratio > 0.3) & (ratio < 0.9), same & (ratio > 1.1) & (ratio < 1.8)


def _support_colours(support: np.ndarray, chroma: np.ndarray, intensity: np.ndarray, seed: int = 0,
                     clusters: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The support's chromaticities (k-means centres, K x 2) and each one's median intensity."""
    rng = np.random.default_rng(seed)
    idx = _sample(support, rng)
    c_s = chroma.reshape(-1, 2)[idx].astype(np.float32)
    i_s = intensity.reshape(-1)[idx]
    k = clusters if len(idx) >= 50 * clusters else 1
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-4)
    _, lab, centres = cv2.kmeans(c_s, k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    share = np.bincount(lab.ravel(), minlength=k) / len(lab)
    # Only a real colour of the support counts: a small cluster is object fringe or noise.
    keep = share >= 0.15
    ref_i = np.array([np.median(i_s[lab.ravel() == j]) for j in np.flatnonzero(keep)])
    return centres[keep], ref_i


def _cast_shadows(objects: list[np.ndarray], support: np.ndarray, chroma: np.ndarray,
                  intensity: np.ndarray, seed: int = 0) -> list[int]:
    """Indices of regions that are a shadow cast on the support, not an object.

    Deep shadow shifts a pixel's chromaticity more than the per-pixel test allows, but a
    whole region still sits close to one of the support's colours, darker than it, and
    touches the object that casts it (a lone dark region is kept: it may be a dark object).
    """
    if not support.any() or len(objects) < 2:
        return []
    centres, ref_i = _support_colours(support, chroma, intensity, seed)
    out = []
    for k, m in enumerate(objects):
        c = np.median(chroma[m], axis=0)
        d = np.linalg.norm(centres - c, axis=1)
        j = int(np.argmin(d))
        darker = float(np.median(intensity[m])) < 0.9 * float(ref_i[j])
        if d[j] >= _SHADOW_REGION_CHROMA or not darker:
            continue
        grown = cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        if any((grown & o).any() for i, o in enumerate(objects) if i != k):
            out.append(k)
    return out


def _grain(photo: np.ndarray) -> np.ndarray:
    """Local energy of the lightness's fine detail (RMS of a high-pass, Gaussian window).

    Wood grain and woven cloth keep it high; glazed, painted or plastic surfaces are
    smooth and keep it low even when their hue matches the table's. Shading gradients
    are low-frequency and do not count.
    """
    lum = cv2.cvtColor(photo, cv2.COLOR_RGB2LAB)[..., 0].astype(np.float32)
    hp = lum - cv2.GaussianBlur(lum, (0, 0), 1.5)
    return np.sqrt(cv2.GaussianBlur(hp * hp, (0, 0), 4.0))


def _cut_by_border(regions: np.ndarray, seed: np.ndarray, grain: np.ndarray) -> np.ndarray:
    """Pixels of smooth graph regions that poke into the seed band from above: objects cut by the border.

    On a textured support, a region much smoother than the band's texture that lies mostly
    above the band is an object whose front edge the photo's border cuts (a saucer's rim),
    not table: sampling it would teach the support model the object's colour.
    """
    ref = float(np.median(grain[seed]))
    ids = np.unique(regions[seed])
    n = int(regions.max()) + 1
    area = np.bincount(regions.ravel(), minlength=n)
    in_band = np.bincount(regions[seed], minlength=n)
    med = np.asarray(ndimage.median(grain, regions, ids))
    bad = ids[(med < _SMOOTH_FRACTION * ref) & (area[ids] > _ABOVE_BAND * in_band[ids])]
    return np.isin(regions, bad)


def _clean(mask: np.ndarray) -> np.ndarray:
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    return ndimage.binary_fill_holes(m > 0)


def _grabcut(photo: np.ndarray, comp: np.ndarray, support: np.ndarray, pad: int = 12) -> np.ndarray:
    """Refine one component by GrabCut from its (padded) box; returns the refined mask."""
    h, w = comp.shape
    ys, xs = np.nonzero(comp)
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
    c = comp[y0:y1, x0:x1]
    gc = np.full(c.shape, cv2.GC_PR_BGD, np.uint8)
    gc[c] = cv2.GC_PR_FGD
    core = cv2.erode(c.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    gc[core] = cv2.GC_FGD
    far = support[y0:y1, x0:x1] & ~(cv2.dilate(c.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    gc[far] = cv2.GC_BGD
    if not (gc == cv2.GC_BGD).any() and not (gc == cv2.GC_PR_BGD).any():
        return comp
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(photo[y0:y1, x0:x1]), gc, None, bgd, fgd, 2,
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return comp
    out = np.zeros_like(comp)
    out[y0:y1, x0:x1] = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    out = _clean(out)
    inter = (out & comp).sum()
    union = (out | comp).sum()
    # GrabCut can run away on low-contrast edges: only trust it when it stays close.
    return out if union and inter / union > 0.6 else comp


def _touches_support_below(part: np.ndarray, support: np.ndarray) -> bool:
    below = np.zeros_like(part)
    below[1:] = part[:-1]
    edge = below & ~part
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    edge &= ~part
    return bool(edge.any()) and float(support[edge].mean()) > 0.5


def _nested(inner: np.ndarray, outer: np.ndarray) -> bool:
    """True when ``inner`` stands on ``outer`` (a cup on a saucer), not printed on it (a logo).

    Inner's columns lie inside outer's and its bottom above outer's bottom, and outer
    does not close over inner's top (a logo has the mug's body above it).
    """
    yi, xi = np.nonzero(inner)
    yo, xo = np.nonzero(outer)
    width = xo.max() - xo.min() + 1
    margin = 0.05 * width
    if not (xi.min() > xo.min() + margin and xi.max() < xo.max() - margin and yi.max() < yo.max()):
        return False
    cols = np.unique(xi)
    top_inner = np.full(outer.shape[1], outer.shape[0])
    np.minimum.at(top_inner, xi, yi)
    top_outer = np.full(outer.shape[1], outer.shape[0])
    np.minimum.at(top_outer, xo, yo)
    covered = top_outer[cols] < top_inner[cols] - 2
    return bool(covered.mean() < 0.5)


def _split_by_colour(comp: np.ndarray, chroma: np.ndarray, intensity: np.ndarray,
                     support: np.ndarray, min_pixels: int, seed: int, depth: int = 2
                     ) -> list[np.ndarray]:
    """Split a component into objects of clearly different colour, recursively (``depth`` levels)."""
    if comp.sum() < 2 * min_pixels:
        return [comp]
    # Chromaticity is invariant to shading, so a cylinder's lit and dark sides stay together.
    x = np.column_stack([chroma[comp], 0.002 * np.log(intensity[comp])]).astype(np.float32)
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    _, lab, centres = cv2.kmeans(x, 2, None, crit, 3, cv2.KMEANS_PP_CENTERS)
    if np.linalg.norm(centres[0, :2] - centres[1, :2]) < _SPLIT_CHROMA:
        return [comp]
    parts = []
    for k in range(2):
        m = np.zeros_like(comp)
        m[comp] = lab.ravel() == k
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)) > 0
        cc, n = ndimage.label(m)
        if n == 0:
            return [comp]
        sizes = ndimage.sum(m, cc, range(1, n + 1))
        big = int(np.argmax(sizes)) + 1
        parts.append(ndimage.binary_fill_holes(cc == big))
    if min(p.sum() for p in parts) < min_pixels:
        return [comp]
    a, b = parts
    if _nested(a, b) or _nested(b, a):
        inner = a if _nested(a, b) else b
        # The outer object (saucer, plate) is what is left, less thin fringes of the inner one.
        outer = cv2.morphologyEx((comp & ~inner).astype(np.uint8), cv2.MORPH_OPEN,
                                 np.ones((5, 5), np.uint8)) > 0
        cc, n = ndimage.label(outer)
        if n:
            outer = cc == int(np.argmax(ndimage.sum(outer, cc, range(1, n + 1)))) + 1
        rest = comp & ~outer & ~inner
        to_inner = rest & (ndimage.distance_transform_edt(~inner) < ndimage.distance_transform_edt(~outer))
        split = [inner | to_inner, comp & ~(inner | to_inner)]
    else:
        # Side by side or one in front of the other: each pixel goes to the nearer part.
        da = ndimage.distance_transform_edt(~a)
        db = ndimage.distance_transform_edt(~b)
        split = [comp & (da <= db), comp & (da > db)]
    if depth <= 0:
        return split
    out: list[np.ndarray] = []
    for part in split:
        out.extend(_split_by_colour(part, chroma, intensity, support, min_pixels, seed, depth - 1))
    return out


def _split_base(comp: np.ndarray, regions: np.ndarray, min_pixels: int) -> list[np.ndarray] | None:
    """A base (saucer, plate, tray) and what stands on it, from one component.

    Seen from above the support, whatever stands on a base rises above it in the image
    and never hangs below its near edge: the base is the graph regions that make the
    component's lower silhouette. Its convex hull is its footprint, occluded parts
    included; the rest of the component, with the hull's pixels attached to it (a cup's
    side, which may look like the table), stands on the base. None when the component is
    one object (nothing stands inside the base's outline).
    """
    ys, xs = np.nonzero(comp)
    bottom = np.full(comp.shape[1], -1)
    np.maximum.at(bottom, xs, ys)
    cols = np.flatnonzero(bottom >= 0)
    ids, counts = np.unique(regions[bottom[cols], cols], return_counts=True)
    base_ids = ids[counts >= _BASE_SILHOUETTE * len(cols)]
    base = comp & np.isin(regions, base_ids)
    if base.sum() < min_pixels or base.sum() > 0.9 * comp.sum():
        return None
    hull = np.zeros(comp.shape, np.uint8)
    pts = cv2.findNonZero(base.astype(np.uint8))
    cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
    hull = hull > 0
    rest = comp & ~base
    # Thin slivers between two base regions (a highlight along the rim) are the base's own.
    rest = cv2.morphologyEx(rest.astype(np.uint8), cv2.MORPH_OPEN, np.ones((7, 7), np.uint8)) > 0
    if rest.sum() < min_pixels:
        return None
    inside = (hull | comp) & ~base
    inside = cv2.morphologyEx(inside.astype(np.uint8), cv2.MORPH_OPEN, np.ones((7, 7), np.uint8)) > 0
    cc, n = ndimage.label(inside)
    keep = np.unique(cc[rest])
    # A part that does not stand inside the base's outline (a glare streak on the rim) is
    # the base's own.
    parts = [q for q in (cc == k for k in keep[keep > 0]) if q.sum() >= min_pixels and _nested(q, base | q)]
    if not parts:
        return None
    on_top = np.zeros_like(comp)
    for q in parts:
        on_top |= q
    # Patches of the hull that no standing object reaches are the base in shadow or glare.
    base = (hull | base) & ~on_top
    cc, n = ndimage.label(base)
    if not n:
        return None
    base = cc == int(np.argmax(ndimage.sum(base, cc, range(1, n + 1)))) + 1
    return [base, *parts]


def _absorb_rim_slivers(objects: list[np.ndarray], bases: list[np.ndarray]) -> list[np.ndarray]:
    """Small regions hugging a base's outline (glare along a saucer's rim) join that base."""
    bases = [b for b in bases if any(o is b for o in objects)]
    out = [o for o in objects if not any(o is b for b in bases)]
    grown_bases = []
    for b in bases:
        grown = cv2.dilate(b.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        grown_bases.append((b.copy(), grown))
    keep = []
    for o in out:
        for j, (b, grown) in enumerate(grown_bases):
            if o.sum() < _SLIVER * b.sum() and (o & grown).sum() > 0.3 * o.sum():
                grown_bases[j] = (b | o, grown)
                break
        else:
            keep.append(o)
    return [b for b, _ in grown_bases] + keep


def _split_touching(comp: np.ndarray, min_pixels: int) -> list[np.ndarray]:
    """Watershed on the distance transform, only where a clear neck separates two blobs."""
    dist = ndimage.distance_transform_edt(comp)
    peak = dist.max()
    if peak < 4:
        return [comp]
    peaks = peak_local_max(dist, min_distance=max(3, int(peak * 0.8)), threshold_abs=0.6 * peak,
                           labels=comp.astype(int), exclude_border=False)
    if len(peaks) < 2:
        return [comp]
    markers = np.zeros(comp.shape, np.int32)
    for k, (y, x) in enumerate(peaks, 1):
        markers[y, x] = k
    lab = watershed(-dist, markers, mask=comp)
    parts = []
    for k in range(1, len(peaks) + 1):
        p = lab == k
        if p.sum() < min_pixels:
            return [comp]
        parts.append(p)
    # Require a neck: the boundary between parts must be much thinner than the blobs.
    for i in range(len(parts)):
        grown = cv2.dilate(parts[i].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        boundary = grown & comp & ~parts[i]
        if boundary.any() and dist[boundary].max() > 0.55 * min(dist[parts[i]].max(), peak):
            return [comp]
    return parts


@dataclass(frozen=True)
class _Texture:
    """A strongly textured support (wood grain, patterned cloth): decisions are made per region."""

    regions: np.ndarray  # H x W Felzenszwalb region labels
    grain: np.ndarray  # H x W fine-detail energy of the lightness (see _grain)
    ref: float  # the support's median grain energy over the seed band


def segment_objects_on_support(photo: np.ndarray, min_pixels: int = 300, seed: int = 0) -> SupportSegmentation:
    """Instance masks of the objects standing on the support surface of a photo.

    Args:
        photo: H x W x 3 uint8 RGB; the support surface fills the lower border.
        min_pixels: Regions smaller than this are dropped.
        seed: Seed of the mixture fit and k-means (results are deterministic).

    Returns:
        The :class:`SupportSegmentation`.
    """
    h, w = photo.shape[:2]
    rng = np.random.default_rng(seed)
    diag = Diagnostics(log)
    feat, chroma, intensity = _features(photo)
    seed_mask = _seed_region(h, w)
    texture, exclude = None, None
    if float(np.median(feat[..., 3][seed_mask])) > _TEXTURED_ENERGY:
        texture, seed_mask, exclude = _texture(photo, seed_mask, min_pixels)
    _, ll, thr = _support_model(feat, seed_mask, rng, seed, exclude)
    cand = _unlike_support(ll, thr, seed_mask, texture)
    lab, _ = ndimage.label(~cand)
    touching = np.unique(lab[seed_mask & ~cand])
    support = np.isin(lab, touching[touching > 0])
    shadow, highlight = _shadow_highlight(support, chroma, intensity, seed)
    cand, like = _object_pixels(cand, ll, thr, shadow, highlight, texture)
    objects, bases = _components(photo, cand, like, support, chroma, intensity, texture, min_pixels, seed)
    objects = [o for o in objects if o.sum() >= min_pixels]
    objects = _absorb_rim_slivers(objects, bases)
    shadows = _cast_shadows(objects, support, chroma, intensity, seed)
    cast = np.zeros((h, w), bool)
    for k in shadows:
        cast |= objects[k]
    objects = [o for k, o in enumerate(objects) if k not in shadows]
    if not objects:
        msg = "photo-only segmentation found no object on the support surface"
        diag.warn(msg)
    # Stable ids: left to right by centroid.
    objects.sort(key=lambda m: float(np.nonzero(m)[1].mean()))
    masks = np.zeros((h, w), np.uint16)
    for k, m in enumerate(objects, 1):
        masks[m & (masks == 0)] = k
    # A shadow lies on the support: its pixels are where objects meet the surface (contacts)
    # and get the surface's depth.
    # GrabCut pulls an object's mask back onto its true edge, leaving the band that the
    # blur and texture window made "unlike the support" in between: that band is support.
    support = support | (shadow & ~cand) | cast
    support = (cv2.dilate(support.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0) & (masks == 0)
    return SupportSegmentation(masks=masks, support=support, textured=texture is not None,
                               warnings=diag.messages)


def _texture(photo: np.ndarray, seed_mask: np.ndarray,
             min_pixels: int) -> tuple[_Texture, np.ndarray, np.ndarray | None]:
    """The textured support's regions and grain, the seed band without objects the border cuts, those objects.

    The objects are None when there are none, or when leaving them out would leave less
    than half of the seed band.
    """
    regions = felzenszwalb(photo, scale=300, sigma=0.8, min_size=max(20, min_pixels // 4))
    grain = _grain(photo)
    exclude: np.ndarray | None = _cut_by_border(regions, seed_mask, grain)
    if exclude.any() and (seed_mask & ~exclude).sum() > 0.5 * seed_mask.sum():
        seed_mask = seed_mask & ~exclude
    else:
        exclude = None
    return _Texture(regions=regions, grain=grain, ref=float(np.median(grain[seed_mask]))), seed_mask, exclude


def _unlike_support(ll: np.ndarray, thr: float, seed_mask: np.ndarray, texture: _Texture | None) -> np.ndarray:
    """Pixels the support model does not explain: the object candidates."""
    if texture is None:
        return ll < thr
    # Decide per graph-based region: texture makes single pixels unreliable.
    regions = texture.regions
    n = int(regions.max()) + 1
    med = ndimage.median(ll, regions, np.arange(n))
    cand = np.asarray(med)[regions] < thr
    # A region far smoother than the table's grain is glaze, paint or plastic even in
    # the table's colour (a red-brown saucer on cherry wood), unless it lies on the seed
    # band (a smooth patch of the table itself: a shadow, a worn spot).
    smooth = np.asarray(ndimage.median(texture.grain, regions, np.arange(n))) < _SMOOTH_FRACTION * texture.ref
    on_band = np.bincount(regions[seed_mask], minlength=n) > 0
    cand |= (smooth & ~on_band)[regions]
    return cand


def _object_pixels(cand: np.ndarray, ll: np.ndarray, thr: float, shadow: np.ndarray, highlight: np.ndarray,
                   texture: _Texture | None) -> tuple[np.ndarray, np.ndarray]:
    """The candidates without shadows and highlights, holes filled; and the pixels that look like the support.

    Shadows go pixel by pixel (they hug the object); a highlight only as a whole region,
    since a white object's lit top looks like a highlight on a beige table pixel by pixel.
    """
    cand = cand & ~shadow
    cc, n = ndimage.label(cand)
    if n:
        frac = ndimage.mean(highlight, cc, np.arange(1, n + 1))
        cand &= ~np.isin(cc, np.flatnonzero(np.asarray(frac) > 0.7) + 1)
    like = ~cand & (ll > thr)
    if texture is not None:
        # Per pixel, a dark glossy body (a cup's side between its rim and its saucer) can
        # match some shade of wood; a hole is table only if it also has the table's grain.
        holes, nh = ndimage.label(_clean(cand) & ~cand)
        if nh:
            grain = np.asarray(ndimage.median(texture.grain, holes, np.arange(1, nh + 1)))
            grainy = grain >= _HOLE_GRAIN * texture.ref
            like &= ~np.isin(holes, np.flatnonzero(~grainy) + 1)
    return _clean(cand) & ~like, like  # hole filling must not swallow table seen between objects


def _components(photo: np.ndarray, cand: np.ndarray, like: np.ndarray, support: np.ndarray, chroma: np.ndarray,
                intensity: np.ndarray, texture: _Texture | None, min_pixels: int,
                seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Every connected component of the candidates, refined and split into objects; and the bases among them."""
    cc, n = ndimage.label(cand)
    objects: list[np.ndarray] = []
    bases: list[np.ndarray] = []
    for k in range(1, n + 1):
        comp = cc == k
        if comp.sum() < min_pixels:
            continue
        ys, _ = np.nonzero(comp)
        if ys.min() == 0:
            # Reaching the top border: the background beyond the table, not an object on it.
            continue
        comp = _grabcut(photo, comp, support) & ~like
        nested = _split_base(comp, texture.regions, min_pixels) if texture is not None else None
        if nested is not None:
            objects.extend(nested)
            bases.append(nested[0])
            continue
        for part in _split_by_colour(comp, chroma, intensity, support, min_pixels, seed):
            objects.extend(_split_touching(part, min_pixels))
    return objects, bases
