"""Load and check the user's inputs: photo, depth, intrinsics, instance masks, labels.

Every input format of the README's "Inputs" is read here and nothing else in the
pipeline parses user files. Every problem is an :class:`~cast_sim.errors.InputError`
naming the file, whatever the file holds (truncated, random bytes, pickles, arrays of
any dtype or shape); recoverable oddities (resized depth, overlapping masks, assumed
field of view) are logged and recorded in :attr:`Inputs.warnings`. Images and arrays
are measured from their headers and refused above :data:`MAX_PIXELS` before any pixel
is decoded, so memory stays bounded. Implausible inputs (a depth map in the wrong
units, an absurd focal length) are refused here, before any reconstruction work.
Nothing is written.
"""

from __future__ import annotations

import logging
import math
import numbers
import os
import reprlib
import stat
import struct
import warnings
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from PIL import ExifTags, Image, ImageOps

from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import InputError
from cast_sim.geometry import PIXEL_CENTER
from cast_sim.jsonfile import JsonProblem, read_json

log = logging.getLogger(__name__)

PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg")
DEPTH_EXTENSIONS = (".png", ".npy", ".npz", ".exr")
INTRINSICS_EXTENSIONS = (".json",)
MASK_EXTENSIONS = (".png", ".npz", ".npy")
LABEL_EXTENSIONS = (".json",)
DEFAULT_FOV_DEG = 60.0

# --------------------------------------------------------------------------- limits

#: Largest photo, depth map or mask read, in pixels (width x height), unless
#: ``load_inputs(max_pixels=...)`` says otherwise. Image headers and array headers are
#: checked before any pixel is decoded. 40 Mpx covers phone and most camera photos (a
#: 40 Mpx RGB photo is 120 MB decoded, its float depth 160 MB). Pillow's own
#: decompression-bomb limit (``2 * PIL.Image.MAX_IMAGE_PIXELS``, about 179 Mpx) applies
#: to PNG and JPEG files whatever this limit is.
MAX_PIXELS = 40_000_000
#: Largest array read from a ``.npy``/``.npz`` depth or masks file, in bytes, checked from
#: the array header: a 40 Mpx float64 depth is 320 MB, a stack of 50 binary 12 Mpx masks 600 MB.
MAX_ARRAY_BYTES = 2 * 1024**3
#: Median scene depth accepted, metres. Nearer than DEPTH_MEDIAN_MIN_M is closer than the
#: shortest-range depth cameras measure (7 cm); farther than DEPTH_MEDIAN_MAX_M is no
#: tabletop or room scene. Outside this range the depth is almost always in other units
#: than assumed (a 16-bit PNG of metres or centimetres read as millimetres, a float array
#: of millimetres), and the error names the units it looks like.
DEPTH_MEDIAN_MIN_M = 0.05
DEPTH_MEDIAN_MAX_M = 50.0
#: Units offered as the fix of depth outside that range, metres per unit: the one that puts
#: the median nearest :data:`_DEPTH_TYPICAL_M` inside the range is suggested.
DEPTH_UNITS = {1.0: "metres", 0.01: "centimetres", 0.001: "millimetres", 0.0001: "tenths of a millimetre"}
_DEPTH_TYPICAL_M = 1.0
#: The median depth is taken over at most this many valid pixels (an even stride of them).
_DEPTH_MEDIAN_SAMPLES = 1_000_000
#: Horizontal (and vertical) field of view accepted, degrees, both ends excluded: from
#: intrinsics, ``--fov`` or EXIF. Outside it the focal length is not in pixels of this photo.
FOV_MIN_DEG = 1.0
FOV_MAX_DEG = 179.0
_ASPECT_TOLERANCE = 0.01  # relative; 1920x1080 vs 640x361 is "the same aspect", 4:3 vs 16:9 is not
_MAX_LABEL_ID = 65535
#: Longest excerpt of a bad value or of a library's error quoted in a message, characters.
_QUOTE_CHARS = 80

PathLike = str | os.PathLike[str]
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_PICKLE_MAGIC = b"\x80"
_SIXTEEN_BIT_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")


@dataclass(frozen=True)
class Inputs:
    """Everything the reconstruction reads, checked and in canonical form.

    Attributes:
        photo: H x W x 3 uint8 RGB, EXIF orientation applied, alpha dropped.
        photo_path: The photo file.
        depth: H x W float32 metres along the camera z axis, NaN where missing; None
            when no depth was given.
        depth_path: The depth file, or None.
        fx: Focal length along x, pixels (of ``photo``).
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        intrinsics_source: ``file``, ``fov``, ``exif`` or ``default``.
        masks: H x W uint16 label image (0 = background, k = object k), or None.
        masks_path: The masks file or folder, or None.
        labels: Mask id -> label text (``{}`` when none were given), control characters removed.
        warnings: Human-readable warnings raised while loading, in order.
    """

    photo: np.ndarray
    photo_path: Path
    depth: np.ndarray | None
    depth_path: Path | None
    fx: float
    fy: float
    cx: float
    cy: float
    intrinsics_source: str
    masks: np.ndarray | None
    masks_path: Path | None
    labels: dict[int, str]
    warnings: tuple[str, ...]

    @property
    def width(self) -> int:
        """Photo width in pixels."""
        return int(self.photo.shape[1])

    @property
    def height(self) -> int:
        """Photo height in pixels."""
        return int(self.photo.shape[0])

    @property
    def mask_ids(self) -> list[int]:
        """Sorted ids of the objects present in ``masks`` (empty without masks)."""
        if self.masks is None:
            return []
        ids = np.unique(self.masks)
        return [int(i) for i in ids if i != 0]


