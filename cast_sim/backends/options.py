"""Options of the learned backends, with no heavy import (no torch, open3d or model library).

The CLI and the reconstruction build these before any backend runs; each checks its fields
on construction with :mod:`cast_sim.checks` and raises :class:`~cast_sim.checks.OptionError`
naming the field, the valid range or choices, and the value given. The backends themselves
(:mod:`.align`, :mod:`.depth`, :mod:`.generators`, :mod:`.segment`, :mod:`.vlm`) import them
from here and re-export them.
"""

from __future__ import annotations

import re
import unicodedata
import urllib.parse
from dataclasses import dataclass, field

from cast_sim import checks
from cast_sim.checks import OptionError
from cast_sim.display import printable

# ----------------------------------------------------------------------------- constants
OUTPUT_KINDS = ("auto", "metric", "disparity", "depth")
"""What a depth model may predict (:attr:`DepthOptions.output`)."""
DEPTH_BACKENDS = ("auto", "transformers", "moge")
"""How a depth model is run (:attr:`DepthOptions.backend`)."""
MAX_TIMEOUT_S = 86400.0
"""Largest :attr:`VlmOptions.timeout_s`, seconds (one day): larger values are typing mistakes."""
MAX_SAMPLES = 100
"""Largest VLM ensemble size (:attr:`VlmOptions.samples`)."""
MIN_CAMERA_HEIGHT_M = 0.05
MAX_CAMERA_HEIGHT_M = 20.0
"""Camera heights above the support accepted from the user (:attr:`DepthOptions.camera_height`,
``PhotoOnlyOptions.camera_height``), metres, both ends included: a camera lower than 5 cm or
higher than 20 m above a tabletop is a typing mistake."""
DEVICE = "a torch device name (cpu, cuda, auto)"
"""What a ``device`` field must be (any name torch accepts)."""
_DEFAULT_PORTS = {"http": 80, "https": 443}
"""The URL schemes a VLM server is reached by, and their default ports."""
_AUTHORITY = re.compile(r"(?P<pre>(?:[A-Za-z][A-Za-z0-9+.\-]*:)?/*)(?P<auth>[^/]*)")


# ----------------------------------------------------------------------------- URLs
def _redact_param(param: str) -> str:
    name, eq, value = param.partition("=")
    if eq:
        return f"{name}=***" if value else param
    return "***" if param else param


def redact_url(url: str) -> str:
    """``url`` safe to write down: the userinfo and every query value replaced by ``***``.

    ``http://user:pw@h:8000/v1?key=abc&api-version=1`` becomes
    ``http://***@h:8000/v1?key=***&api-version=***``. Every query value is hidden, not only
    key-like names, since servers take credentials under any name (``sig``, ``code``,
    ``se``, ...); a bare parameter without ``=`` is hidden whole, and so is a fragment.
    Scheme, host, port, path and parameter names stay; a credential inside the path is
    not recognised. Works on text, never raises: a string that is no valid URL (the
    subject of an error message) is redacted the same way.
    """
    text = str(url)
    head, hash_, fragment = text.partition("#")
    head, qmark, query = head.partition("?")
    m = _AUTHORITY.match(head)
    if m is not None and "@" in m.group("auth"):
        auth = m.group("auth")
        head = m.group("pre") + "***" + auth[auth.rfind("@"):] + head[m.end():]
    if qmark:
        query = "&".join(_redact_param(p) for p in query.split("&"))
    return head + qmark + query + (hash_ + "***" if fragment else hash_)


def _check_url(url: object) -> None:
    """OptionError (``VlmOptions.url``, the URL redacted) unless ``url`` is an http(s) URL
    with a host and a valid port."""
    if not isinstance(url, str):
        raise OptionError("VlmOptions", "url", url, "a URL string")
    shown = redact_url(url)

    def bad(why: str) -> OptionError:
        return OptionError("VlmOptions", "url", shown, "an http:// or https:// URL with a host, "
                                                       f"such as http://127.0.0.1:8000/v1 ({why})")

    if any(c.isspace() or unicodedata.category(c).startswith("C") for c in url):
        raise bad("it holds spaces or control characters")
    try:
        parts = urllib.parse.urlsplit(url)
    except ValueError as e:
        raise bad(f"it does not parse: {e}") from None
    if parts.scheme.lower() not in _DEFAULT_PORTS:
        raise bad(f"the scheme is {parts.scheme + '://' if parts.scheme else 'missing'}")
    if not parts.hostname:
        raise bad("the host is missing")
    try:
        port = parts.port
    except ValueError:
        port = 0
    if port is not None and not 1 <= port <= 65535:
        raise bad("the port is not a number in 1-65535")
    try:
        parts.hostname.encode("idna")
    except UnicodeError:
        raise bad(f"{parts.hostname!r} is not a valid host name") from None


