"""Options of the reconstruction stage: plain data that validates itself, importing nothing
heavy (the CLI builds them, and refuses a bad flag, before trimesh or torch load)."""

from __future__ import annotations

from dataclasses import dataclass, field

from cast_sim import checks

# ----------------------------------------------------------------------------- constants
PRIORS = ("tilted", "ellipsoid", "rotational", "box", "mirror", "extrude")
"""Every shape prior :func:`complete_object` knows, the more specific first: near-ties in score
go to the earlier one. A box is mirror-symmetric twice over, so it comes before the mirror: a
partly hidden box also scores nearly as well as the mirror image of its visible part, which
leaves out the hidden corner."""
MIN_POINTS = 10
"""Fewest valid depth points a plane is fitted to."""


@dataclass(frozen=True)
class PlaneOptions:
    """Options of :func:`fit_support_plane`."""

    distance_threshold: float = 0.006
    """RANSAC inlier distance, metres. The final inlier band widens to 3 sigma of the
    measured residual noise of the fitted plane (at most ``max_threshold_factor`` times
    this value), so noisy far-away depth still counts as plane."""
    iterations: int = 1000
    """RANSAC iterations per candidate plane."""
    min_inlier_fraction: float = 0.15
    """A plane must explain at least this fraction of the valid points considered
    (valid depth outside ``exclude``)."""
    seed: int = 0
    """Seed of the subsampling and of the RANSAC hypotheses."""
    max_points: int = 60000
    """Points subsampled for RANSAC (inliers are recomputed on the full image)."""
    max_planes: int = 4
    """Candidate planes extracted one after another (table, wall, floor, ...)."""
    max_threshold_factor: float = 4.0
    """Cap of the noise-adaptive inlier band, as a multiple of ``distance_threshold``."""
    parallel_deg: float = 15.0
    """Candidates within this angle of the most upward-facing one count as parallel
    (table top vs floor); among those the one right below the objects wins."""

    def __post_init__(self) -> None:
        owner = "PlaneOptions"
        checks.number(owner, "distance_threshold", self.distance_threshold, 0.0, lo_open=True)
        checks.integer(owner, "iterations", self.iterations, 1)
        checks.number(owner, "min_inlier_fraction", self.min_inlier_fraction, 0.0, 1.0)
        checks.integer(owner, "seed", self.seed, 0)
        # A RANSAC sample must hold a hypothesis and the fewest points a plane is fitted to.
        checks.integer(owner, "max_points", self.max_points, MIN_POINTS)
        checks.integer(owner, "max_planes", self.max_planes, 1)
        checks.number(owner, "max_threshold_factor", self.max_threshold_factor, 1.0)
        checks.number(owner, "parallel_deg", self.parallel_deg, 0.0, 90.0)


@dataclass(frozen=True)
class SegmentOptions:
    """Options of the mask-free RGB-D segmentation."""

    plane_clearance: float = 0.004
    """Points below this height (m) above the support plane count as the plane."""
    cluster_eps: float | None = None
    """DBSCAN radius in metres; None adapts it to the point spacing (4x the median
    distance between neighbouring pixels, clamped to [0.008, 0.03])."""
    min_points: int = 5
    """DBSCAN minimum number of neighbouring voxels (voxel size = cluster_eps / 2)."""
    min_pixels: int = 150
    """Clusters with fewer pixels are dropped with a warning."""
    min_extent: float = 0.01
    """Clusters smaller than this (m) in every direction are dropped with a warning."""
    max_extent: float = 0.8
    """Clusters larger than this (m) in some horizontal direction are background
    (walls, furniture) and are dropped with a warning."""
    split_by_depth: bool = True
    """Split clusters along depth discontinuities in the image."""
    split_by_height: bool = True
    """Split an object standing on a wider flat one (mug on a plate, box on a book)."""
    split_by_colour: bool = True
    """Split clusters into their paints where a paint boundary is also a geometric one."""
    shade_chroma: float = 2.0
    """Colour classes whose chromaticities (100 x rgb chromaticity) are nearer than this
    are shades of one paint (lit and shadowed faces differ in lightness, hardly in
    chromaticity; two paints differ by 5 or more)."""
    crease_angle_deg: float = 30.0
    """Normals differing by more than this across a paint boundary make it a crease."""
    min_discontinuous_boundary: float = 0.25
    """Fraction of a paint boundary that must be a step or a concave crease to part the
    two sides."""
    seed: int = 0
    """Seed of the k-means initialisation and of the colour subsampling."""

    def __post_init__(self) -> None:
        owner = "SegmentOptions"
        checks.number(owner, "plane_clearance", self.plane_clearance, 0.0)
        if self.cluster_eps is not None:
            checks.number(owner, "cluster_eps", self.cluster_eps, 0.0, lo_open=True)
        checks.integer(owner, "min_points", self.min_points, 1)
        checks.integer(owner, "min_pixels", self.min_pixels, 1)
        checks.number(owner, "min_extent", self.min_extent, 0.0)
        checks.number(owner, "max_extent", self.max_extent, 0.0, lo_open=True)
        checks.number(owner, "shade_chroma", self.shade_chroma, 0.0)
        checks.number(owner, "crease_angle_deg", self.crease_angle_deg, 0.0, 180.0)
        checks.number(owner, "min_discontinuous_boundary", self.min_discontinuous_boundary, 0.0, 1.0)
        checks.integer(owner, "seed", self.seed, 0)