def load_inputs(
    photo: PathLike,
    *,
    depth: PathLike | None = None,
    depth_scale: float = 0.001,
    intrinsics: PathLike | Mapping[str, Any] | None = None,
    fov: float | None = None,
    masks: PathLike | None = None,
    labels: PathLike | Mapping[Any, str] | Sequence[str] | None = None,
    max_pixels: int = MAX_PIXELS,
) -> Inputs:
    """Read and validate every input of a reconstruction.

    Args:
        photo: PNG or JPEG, any size up to ``max_pixels`` (EXIF orientation applied,
            alpha dropped, grayscale promoted to RGB).
        depth: Optional depth map: 16-bit PNG (units of ``depth_scale`` metres),
            ``.npy``/``.npz`` (float metres; integer arrays are in ``depth_scale`` units),
            or ``.exr`` (float metres, when OpenCV was built with OpenEXR). 0, NaN and
            inf mean missing. Another size of the same aspect ratio is resized
            (nearest neighbour) with a warning. A median depth outside
            [:data:`DEPTH_MEDIAN_MIN_M`, :data:`DEPTH_MEDIAN_MAX_M`] is refused.
        depth_scale: Metres per unit of integer depth (0.001: millimetres).
        intrinsics: JSON file (or an already-parsed mapping) ``{fx, fy, cx, cy[, width,
            height]}``; when width/height differ from the photo the intrinsics are scaled.
            A focal length giving a field of view outside (:data:`FOV_MIN_DEG`,
            :data:`FOV_MAX_DEG`) is refused.
        fov: Horizontal field of view in degrees, used when ``intrinsics`` is None.
        masks: Label PNG (8 or 16 bit, 0 = background), a folder of binary PNGs (ids
            1..n in sorted file-name order), or ``.npz``/``.npy`` holding a label
            array or an N x H x W stack of binary masks.
        labels: JSON file (or mapping / list) ``{"1": "mug", ...}``; a list gives ids 1..n.
            Control characters are removed from the texts.
        max_pixels: Largest photo, depth map or mask accepted, pixels (default
            :data:`MAX_PIXELS`); larger ones are refused before they are decoded.

    Returns:
        The checked :class:`Inputs`.

    Raises:
        InputError: A file is missing, unreadable, of an unsupported type, too large,
            implausible, or inconsistent with the others (the message names the file
            and the problem).
    """
    diag = Diagnostics(log)
    warn = diag.warn
    limit = _check_max_pixels(max_pixels)
    photo_path = Path(photo)
    rgb, exif_focal = _load_photo(photo_path, warn, limit)
    size = (int(rgb.shape[0]), int(rgb.shape[1]))  # (height, width)
    depth_path = None if depth is None else Path(depth)
    depth_m = None if depth_path is None else _load_depth(depth_path, depth_scale, size, warn, limit)
    fx, fy, cx, cy, source = _resolve_intrinsics(intrinsics, fov, exif_focal, size, warn)
    masks_path = None if masks is None else Path(masks)
    label_image = None if masks_path is None else _load_masks(masks_path, size, warn, limit)
    label_map: dict[int, str] = {} if labels is None else _load_labels(labels, label_image)
    return Inputs(
        photo=rgb, photo_path=photo_path, depth=depth_m, depth_path=depth_path,
        fx=fx, fy=fy, cx=cx, cy=cy, intrinsics_source=source,
        masks=label_image, masks_path=masks_path, labels=label_map, warnings=diag.messages,
    )


def check_photo_file(photo: PathLike) -> None:
    """The first check :func:`load_inputs` makes (the photo exists, is a regular file of a
    known type), for a caller to make before it loads the heavy stages."""
    _check_file(Path(photo), PHOTO_EXTENSIONS, "photo")


# --------------------------------------------------------------------------- helpers


def _check_max_pixels(max_pixels: Any) -> int:
    ok = isinstance(max_pixels, numbers.Real) and not isinstance(max_pixels, bool)
    try:
        ok = ok and math.isfinite(max_pixels) and max_pixels >= 1
    except (OverflowError, TypeError):
        ok = ok and max_pixels >= 1  # an int too large for a float is a (very) large limit
    if not ok:
        raise InputError(
            None, f"--max-pixels must be a positive number of pixels, got {_quote(max_pixels)}"
        )
    return int(max_pixels)


_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = _QUOTE_CHARS // 2
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = 4
_REPR.maxlevel = 2


def _quote(value: Any) -> str:
    """A short one-line repr of a user's value for a message."""
    try:
        text = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - an int of > 4300 digits has no repr; nothing may escape
        text = f"<{type(value).__name__}>"
    return text if len(text) <= _QUOTE_CHARS else text[: _QUOTE_CHARS - 3] + "..."


def _show(name: str) -> str:
    """``name`` as it is when printable, else its repr (no raw control character in a message)."""
    return name if name.isprintable() else _quote(name)


def _reason(e: BaseException) -> str:
    """First line of a library's exception text, shortened, for a one-line message."""
    lines = str(e).strip().splitlines()
    text = lines[0].strip() if lines else ""
    text = text if text.isprintable() else _quote(text)[1:-1]
    text = text or type(e).__name__
    return text if len(text) <= 2 * _QUOTE_CHARS else text[: 2 * _QUOTE_CHARS - 3] + "..."


def _mpx(pixels: int) -> str:
    mpx = pixels / 1e6
    return f"{mpx:.0f} Mpx" if mpx >= 100 else f"{mpx:.3g} Mpx"