# ----------------------------------------------------------------------------- options
@dataclass(frozen=True)
class AlignOptions:
    """How a generated mesh is fitted to the visible points."""

    yaw_hypotheses: int = 12
    """Start rotations about gravity, evenly spaced over 360 degrees (>= 1)."""
    icp_iterations: int = 30
    """Scaled-ICP iterations per hypothesis (>= 0)."""
    refine_best: int = 3
    """The hypotheses with the lowest Chamfer after the first pass are refined further (>= 1)."""
    refine_iterations: int = 300
    """Scaled-ICP iterations of that refinement (point-to-point ICP slides slowly along
    near-symmetric surfaces; >= 0)."""
    trim_fraction: float = 0.9
    """Fraction of the closest correspondences each first-pass ICP step uses (robust to
    outliers), in (0, 1]. The refinement uses every point: trimming would drop exactly the
    few points (a handle) that break a symmetry."""
    tolerance: float = 1e-8
    """ICP stops when the mean residual changes less than this (m, >= 0)."""
    plane_iterations: int = 60
    """Point-to-plane scaled-ICP iterations finishing each refined hypothesis (it slides
    along the surface far faster than point-to-point; 0 = off)."""
    yaw_refine_deg: float = 0.0
    """With a camera and mask: yaw offsets within +-this about the vertical axis are tried on
    each refined fit (then re-fitted), keeping the best Chamfer + silhouette score; the
    silhouette pins the yaw of near-symmetric shapes (a mug's handle) that ICP leaves loose.
    In [0, 180] degrees (0 = off)."""
    silhouette_weight: float = 1.0
    """Weight of (1 - silhouette IoU) against the normalised Chamfer distance (>= 0)."""
    upright: bool = True
    """The generated mesh is z up and the object rests on a horizontal support: the fit only
    turns it about gravity and keeps its bottom on the support height, leaving yaw,
    horizontal position and scale free (4 unknowns instead of 7). A partial view leaves a
    full similarity loose (it tilts and slides along the unseen side); this pins it.
    False fits all 7 (a leaning object, a generator whose up axis is unknown)."""

    def __post_init__(self) -> None:
        owner = "AlignOptions"
        checks.integer(owner, "yaw_hypotheses", self.yaw_hypotheses, 1)
        checks.integer(owner, "icp_iterations", self.icp_iterations, 0)
        checks.integer(owner, "refine_best", self.refine_best, 1)
        checks.integer(owner, "refine_iterations", self.refine_iterations, 0)
        checks.number(owner, "trim_fraction", self.trim_fraction, 0, 1, lo_open=True)
        checks.number(owner, "tolerance", self.tolerance, 0)
        checks.integer(owner, "plane_iterations", self.plane_iterations, 0, note="0 = off")
        checks.number(owner, "yaw_refine_deg", self.yaw_refine_deg, 0, 180, note="0 = off")
        checks.number(owner, "silhouette_weight", self.silhouette_weight, 0)
        checks.boolean(owner, "upright", self.upright)