@dataclass(frozen=True)
class CompletionOptions:
    """Options of single-view shape completion."""

    voxel_size: float | None = None
    """Voxel edge in metres; None = adaptive: the largest object extent over 48, at least 2 mm."""

    priors: tuple[str, ...] = PRIORS
    """Candidate shape priors, tried in this order (the order breaks near-ties in score)."""

    max_faces: int = 4000
    """The final mesh is simplified to at most this many faces (small meshes keep CoACD fast)."""

    seed: int = 0
    """Seed of the random subsampling used when scoring candidates."""

    min_score: float = 0.85
    """A prior is accepted only when its score (see :class:`Completion`) reaches this."""

    max_contradiction: float = 0.04
    """A prior is rejected when more than this fraction of its raw volume is observed free space."""

    exclusive: bool = True
    """Objects whose completions overlap are completed again against each other: hidden volume
    both filled goes to the one whose visible points are nearer (the carving under each
    object's own visible surface is kept), so the scene does not start interpenetrating."""

    def __post_init__(self) -> None:
        owner = "CompletionOptions"
        if self.voxel_size is not None:
            checks.number(owner, "voxel_size", self.voxel_size, 0.0, lo_open=True)
        if isinstance(self.priors, str):
            raise checks.OptionError(owner, "priors", self.priors, "a tuple of prior names")
        checks.choices(owner, "priors", self.priors, PRIORS)
        checks.integer(owner, "max_faces", self.max_faces, 4)  # the fewest faces of a closed mesh
        checks.integer(owner, "seed", self.seed, 0)
        checks.number(owner, "min_score", self.min_score, 0.0, 1.0)
        checks.number(owner, "max_contradiction", self.max_contradiction, 0.0, 1.0)


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of the reconstruction stage."""

    plane: PlaneOptions = field(default_factory=PlaneOptions)
    """RANSAC fit of the support plane."""
    segment: SegmentOptions = field(default_factory=SegmentOptions)
    """Segmentation of the depth points when no masks are given."""
    completion: CompletionOptions = field(default_factory=CompletionOptions)
    """Shape completion of each object from its partial view."""
    photo_only: object | None = None
    """Single-view estimation (a ``PhotoOnlyOptions``; None = its defaults) used when no
    depth is given. Typed loosely so the RGB-D path never imports the photo-only code."""
    min_object_points: int = 60
    """Objects whose mask holds fewer valid depth points are dropped with a warning."""
    min_thickness: float = 0.003
    """Completed meshes thinner than this (m) in any direction are dropped with a warning:
    a simulator cannot rest anything on a sheet."""
    depth_model: str | None = None
    """Learned depth weights (a ``save_pretrained`` folder or a Hugging Face id from the
    cache) used when no depth map is given, instead of the photo-only estimator."""
    depth: object | None = None
    """How that model is run and made metric (a ``cast_sim.backends.depth.DepthOptions``;
    None = its defaults). Typed loosely so the core never imports the backends."""
    segment_model: object | None = None
    """Open-vocabulary segmentation (a ``cast_sim.backends.segment.SegmentModelOptions``)
    used when no masks are given, instead of the geometric segmentation."""
    vlm_filter: object | None = None
    """A ``cast_sim.backends.vlm.VlmOptions``: ask the VLM which segmented detections are
    real objects and drop the others (never applied to masks given by the user)."""
    generator: object | None = None
    """A ``cast_sim.backends.generators.GeneratorOptions``: an image-to-3D model whose mesh,
    aligned to the visible points, replaces the shape completion of every object (the
    completion is the fallback, with a warning, when it fails on one object)."""

    def __post_init__(self) -> None:
        owner = "ReconstructOptions"
        checks.instance(owner, "plane", self.plane, PlaneOptions)
        checks.instance(owner, "segment", self.segment, SegmentOptions)
        checks.instance(owner, "completion", self.completion, CompletionOptions)
        checks.integer(owner, "min_object_points", self.min_object_points, 0)
        checks.number(owner, "min_thickness", self.min_thickness, 0.0)
        if self.depth_model is not None:
            checks.text(owner, "depth_model", self.depth_model)