def _check_file(path: Path, extensions: tuple[str, ...], what: str) -> str:
    try:
        mode = path.stat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        raise InputError(path, f"{what} file not found") from None
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot access the {what} file ({_reason(e)})") from None
    if stat.S_ISDIR(mode):
        raise InputError(path, f"expected a {what} file, got a folder")
    ext = path.suffix.lower()
    if ext not in extensions:
        raise InputError(
            path,
            f"unsupported {what} file type {_show(ext) or '(none)'!r}; supported: {', '.join(extensions)}",
        )
    if not stat.S_ISREG(mode):
        raise InputError(path, f"expected a {what} file, got a device, pipe or socket")
    return ext


def _check_pixels(path: Path, what: str, size: tuple[int, int], max_pixels: int) -> None:
    """Refuse an image of ``size`` (width, height) that is empty or has over ``max_pixels``."""
    w, h = size
    if w <= 0 or h <= 0:
        raise InputError(path, f"{what} is {w}x{h} pixels; expected a non-empty image")
    if w * h > max_pixels:
        raise InputError(
            path,
            f"{what} is {w}x{h} = {_mpx(w * h)}, more than the limit of {_mpx(max_pixels)}; "
            f"downscale it or pass --max-pixels {w * h}",
        )


def _open_image(path: Path, what: str, max_pixels: int) -> Image.Image:
    """Open and decode ``path``; its header size is checked before any pixel is decoded."""
    try:
        with warnings.catch_warnings():
            # Pillow warns from ~89 Mpx; the limit that applies is max_pixels, checked below.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(path)
    except Image.DecompressionBombError as e:
        raise InputError(
            path, f"{what} image is too large to decode safely ({_reason(e)}); downscale it"
        ) from None
    except Exception as e:  # noqa: BLE001 - Pillow raises many types for junk files
        raise InputError(path, f"not a readable {what} image ({type(e).__name__}: {_reason(e)})") from None
    try:
        _check_pixels(path, what, img.size, max_pixels)
        img.load()
    except InputError:
        img.close()
        raise
    except Image.DecompressionBombError as e:
        img.close()
        raise InputError(
            path, f"{what} image is too large to decode safely ({_reason(e)}); downscale it"
        ) from None
    except Exception as e:  # noqa: BLE001 - truncated data, bad chunks, codec errors
        img.close()
        raise InputError(path, f"not a readable {what} image ({type(e).__name__}: {_reason(e)})") from None
    return img