@dataclass(frozen=True)
class DepthOptions:
    """How a learned depth model is run and its output made metric."""

    backend: str = "auto"
    """``auto`` (MoGe when the name says so, else transformers), ``transformers`` or ``moge``."""
    output: str = "auto"
    """What the model predicts: ``auto`` (from its config: Depth Anything ``metric`` ->
    metres, anything else -> disparity), ``metric`` (metres), ``disparity`` (relative
    inverse depth) or ``depth`` (relative depth)."""
    camera_height: float | None = None
    """Height of the camera above the support plane, metres (in [:data:`MIN_CAMERA_HEIGHT_M`,
    :data:`MAX_CAMERA_HEIGHT_M`]), to scale relative output."""
    object_size: float | None = None
    """Largest extent of a known object, metres (> 0), to scale relative output (needs masks)."""
    object_mask_id: int | None = None
    """Mask id of that object (None = the largest mask)."""
    assumed_camera_height: float = 0.6
    """Camera height used, with a warning, when relative output has no other scale (m, > 0)."""
    device: str = "cpu"
    """Torch device (``cpu``, ``cuda``, ``auto``, or any device name torch accepts)."""
    max_relative_range: float = 100.0
    """Relative output: pixels whose disparity is below ``max / this`` (sky, far walls) are
    set missing rather than given a huge depth (> 0)."""

    def __post_init__(self) -> None:
        owner = "DepthOptions"
        checks.choice(owner, "backend", self.backend, DEPTH_BACKENDS)
        checks.choice(owner, "output", self.output, OUTPUT_KINDS)
        if self.camera_height is not None:
            checks.number(owner, "camera_height", self.camera_height, MIN_CAMERA_HEIGHT_M,
                          MAX_CAMERA_HEIGHT_M, note="metres")
        if self.object_size is not None:
            checks.number(owner, "object_size", self.object_size, 0, lo_open=True, note="metres")
        if self.object_mask_id is not None:
            checks.integer(owner, "object_mask_id", self.object_mask_id, 0)
        checks.number(owner, "assumed_camera_height", self.assumed_camera_height, 0, lo_open=True,
                      note="metres")
        checks.text(owner, "device", self.device, DEVICE, blank=False, path=True)
        checks.number(owner, "max_relative_range", self.max_relative_range, 0, lo_open=True)


@dataclass(frozen=True)
class GeneratorOptions:
    """Which generator replaces the shape completion, and how its mesh is aligned."""

    name: str
    """Registry name (``triposr``, ``trellis``, ``sf3d``, ``sam3d`` or a plugin's)."""
    weights: str | None = None
    """Weights folder or Hugging Face id (None = the adapter's default id, from the cache)."""
    device: str = "cpu"
    """Torch device for the built-in adapters."""
    seed: int = 0
    """Seed of the generator's sampling."""
    margin: float = 0.15
    """Crop margin around the mask's box, as a fraction of the box size (>= 0)."""
    align: AlignOptions = field(default_factory=AlignOptions)
    """Alignment of the generated mesh to the visible points."""

    def __post_init__(self) -> None:
        owner = "GeneratorOptions"
        checks.text(owner, "name", self.name, "a generator's registry name", blank=False, path=True)
        if self.weights is not None:
            checks.text(owner, "weights", self.weights, "a weights folder or Hugging Face id",
                        blank=False, path=True)
        checks.text(owner, "device", self.device, DEVICE, blank=False, path=True)
        checks.integer(owner, "seed", self.seed)
        checks.number(owner, "margin", self.margin, 0, note="a fraction of the box size")
        checks.instance(owner, "align", self.align, AlignOptions, "an AlignOptions")