def _same_aspect(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """``a`` and ``b`` are (height, width); True when the aspect ratios agree within 1 %."""
    ra, rb = a[1] / a[0], b[1] / b[0]
    return abs(ra - rb) <= _ASPECT_TOLERANCE * rb


def _size(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}x{shape[0]}"


def _fov_deg(focal: float, extent: int) -> float:
    """Field of view, degrees, of ``extent`` pixels at focal length ``focal`` pixels."""
    return math.degrees(2.0 * math.atan2(extent / 2.0, focal))


def _fov_ok(fov: float) -> bool:
    return math.isfinite(fov) and FOV_MIN_DEG < fov < FOV_MAX_DEG


_FOV_RANGE = f"({FOV_MIN_DEG:g}, {FOV_MAX_DEG:g}) degrees"


# --------------------------------------------------------------------------- photo


def _load_photo(path: Path, warn: Any, max_pixels: int) -> tuple[np.ndarray, float | None]:
    """Returns the RGB array and the EXIF focal length in pixels of that array (or None)."""
    _check_file(path, PHOTO_EXTENSIONS, "photo")
    img = _open_image(path, "photo", max_pixels)
    raw_size = img.size  # (w, h) as stored, before orientation
    try:
        exif = img.getexif()
    except Exception:  # noqa: BLE001 - a corrupt EXIF block must not reject a good photo
        exif = None
    try:
        oriented = ImageOps.exif_transpose(img)
    except Exception as e:  # noqa: BLE001
        warn(f"{path}: could not apply EXIF orientation ({_reason(e)}); using the stored orientation")
        oriented = img
    if oriented is None:  # Pillow < 9 returned None for in-place; keep both worlds safe
        oriented = img
    try:
        rgb = _to_rgb8(oriented)
    except Exception as e:  # noqa: BLE001 - a pixel mode Pillow cannot convert
        raise InputError(
            path, f"photo has pixel mode {oriented.mode!r}, which cannot be read as RGB ({_reason(e)})"
        ) from None
    if rgb.shape[0] < 2 or rgb.shape[1] < 2:
        raise InputError(path, f"photo is {_size(rgb.shape[:2])} pixels; expected at least 2x2")
    focal = None
    try:
        if exif:
            focal = _exif_focal_px(exif, raw_size, (rgb.shape[0], rgb.shape[1]), path, warn)
    except Exception as e:  # noqa: BLE001 - malformed EXIF values: the photo is still good
        warn(f"{path}: unreadable EXIF focal length ({_reason(e)}); ignoring it")
    return rgb, focal


def _to_rgb8(img: Image.Image) -> np.ndarray:
    if img.mode in (*_SIXTEEN_BIT_MODES, "F"):
        a = np.nan_to_num(np.asarray(img).astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        hi = 65535.0 if img.mode.startswith("I;16") or a.max(initial=0) > 255 else 255.0
        g = np.clip(a / hi * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=2)
    return np.ascontiguousarray(np.asarray(img.convert("RGB"), dtype=np.uint8))


def _exif_focal_px(
    exif: Image.Exif, raw_size: tuple[int, int], shape: tuple[int, int], path: Path, warn: Any
) -> float | None:
    """Focal length in pixels of the oriented image from EXIF, or None when absent."""
    try:
        sub = exif.get_ifd(ExifTags.IFD.Exif)
    except Exception:  # noqa: BLE001
        sub = {}
    tags = {**dict(exif), **dict(sub)}
    height, width = shape
    focal: float | None = None
    f35 = _positive(tags.get(ExifTags.Base.FocalLengthIn35mmFilm))
    if f35 is not None:
        # The 35 mm equivalent refers to the 36 mm long side of the frame, whatever
        # the orientation the photo was taken in.
        focal = f35 / 36.0 * max(width, height)
    else:
        f_mm = _positive(tags.get(ExifTags.Base.FocalLength))
        xres = _positive(tags.get(ExifTags.Base.FocalPlaneXResolution))
        if f_mm is not None and xres is not None:
            unit = _positive(tags.get(ExifTags.Base.FocalPlaneResolutionUnit, 2)) or 2
            mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(int(unit))
            if mm_per_unit is not None:
                focal = f_mm * xres / mm_per_unit  # pixels of the sensor's full readout
                # FocalPlaneXResolution describes the sensor readout; scale to the stored image.
                sensor_w = _positive(tags.get(ExifTags.Base.ExifImageWidth))
                if sensor_w is not None and sensor_w != raw_size[0]:
                    focal *= raw_size[0] / sensor_w
    if focal is None:
        return None
    fov = _fov_deg(focal, width)
    if not _fov_ok(fov):
        warn(f"{path}: EXIF focal length gives a {fov:.1f} deg field of view; ignoring it")
        return None
    return float(focal)


def _positive(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    return v if math.isfinite(v) and v > 0 else None


# --------------------------------------------------------------------------- depth


def _load_depth(
    path: Path, depth_scale: float, shape: tuple[int, int], warn: Any, max_pixels: int
) -> np.ndarray:
    scale_ok = isinstance(depth_scale, numbers.Real) and not isinstance(depth_scale, bool)
    try:
        scale_ok = scale_ok and math.isfinite(depth_scale) and depth_scale > 0
    except (OverflowError, TypeError):
        scale_ok = False
    if not scale_ok:
        raise InputError(
            None,
            f"depth scale must be a positive number of metres per unit, got {_quote(depth_scale)}",
        )
    depth_scale = float(depth_scale)
    ext = _check_file(path, DEPTH_EXTENSIONS, "depth")
    integer = True  # the values are in depth_scale units (else float metres)
    if ext == ".png":
        img = _open_image(path, "depth", max_pixels)
        if img.mode not in _SIXTEEN_BIT_MODES:
            raise InputError(
                path,
                f"depth PNG has mode {img.mode!r}; expected a single-channel 16-bit PNG "
                f"(units of {depth_scale:g} m)",
            )
        raw = np.asarray(img).astype(np.float64) * depth_scale
    elif ext in (".npy", ".npz"):
        arr = _load_array(path, ("depth",), "depth", max_pixels)
        if arr.ndim == 3 and arr.shape[2] == 1:
            arr = arr[..., 0]
        if arr.ndim != 2:
            raise InputError(path, f"depth array has shape {arr.shape}; expected H x W")
        if arr.size == 0:
            raise InputError(path, f"depth array has shape {arr.shape}, no pixel; expected H x W")
        if arr.dtype.kind not in "fiu":
            raise InputError(
                path,
                f"depth array has dtype {arr.dtype}; expected float metres (or integers in "
                "depth-scale units)",
            )
        integer = arr.dtype.kind in "iu"
        raw = arr.astype(np.float64)
        if integer:
            raw = raw * depth_scale  # integer arrays are sensor units, like a 16-bit PNG
    else:
        raw = _read_exr(path, max_pixels)
        integer = False
    raw = np.where(np.isfinite(raw), raw, np.nan)
    if np.any(raw < 0):
        raise InputError(
            path, f"depth has negative values (min {np.nanmin(raw):.4g}); expected distances >= 0"
        )
    raw[raw == 0] = np.nan
    with np.errstate(over="ignore"):  # beyond float32's range is missing, like inf
        depth = raw.astype(np.float32)
    del raw
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan  # below float32's range is 0: missing
    valid = _depth_sample(depth)
    if valid.size == 0:
        raise InputError(path, "depth has no valid value (all 0, NaN or inf)")
    _check_depth_range(path, float(np.median(valid)), depth_scale if integer else None)
    if depth.shape != shape:
        if not _same_aspect(depth.shape, shape):
            raise InputError(
                path,
                f"depth is {_size(depth.shape)} but the photo is {_size(shape)}: the aspect "
                "ratios differ; expected the same size or a scaled copy"
                + (
                    " (was the photo rotated by its EXIF orientation?)"
                    if depth.shape == shape[::-1]
                    else ""
                ),
            )
        warn(
            f"{path}: depth is {_size(depth.shape)}, resized to the photo's {_size(shape)} (nearest neighbour)"
        )
        depth = _resize_nearest(depth, shape)
    return depth


def _depth_sample(depth: np.ndarray) -> np.ndarray:
    """The valid (finite) depths at an even stride of at most ``_DEPTH_MEDIAN_SAMPLES``."""
    flat = depth.reshape(-1)
    step = max(1, flat.size // _DEPTH_MEDIAN_SAMPLES)
    sample = flat[::step]
    sample = sample[np.isfinite(sample)]
    if sample.size == 0 and step > 1:  # the valid pixels all fall between the strides
        sample = flat[np.isfinite(flat)]
    return sample


def _check_depth_range(path: Path, median_m: float, depth_scale: float | None) -> None:
    """Refuse depth whose median is outside the plausible range, naming the likely units.

    ``depth_scale`` is the scale the integer values were read with, or None for float
    metres (which no scale applies to).
    """
    if DEPTH_MEDIAN_MIN_M <= median_m <= DEPTH_MEDIAN_MAX_M:
        return
    side = (
        f"nearer than the {DEPTH_MEDIAN_MIN_M:g} m a depth camera measures"
        if median_m < DEPTH_MEDIAN_MIN_M
        else f"farther than the {DEPTH_MEDIAN_MAX_M:g} m of a tabletop or room scene"
    )
    raw_median = median_m / depth_scale if depth_scale is not None else median_m
    fits = {
        s: raw_median * s
        for s in DEPTH_UNITS
        if DEPTH_MEDIAN_MIN_M <= raw_median * s <= DEPTH_MEDIAN_MAX_M
    }
    if depth_scale is not None:
        told = f"median {median_m:.3g} m (median value {raw_median:.4g} x --depth-scale {depth_scale:g})"
        if fits:
            best = min(fits, key=lambda s: abs(math.log(fits[s] / _DEPTH_TYPICAL_M)))
            fix = f"the values look like {DEPTH_UNITS[best]}: pass --depth-scale {best:g}"
        else:
            fix = (
                f"expected a scene {DEPTH_MEDIAN_MIN_M:g}-{DEPTH_MEDIAN_MAX_M:g} m away; "
                "check --depth-scale (metres per unit)"
            )
    else:
        told = f"median {median_m:.3g} m (float values are metres; --depth-scale does not apply)"
        fits.pop(1.0, None)
        if fits:
            best = min(fits, key=lambda s: abs(math.log(fits[s] / _DEPTH_TYPICAL_M)))
            fix = (
                f"the values look like {DEPTH_UNITS[best]}: save them divided by {1 / best:g}, "
                f"or as integers with --depth-scale {best:g}"
            )
        else:
            fix = f"expected float metres of a scene {DEPTH_MEDIAN_MIN_M:g}-{DEPTH_MEDIAN_MAX_M:g} m away"
    raise InputError(path, f"depth {told} is {side}; {fix}")


def _load_array(path: Path, keys: tuple[str, ...], what: str, max_pixels: int) -> np.ndarray:
    """The array of a ``.npy`` file or the chosen one of a ``.npz``, its header checked first.

    Pickles are never loaded; an array whose header says it is larger than ``max_pixels``
    per image or :data:`MAX_ARRAY_BYTES` in all is refused before its data is read.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(len(_NPY_MAGIC))
            if head == _NPY_MAGIC:
                f.seek(0)
                _check_array_header(path, f, what, max_pixels)
                f.seek(0)
                return np.lib.format.read_array(f, allow_pickle=False)
        if head[:4] in _ZIP_MAGICS:
            return _load_npz_member(path, keys, what, max_pixels)
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - numpy and zipfile raise many types for junk files
        raise InputError(path, f"not a readable NumPy file ({type(e).__name__}: {_reason(e)})") from None
    if head[:1] == _PICKLE_MAGIC:
        raise InputError(
            path,
            "holds a pickled Python object, which is never loaded; expected a NumPy array "
            "saved with np.save / np.savez",
        )
    raise InputError(
        path, "not a readable NumPy file (no .npy or .npz signature); expected np.save / np.savez output"
    )


def _load_npz_member(path: Path, keys: tuple[str, ...], what: str, max_pixels: int) -> np.ndarray:
    with zipfile.ZipFile(path) as zf:
        members = {n.removesuffix(".npy"): n for n in zf.namelist() if not n.endswith("/")}
        if not members:
            raise InputError(path, f"npz holds no array; expected the {what} array")
        chosen = next((k for k in keys if k in members), None)
        if chosen is None:
            if len(members) != 1:
                names = [_show(n) for n in list(members)[:10]]
                more = ", ..." if len(members) > 10 else ""
                raise InputError(
                    path,
                    f"npz holds several arrays ({', '.join(names)}{more}); expected a single one or one named "
                    + " or ".join(repr(k) for k in keys),
                )
            chosen = next(iter(members))
        member = members[chosen]
        with zf.open(member) as m:
            if m.read(len(_NPY_MAGIC)) != _NPY_MAGIC:
                raise InputError(path, f"npz entry {_quote(chosen)} is not a NumPy array")
        with zf.open(member) as m:
            _check_array_header(path, m, what, max_pixels)
        with zf.open(member) as m:
            return np.lib.format.read_array(m, allow_pickle=False)


def _check_array_header(path: Path, f: IO[bytes], what: str, max_pixels: int) -> None:
    """Read a ``.npy`` header from ``f``; refuse Python objects and too large arrays."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
    elif version in ((2, 0), (3, 0)):
        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise InputError(path, f"NumPy file format version {version} is not supported; re-save it with np.save")
    if dtype.hasobject:
        raise InputError(path, f"{what} array holds Python objects (dtype {dtype}); expected numbers")
    count = math.prod(shape)
    if len(shape) >= 2:
        stack = what == "masks" and len(shape) == 3  # N x H x W binary masks
        plane = shape[1] * shape[2] if stack else shape[0] * shape[1]
        if stack and shape[0] > _MAX_LABEL_ID:
            raise InputError(path, f"masks stack has {shape[0]} masks; at most {_MAX_LABEL_ID}")
    else:
        plane = count
    if plane > max_pixels:
        raise InputError(
            path,
            f"{what} array of shape {shape} has {_mpx(plane)} per image, more than the limit of "
            f"{_mpx(max_pixels)}; downscale it or pass --max-pixels {plane}",
        )
    nbytes = count * dtype.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise InputError(
            path,
            f"{what} array of shape {shape} ({dtype}) is {nbytes / 2**30:.3g} GiB, more than the "
            f"{MAX_ARRAY_BYTES / 2**30:g} GiB an input array may be",
        )


def _exr_size(path: Path) -> tuple[int, int]:
    """(width, height) of an OpenEXR file's data window, read from its (first) header."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if head[:4] != _EXR_MAGIC:
        raise InputError(
            path, "not an OpenEXR file (no EXR signature); expected float metres in .exr, or convert it to .npy"
        )
    pos = 8  # magic number and version field
    while True:
        name_end = head.find(b"\0", pos)
        if name_end <= pos:  # an empty name ends the header (or the header is cut)
            break
        type_end = head.find(b"\0", name_end + 1)
        if type_end < 0 or type_end + 5 > len(head):
            break
        size = int.from_bytes(head[type_end + 1 : type_end + 5], "little", signed=True)
        value = head[type_end + 5 : type_end + 5 + size]
        if size < 0 or len(value) < size:
            break
        if head[pos:name_end] == b"dataWindow" and size == 16:
            x0, y0, x1, y1 = struct.unpack("<4i", value)
            return x1 - x0 + 1, y1 - y0 + 1
        pos = type_end + 5 + size
    raise InputError(
        path, "cannot read EXR depth: its header has no data window; convert it to .npy (float metres)"
    )


def _read_exr(path: Path, max_pixels: int) -> np.ndarray:
    _check_pixels(path, "depth", _exr_size(path), max_pixels)
    # OpenCV only decodes EXR when this is set before its first EXR read.
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    import cv2

    try:
        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    except cv2.error as e:
        arr = None
        reason = _reason(e)
    else:
        reason = "OpenCV could not decode it (corrupt, or this OpenCV build has no OpenEXR support)"
    if arr is None or arr.size == 0:
        raise InputError(
            path, f"cannot read EXR depth: {reason}; convert it to .npy (float metres)"
        )
    if arr.ndim == 3:
        arr = arr[..., 0]  # single-channel depth stored as R (or Y) plane
    return arr.astype(np.float64)


def _resize_nearest(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    # Nearest neighbour never averages a valid depth with a NaN or across an edge.
    h, w = shape
    rows = np.minimum(((np.arange(h) + PIXEL_CENTER) * a.shape[0] / h).astype(np.int64), a.shape[0] - 1)
    cols = np.minimum(((np.arange(w) + PIXEL_CENTER) * a.shape[1] / w).astype(np.int64), a.shape[1] - 1)
    return np.ascontiguousarray(a[rows[:, None], cols[None, :]])


# --------------------------------------------------------------------------- intrinsics


def _resolve_intrinsics(
    intrinsics: PathLike | Mapping[str, Any] | None,
    fov: float | None,
    exif_focal: float | None,
    shape: tuple[int, int],
    warn: Any,
) -> tuple[float, float, float, float, str]:
    height, width = shape
    if intrinsics is not None and fov is not None:
        raise InputError(None, "give either --intrinsics or --fov, not both")
    if intrinsics is not None:
        return (*_load_intrinsics(intrinsics, shape, warn), "file")
    if fov is not None:
        fov_f = _finite(fov)
        if fov_f is None or not _fov_ok(fov_f):
            raise InputError(
                None,
                f"--fov {_quote(fov)}: the field of view must be in {_FOV_RANGE} (horizontal)",
            )
        f = width / 2.0 / math.tan(math.radians(fov_f) / 2.0)
        return f, f, width / 2.0, height / 2.0, "fov"
    if exif_focal is not None:
        return exif_focal, exif_focal, width / 2.0, height / 2.0, "exif"
    warn(
        f"no intrinsics, field of view or EXIF focal length: assuming a {DEFAULT_FOV_DEG:g} deg horizontal field of view"
    )
    f = width / 2.0 / math.tan(math.radians(DEFAULT_FOV_DEG) / 2.0)
    return f, f, width / 2.0, height / 2.0, "default"


def _finite(value: Any) -> float | None:
    """``value`` as a finite float, or None (not a real number, NaN, inf, or too large)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return None
    try:
        v = float(value)
    except (OverflowError, TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _read_user_json(path: Path, what: str, expected: str) -> Any:
    try:
        return read_json(path)
    except JsonProblem as e:
        raise InputError(path, f"malformed {what} JSON: {e}; {expected}") from None
    except OSError as e:
        raise InputError(path, f"cannot read the {what} file ({_reason(e)})") from None


def _load_intrinsics(
    source: PathLike | Mapping[str, Any], shape: tuple[int, int], warn: Any
) -> tuple[float, float, float, float]:
    height, width = shape
    expected = 'expected {"fx", "fy", "cx", "cy"[, "width", "height"]} numbers'
    if isinstance(source, Mapping):
        where: Path | None = None
        data: Any = dict(source)
    else:
        where = Path(source)
        _check_file(where, INTRINSICS_EXTENSIONS, "intrinsics")
        data = _read_user_json(where, "intrinsics", expected)
    if not isinstance(data, dict):
        raise InputError(where, f"intrinsics JSON is a {type(data).__name__}; {expected}")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(where, f"intrinsics missing {', '.join(missing)}; {expected}")
    vals: dict[str, float] = {}
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        if k not in data:
            continue
        v = _finite(data[k])
        if v is None:
            raise InputError(
                where, f"intrinsics {k} = {_quote(data[k])} is not a finite number; {expected}"
            )
        vals[k] = v
    if ("width" in vals) != ("height" in vals):
        raise InputError(
            where, "intrinsics give only one of width/height; expected both or neither"
        )
    fx, fy, cx, cy = vals["fx"], vals["fy"], vals["cx"], vals["cy"]
    if "width" in vals:
        w0, h0 = vals["width"], vals["height"]
        if w0 <= 0 or h0 <= 0:
            raise InputError(where, f"intrinsics width/height must be positive, got {w0:g}x{h0:g}")
        if (w0, h0) != (width, height):
            if not abs(w0 / h0 - width / height) <= _ASPECT_TOLERANCE * (width / height):
                raise InputError(
                    where,
                    f"intrinsics are for a {w0:g}x{h0:g} image but the photo is {width}x{height}: "
                    "the aspect ratios differ",
                )
            sx, sy = width / w0, height / h0
            fx, cx, fy, cy = fx * sx, cx * sx, fy * sy, cy * sy
            warn(
                f"{where or 'intrinsics'}: given for {w0:g}x{h0:g}, scaled to the photo's {width}x{height}"
            )
    if fx <= 0 or fy <= 0:
        raise InputError(where, f"intrinsics fx, fy must be > 0, got fx={fx:g}, fy={fy:g}")
    for name, focal, extent, axis in (("fx", fx, width, "horizontal"), ("fy", fy, height, "vertical")):
        fov = _fov_deg(focal, extent)
        if not _fov_ok(fov):
            raise InputError(
                where,
                f"intrinsics {name} = {focal:.4g} px gives a {fov:.3g} deg {axis} field of view for "
                f"the {width}x{height} photo; expected {_FOV_RANGE} (is {name} in pixels of this "
                "image size?)",
            )
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        raise InputError(
            where, f"principal point ({cx:g}, {cy:g}) is outside the {width}x{height} image"
        )
    return fx, fy, cx, cy


# --------------------------------------------------------------------------- masks


def _load_masks(path: Path, shape: tuple[int, int], warn: Any, max_pixels: int) -> np.ndarray:
    try:
        is_dir = stat.S_ISDIR(path.stat().st_mode)
    except (FileNotFoundError, NotADirectoryError):
        raise InputError(path, "masks file or folder not found") from None
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot access the masks file or folder ({_reason(e)})") from None
    if is_dir:
        labels = _masks_from_folder(path, shape, warn, max_pixels)
    else:
        ext = _check_file(path, MASK_EXTENSIONS, "masks")
        if ext == ".png":
            labels = _label_png(path, max_pixels)
        else:
            arr = _load_array(path, ("masks", "labels"), "masks", max_pixels)
            labels = _masks_from_array(path, arr, warn)
        if labels.shape != shape:
            raise InputError(
                path, f"masks are {_size(labels.shape)} but the photo is {_size(shape)}"
            )
    if not np.any(labels):
        raise InputError(path, "masks contain no object (every pixel is 0 = background)")
    return labels


def _label_png(path: Path, max_pixels: int) -> np.ndarray:
    img = _open_image(path, "masks", max_pixels)
    if img.mode in ("1", "L", "P", *_SIXTEEN_BIT_MODES):
        arr = np.asarray(img).astype(np.int64)  # 'P': palette indices are the ids
    elif img.mode in ("RGB", "RGBA", "LA"):
        a = np.asarray(img)
        chans = a[..., :1] if img.mode == "LA" else a[..., :3]
        if not np.all(chans == chans[..., :1]):
            raise InputError(
                path,
                f"masks PNG is colour ({img.mode}); expected a single-channel label PNG "
                "(8 or 16 bit, 0 = background, k = object k)",
            )
        arr = chans[..., 0].astype(np.int64)
    else:
        raise InputError(
            path, f"masks PNG has mode {img.mode!r}; expected an 8 or 16 bit label PNG"
        )
    return _check_ids(path, arr)


def _number(v: float) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def _check_ids(path: Path, arr: np.ndarray) -> np.ndarray:
    """``arr`` (integer-valued) as uint16 ids; its range is checked before the cast."""
    lo, hi = arr.min().item(), arr.max().item()  # Python numbers: no float16 / uint64 casts
    if lo < 0 or hi > _MAX_LABEL_ID:
        raise InputError(
            path,
            f"mask ids span [{_number(lo)}, {_number(hi)}]; expected 0 (background) to {_MAX_LABEL_ID}",
        )
    return arr.astype(np.uint16)


def _binary(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == bool:
        return a
    a = np.nan_to_num(a.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    top = a.max(initial=0.0)
    return a > top / 2.0 if top > 0 else np.zeros(a.shape, bool)


def _masks_from_array(path: Path, arr: np.ndarray, warn: Any) -> np.ndarray:
    if arr.dtype.kind not in "biuf":
        raise InputError(
            path, f"masks array has dtype {arr.dtype}; expected integer labels or booleans"
        )
    if arr.ndim not in (2, 3):
        raise InputError(
            path,
            f"masks array has shape {arr.shape}; expected H x W labels or N x H x W binary masks",
        )
    if arr.size == 0:
        raise InputError(path, f"masks array has shape {arr.shape}, no pixel; expected H x W labels")
    if arr.ndim == 2:
        if arr.dtype == bool:
            return arr.astype(np.uint16)
        if arr.dtype.kind == "f" and (
            not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr))
        ):
            raise InputError(path, "masks label array has non-integer values; expected integer ids")
        return _check_ids(path, arr)
    if arr.shape[0] > _MAX_LABEL_ID:
        raise InputError(path, f"masks stack has {arr.shape[0]} masks; at most {_MAX_LABEL_ID}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise InputError(path, "masks stack has NaN or infinite values; expected binary masks")
    return _stack_to_labels(
        ((_binary(m), f"mask {i}") for i, m in enumerate(arr)), arr.shape[1:], path, warn
    )


def _masks_from_folder(
    folder: Path, shape: tuple[int, int], warn: Any, max_pixels: int
) -> np.ndarray:
    try:
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png" and p.is_file())
    except OSError as e:
        raise InputError(folder, f"cannot list the masks folder ({_reason(e)})") from None
    if not files:
        raise InputError(
            folder, "masks folder holds no .png file; expected one binary PNG per object"
        )
    if len(files) > _MAX_LABEL_ID:
        raise InputError(folder, f"masks folder holds {len(files)} masks; at most {_MAX_LABEL_ID}")

    def binaries() -> Iterable[tuple[np.ndarray, str]]:
        for f in files:  # one decoded mask at a time: memory stays that of one image
            img = _open_image(f, "mask", max_pixels)
            try:
                a = _mask_plane(img)
            except Exception as e:  # noqa: BLE001 - a pixel mode Pillow cannot convert
                raise InputError(
                    f, f"mask has pixel mode {img.mode!r}, which cannot be read ({_reason(e)})"
                ) from None
            if a.shape != shape:
                raise InputError(f, f"mask is {_size(a.shape)} but the photo is {_size(shape)}")
            yield _binary(a), _show(f.name)

    return _stack_to_labels(binaries(), shape, folder, warn)


def _mask_plane(img: Image.Image) -> np.ndarray:
    """The 2-D mask of one image: its gray values, or its alpha for a uniform cut-out."""
    a = np.asarray(img.convert("L") if img.mode not in ("1", "L", "I", "I;16", "F") else img)
    if img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info:
        alpha = np.asarray(img.convert("RGBA"))[..., 3]
        if a.min() == a.max() and alpha.min() != alpha.max():
            a = alpha  # cut-out saved as uniform colour on transparency: the shape is alpha
    return a


def _stack_to_labels(
    binaries: Iterable[tuple[np.ndarray, str]], shape: tuple[int, ...], path: Path, warn: Any
) -> np.ndarray:
    labels = np.zeros(shape, np.uint16)
    for k, (b, name) in enumerate(binaries, start=1):
        if not b.any():
            warn(f"{path}: {name} (id {k}) is empty")
            continue
        overlap = int(np.count_nonzero(b & (labels > 0)))
        if overlap:
            warn(
                f"{path}: {name} (id {k}) overlaps earlier masks on {overlap} pixels; they go to id {k}"
            )
        labels[b] = k
    return labels


# --------------------------------------------------------------------------- labels


def _clean_label(text: str) -> str:
    """``text`` as printable text, stripped: whitespace of any kind becomes a space and
    every other non-printable character (control, format, surrogate, unassigned) is
    dropped, so a label never carries a terminal escape sequence or a line break."""
    if text.isprintable():
        return text.strip()
    return "".join(" " if ch.isspace() else ch for ch in text if ch.isspace() or ch.isprintable()).strip()


def _as_id(key: Any) -> int | None:
    if isinstance(key, (bool, np.bool_)):
        return None
    if isinstance(key, numbers.Integral):
        return int(key)
    if isinstance(key, str):
        s = key.strip()
        digits = s[1:] if s[:1] in ("+", "-") else s
        if digits.isascii() and digits.isdigit() and len(digits) <= 18:
            return int(s)
    return None


def _id_list(ids: list[int]) -> str:
    shown = ", ".join(str(i) for i in ids[:20])
    return f"[{shown}{', ...' if len(ids) > 20 else ''}]"


def _load_labels(
    source: PathLike | Mapping[Any, str] | Sequence[str], masks: np.ndarray | None
) -> dict[int, str]:
    where: Path | None = None
    expected = 'expected {"1": "mug", ...}'
    if isinstance(source, (str, os.PathLike)):
        where = Path(source)
        _check_file(where, LABEL_EXTENSIONS, "labels")
        data: Any = _read_user_json(where, "labels", expected)
    else:
        data = source
    if isinstance(data, (list, tuple)):
        data = {i: v for i, v in enumerate(data, start=1)}
    if not isinstance(data, Mapping):
        raise InputError(where, f"labels JSON is a {type(data).__name__}; {expected}")
    out: dict[int, str] = {}
    for k, v in data.items():
        key = _as_id(k)
        if key is None:
            raise InputError(where, f"label key {_quote(k)} is not a mask id (an integer)")
        text = _clean_label(v) if isinstance(v, str) else ""
        if not text:
            raise InputError(where, f"label of id {key} is {_quote(v)}; expected non-empty text")
        out[key] = text
    if masks is None:
        if out:
            raise InputError(where, "labels given without masks; labels name mask ids")
        return out
    present = {int(i) for i in np.unique(masks) if i != 0}
    unknown = sorted(set(out) - present)
    if unknown:
        raise InputError(
            where,
            f"labels refer to mask ids {_id_list(unknown)} that are not in the masks "
            f"(ids present: {_id_list(sorted(present))})",
        )
    return out