@dataclass(frozen=True)
class SegmentModelOptions:
    """Open-vocabulary segmentation with a detector and a box-prompted segmenter."""

    detector: str
    """Detector weights (folder or Hugging Face id): OWLv2/OWL-ViT, GroundingDINO or Florence-2."""
    segmenter: str
    """SAM or SAM2 weights (folder or Hugging Face id)."""
    prompt: tuple[str, ...] = ()
    """Object names to look for (``("mug", "plate")``); Florence-2 needs none."""
    box_threshold: float = 0.2
    """A box passes with a detection score above this, in [0, 1] (0: every scored box, 1: none)."""
    text_threshold: float = 0.25
    """GroundingDINO: minimum score of the text tokens that name a box (>= 0)."""
    merge_iou: float = 0.6
    """Detections whose masks overlap more than this (IoU, or the smaller mask's covered
    fraction) are one object (>= 0; above 1 nothing is merged)."""
    box_margin: float = 0.1
    """Mask pixels farther outside their prompting box than this fraction of the box's size
    are dropped (a box-prompted mask that bleeds into the table or a neighbour); negative
    keeps SAM's masks as they are."""
    min_area_px: int = 30
    """Masks with fewer pixels are dropped (>= 0)."""
    max_objects: int = 64
    """At most this many detections (highest scores) are segmented (>= 1)."""
    device: str = "cpu"
    """Torch device (``cpu``, ``cuda``, ``auto``)."""

    def __post_init__(self) -> None:
        owner = "SegmentModelOptions"
        checks.text(owner, "detector", self.detector, "detector weights (a folder or Hugging Face id)",
                    blank=False, path=True)
        checks.text(owner, "segmenter", self.segmenter, "SAM weights (a folder or Hugging Face id)",
                    blank=False, path=True)
        if not isinstance(self.prompt, tuple) or not all(isinstance(p, str) for p in self.prompt):
            raise OptionError(owner, "prompt", self.prompt, "a tuple of object names")
        # Scores lie in [0, 1] and a box passes with a score above the threshold: 0 admits
        # every box the detector scores at all, 1 admits none.
        checks.number(owner, "box_threshold", self.box_threshold, 0, 1)
        # A prompt token names a box from this score up: above 1 nothing is named. Overlaps lie
        # in [0, 1] and merge above the threshold: above 1 nothing is merged.
        checks.number(owner, "text_threshold", self.text_threshold, 0)
        checks.number(owner, "merge_iou", self.merge_iou, 0)
        checks.number(owner, "box_margin", self.box_margin, note="negative = off")
        checks.integer(owner, "min_area_px", self.min_area_px, 0)
        checks.integer(owner, "max_objects", self.max_objects, 1)
        checks.text(owner, "device", self.device, DEVICE, blank=False, path=True)


@dataclass(frozen=True)
class VlmOptions:
    """How the VLM relation graph is queried. Checked on construction (:class:`OptionError`)."""

    url: str
    """Base URL of an OpenAI-compatible API (``.../v1``) or the full ``.../chat/completions``
    URL; http or https. A ``user:password@`` in it is sent as HTTP Basic auth when no API key
    is set; query parameters are sent as given. Written down only through :func:`redact_url`."""
    model: str
    """Model name sent in the request."""
    samples: int = 5
    """Ensemble size (1 to :data:`MAX_SAMPLES`): marked images with re-drawn colours and
    shuffled ids, one request each."""
    timeout_s: float = 30.0
    """Deadline of one HTTP request, seconds (up to :data:`MAX_TIMEOUT_S`): connecting, sending
    the image and receiving the whole answer end within it, however slowly the server
    trickles bytes. The whole call, every sample and retry included, ends within
    ``timeout_s * (samples + SPARE_REQUESTS)``; samples not answered by then are not counted.
    Resolving the host name is left to the system resolver's own timeout."""
    seed: int = 0
    """Seed of the mark colours and id shuffles."""
    api_key_env: str = "CAST_SIM_VLM_API_KEY"
    """Environment variable holding the API key (sent as a bearer token when set)."""
    temperature: float = 0.7
    """Sampling temperature (finite, >= 0); the ensemble relies on some sampling noise."""
    max_tokens: int = 1024
    """Upper bound on the answer length (>= 1)."""

    def __post_init__(self) -> None:
        owner = "VlmOptions"
        _check_url(self.url)
        if not isinstance(self.model, str) or not self.model.strip() or printable(self.model) != self.model:
            raise OptionError(owner, "model", self.model, "the name of a model the server serves "
                                                         "(non-empty, no control characters)")
        checks.integer(owner, "samples", self.samples, 1, MAX_SAMPLES, note="5 recommended")
        checks.number(owner, "timeout_s", self.timeout_s, 0, MAX_TIMEOUT_S, lo_open=True,
                      note="seconds")
        checks.integer(owner, "seed", self.seed)
        if not isinstance(self.api_key_env, str) or not re.fullmatch(r"[^\x00=]+", self.api_key_env):
            raise OptionError(owner, "api_key_env", self.api_key_env,
                              "the name of an environment variable")
        checks.number(owner, "temperature", self.temperature, 0)
        checks.integer(owner, "max_tokens", self.max_tokens, 1)
