"""Load and check the user's inputs: photo, depth, intrinsics, instance masks, labels.

Every format of DESIGN.md's input table is read here and nothing else in the
pipeline parses user files. Every problem is an :class:`~cast_sim.errors.InputError`
naming the file; recoverable oddities (resized depth, overlapping masks, assumed
field of view) are logged and recorded in :attr:`Inputs.warnings`. Nothing is written.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import ExifTags, Image, ImageOps, UnidentifiedImageError

from cast_sim.errors import InputError

log = logging.getLogger(__name__)

PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg")
DEPTH_EXTENSIONS = (".png", ".npy", ".npz", ".exr")
INTRINSICS_EXTENSIONS = (".json",)
MASK_EXTENSIONS = (".png", ".npz", ".npy")
LABEL_EXTENSIONS = (".json",)
DEFAULT_FOV_DEG = 60.0
_ASPECT_TOLERANCE = 0.01  # relative; 1920x1080 vs 640x361 is "the same aspect", 4:3 vs 16:9 is not
_MAX_LABEL_ID = 65535

PathLike = str | os.PathLike[str]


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
        labels: Mask id -> label text (``{}`` when none were given).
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
) -> Inputs:
    """Read and validate every input of a reconstruction.

    Args:
        photo: PNG or JPEG, any size (EXIF orientation applied, alpha dropped,
            grayscale promoted to RGB).
        depth: Optional depth map: 16-bit PNG (units of ``depth_scale`` metres),
            ``.npy``/``.npz`` (float metres; integer arrays are in ``depth_scale`` units),
            or ``.exr`` (float metres, when OpenCV was built with OpenEXR). 0, NaN and
            inf mean missing. Another size of the same aspect ratio is resized
            (nearest neighbour) with a warning.
        depth_scale: Metres per unit of integer depth (0.001: millimetres).
        intrinsics: JSON file (or an already-parsed mapping) ``{fx, fy, cx, cy[, width,
            height]}``; when width/height differ from the photo the intrinsics are scaled.
        fov: Horizontal field of view in degrees, used when ``intrinsics`` is None.
        masks: Label PNG (8 or 16 bit, 0 = background), a folder of binary PNGs (ids
            1..n in sorted file-name order), or ``.npz``/``.npy`` holding a label
            array or an N x H x W stack of binary masks.
        labels: JSON file (or mapping / list) ``{"1": "mug", ...}``; a list gives ids 1..n.

    Returns:
        The checked :class:`Inputs`.

    Raises:
        InputError: A file is missing, unreadable, of an unsupported type, or
            inconsistent with the others (the message names the file and the problem).
    """
    warnings: list[str] = []

    def warn(message: str) -> None:
        log.warning(message)
        warnings.append(message)

    photo_path = Path(photo)
    rgb, exif_focal = _load_photo(photo_path, warn)
    height, width = rgb.shape[:2]

    depth_path = None if depth is None else Path(depth)
    depth_m = None
    if depth_path is not None:
        depth_m = _load_depth(depth_path, depth_scale, (height, width), warn)

    fx, fy, cx, cy, source = _resolve_intrinsics(intrinsics, fov, exif_focal, (height, width), warn)

    masks_path = None if masks is None else Path(masks)
    label_image = None
    if masks_path is not None:
        label_image = _load_masks(masks_path, (height, width), warn)

    label_map: dict[int, str] = {}
    if labels is not None:
        label_map = _load_labels(labels, label_image)

    return Inputs(
        photo=rgb,
        photo_path=photo_path,
        depth=depth_m,
        depth_path=depth_path,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        intrinsics_source=source,
        masks=label_image,
        masks_path=masks_path,
        labels=label_map,
        warnings=tuple(warnings),
    )


# --------------------------------------------------------------------------- helpers


def _check_file(path: Path, extensions: tuple[str, ...], what: str) -> str:
    if not path.exists():
        raise InputError(path, f"{what} file not found")
    if path.is_dir():
        raise InputError(path, f"expected a {what} file, got a folder")
    ext = path.suffix.lower()
    if ext not in extensions:
        raise InputError(
            path,
            f"unsupported {what} file type {ext or '(none)'!r}; supported: {', '.join(extensions)}",
        )
    return ext


def _open_image(path: Path, what: str) -> Image.Image:
    try:
        img = Image.open(path)
        img.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise InputError(path, f"not a readable {what} image ({type(e).__name__}: {e})") from None
    except Image.DecompressionBombError as e:  # type: ignore[misc]
        raise InputError(path, f"{what} image too large to decode safely ({e})") from None
    return img


def _same_aspect(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """``a`` and ``b`` are (height, width); True when the aspect ratios agree within 1 %."""
    ra, rb = a[1] / a[0], b[1] / b[0]
    return abs(ra - rb) <= _ASPECT_TOLERANCE * rb


def _size(shape: tuple[int, int]) -> str:
    return f"{shape[1]}x{shape[0]}"


# --------------------------------------------------------------------------- photo


def _load_photo(path: Path, warn: Any) -> tuple[np.ndarray, float | None]:
    """Returns the RGB array and the EXIF focal length in pixels of that array (or None)."""
    _check_file(path, PHOTO_EXTENSIONS, "photo")
    img = _open_image(path, "photo")
    raw_size = img.size  # (w, h) as stored, before orientation
    try:
        exif = img.getexif()
    except Exception:  # noqa: BLE001 - a corrupt EXIF block must not reject a good photo
        exif = None
    try:
        oriented = ImageOps.exif_transpose(img)
    except Exception as e:  # noqa: BLE001
        warn(f"{path}: could not apply EXIF orientation ({e}); using the stored orientation")
        oriented = img
    if oriented is None:  # Pillow < 9 returned None for in-place; keep both worlds safe
        oriented = img
    rgb = _to_rgb8(oriented)
    if rgb.shape[0] < 2 or rgb.shape[1] < 2:
        raise InputError(path, f"photo is {_size(rgb.shape[:2])} pixels; expected at least 2x2")
    focal = (
        _exif_focal_px(exif, raw_size, (rgb.shape[0], rgb.shape[1]), path, warn) if exif else None
    )
    return rgb, focal


def _to_rgb8(img: Image.Image) -> np.ndarray:
    if img.mode in ("I", "I;16", "I;16B", "I;16L", "I;16N", "F"):
        a = np.asarray(img).astype(np.float64)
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
            unit = int(tags.get(ExifTags.Base.FocalPlaneResolutionUnit, 2) or 2)
            mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(unit)
            if mm_per_unit is not None:
                focal = f_mm * xres / mm_per_unit  # pixels of the sensor's full readout
                # FocalPlaneXResolution describes the sensor readout; scale to the stored image.
                sensor_w = _positive(tags.get(ExifTags.Base.ExifImageWidth))
                if sensor_w is not None and sensor_w != raw_size[0]:
                    focal *= raw_size[0] / sensor_w
    if focal is None:
        return None
    fov = math.degrees(2 * math.atan(width / 2 / focal))
    if not 1.0 < fov < 179.0:
        warn(f"{path}: EXIF focal length gives a {fov:.1f} deg field of view; ignoring it")
        return None
    return float(focal)


def _positive(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


# --------------------------------------------------------------------------- depth


def _load_depth(path: Path, depth_scale: float, shape: tuple[int, int], warn: Any) -> np.ndarray:
    if not (
        isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0
    ):
        raise InputError(
            None, f"depth scale must be a positive number of metres per unit, got {depth_scale!r}"
        )
    ext = _check_file(path, DEPTH_EXTENSIONS, "depth")
    if ext == ".png":
        img = _open_image(path, "depth")
        if img.mode not in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
            raise InputError(
                path,
                f"depth PNG has mode {img.mode!r}; expected a single-channel 16-bit PNG "
                f"(units of {depth_scale} m)",
            )
        raw = np.asarray(img).astype(np.float64) * depth_scale
    elif ext in (".npy", ".npz"):
        arr = _load_array(path, ("depth",), "depth")
        if arr.ndim == 3 and arr.shape[2] == 1:
            arr = arr[..., 0]
        if arr.ndim != 2:
            raise InputError(path, f"depth array has shape {arr.shape}; expected H x W")
        if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
            raise InputError(path, f"depth array has dtype {arr.dtype}; expected float metres")
        raw = arr.astype(np.float64)
        if np.issubdtype(arr.dtype, np.integer):
            raw = raw * depth_scale  # integer arrays are sensor units, like a 16-bit PNG
    else:
        raw = _read_exr(path)
    raw = np.where(np.isfinite(raw), raw, np.nan)
    if np.any(raw < 0):
        raise InputError(
            path, f"depth has negative values (min {np.nanmin(raw):.4g}); expected distances >= 0"
        )
    raw[raw == 0] = np.nan
    if not np.any(np.isfinite(raw)):
        raise InputError(path, "depth has no valid value (all 0, NaN or inf)")
    depth = raw.astype(np.float32)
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


def _load_array(path: Path, keys: tuple[str, ...], what: str) -> np.ndarray:
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - numpy raises several types for junk files
        raise InputError(path, f"not a readable NumPy file ({type(e).__name__}: {e})") from None
    if isinstance(data, np.ndarray):
        return data
    with data:
        names = list(data.files)
        if not names:
            raise InputError(path, f"npz holds no array; expected the {what} array")
        for key in keys:
            if key in names:
                return data[key]
        if len(names) == 1:
            return data[names[0]]
        raise InputError(
            path,
            f"npz holds several arrays ({', '.join(names)}); expected a single one or one named "
            + " or ".join(repr(k) for k in keys),
        )


def _read_exr(path: Path) -> np.ndarray:
    # OpenCV only decodes EXR when this is set before its first EXR read.
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    import cv2

    try:
        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    except cv2.error as e:
        arr = None
        reason = str(e).strip().splitlines()[-1]
    else:
        reason = "OpenCV could not decode it (corrupt, or this OpenCV build has no OpenEXR support)"
    if arr is None:
        raise InputError(
            path, f"cannot read EXR depth: {reason}; convert it to .npy (float metres)"
        )
    if arr.ndim == 3:
        arr = arr[..., 0]  # single-channel depth stored as R (or Y) plane
    return arr.astype(np.float64)


def _resize_nearest(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    # Nearest neighbour never averages a valid depth with a NaN or across an edge.
    h, w = shape
    rows = np.minimum(((np.arange(h) + 0.5) * a.shape[0] / h).astype(np.int64), a.shape[0] - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * a.shape[1] / w).astype(np.int64), a.shape[1] - 1)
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
        try:
            fov_f = float(fov)
        except (TypeError, ValueError):
            fov_f = math.nan
        if not (math.isfinite(fov_f) and 1.0 < fov_f < 179.0):
            raise InputError(
                None, f"--fov {fov!r}: the field of view must be in (1, 179) degrees (horizontal)"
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


def _load_intrinsics(
    source: PathLike | Mapping[str, Any], shape: tuple[int, int], warn: Any
) -> tuple[float, float, float, float]:
    height, width = shape
    if isinstance(source, Mapping):
        where: Path | None = None
        data: Any = dict(source)
    else:
        where = Path(source)
        _check_file(where, INTRINSICS_EXTENSIONS, "intrinsics")
        try:
            data = json.loads(where.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(where, f"malformed intrinsics JSON ({e})") from None
    expected = 'expected {"fx", "fy", "cx", "cy"[, "width", "height"]} numbers'
    if not isinstance(data, dict):
        raise InputError(where, f"intrinsics JSON is a {type(data).__name__}; {expected}")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(where, f"intrinsics missing {', '.join(missing)}; {expected}")
    vals: dict[str, float] = {}
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        if k not in data:
            continue
        v = data[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(where, f"intrinsics {k} = {v!r} is not a finite number; {expected}")
        vals[k] = float(v)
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
            if abs(w0 / h0 - width / height) > _ASPECT_TOLERANCE * (width / height):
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
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        raise InputError(
            where, f"principal point ({cx:g}, {cy:g}) is outside the {width}x{height} image"
        )
    return fx, fy, cx, cy


# --------------------------------------------------------------------------- masks


def _load_masks(path: Path, shape: tuple[int, int], warn: Any) -> np.ndarray:
    if not path.exists():
        raise InputError(path, "masks file or folder not found")
    if path.is_dir():
        labels = _masks_from_folder(path, shape, warn)
    else:
        ext = _check_file(path, MASK_EXTENSIONS, "masks")
        if ext == ".png":
            labels = _label_png(path)
        else:
            labels = _masks_from_array(path, _load_array(path, ("masks", "labels"), "masks"), warn)
        if labels.shape != shape:
            raise InputError(
                path, f"masks are {_size(labels.shape)} but the photo is {_size(shape)}"
            )
    if not np.any(labels):
        raise InputError(path, "masks contain no object (every pixel is 0 = background)")
    return labels


def _label_png(path: Path) -> np.ndarray:
    img = _open_image(path, "masks")
    if img.mode in ("1", "L", "P", "I;16", "I;16B", "I;16L", "I;16N", "I"):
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


def _check_ids(path: Path, arr: np.ndarray) -> np.ndarray:
    lo, hi = int(arr.min()), int(arr.max())
    if lo < 0 or hi > _MAX_LABEL_ID:
        raise InputError(
            path, f"mask ids span [{lo}, {hi}]; expected 0 (background) to {_MAX_LABEL_ID}"
        )
    return arr.astype(np.uint16)


def _binary(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == bool:
        return a
    a = a.astype(np.float64)
    top = a.max(initial=0.0)
    return a > top / 2.0 if top > 0 else np.zeros(a.shape, bool)


def _masks_from_array(path: Path, arr: np.ndarray, warn: Any) -> np.ndarray:
    if arr.dtype != bool and not np.issubdtype(arr.dtype, np.number):
        raise InputError(
            path, f"masks array has dtype {arr.dtype}; expected integer labels or booleans"
        )
    if arr.ndim == 2:
        if arr.dtype == bool:
            return arr.astype(np.uint16)
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise InputError(path, "masks label array has non-integer values; expected integer ids")
        return _check_ids(path, arr.astype(np.int64))
    if arr.ndim == 3:
        if arr.shape[0] > _MAX_LABEL_ID:
            raise InputError(path, f"masks stack has {arr.shape[0]} masks; at most {_MAX_LABEL_ID}")
        return _stack_to_labels(
            [_binary(m) for m in arr], [f"mask {i}" for i in range(len(arr))], path, warn
        )
    raise InputError(
        path, f"masks array has shape {arr.shape}; expected H x W labels or N x H x W binary masks"
    )


def _masks_from_folder(folder: Path, shape: tuple[int, int], warn: Any) -> np.ndarray:
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".png")
    if not files:
        raise InputError(
            folder, "masks folder holds no .png file; expected one binary PNG per object"
        )
    if len(files) > _MAX_LABEL_ID:
        raise InputError(folder, f"masks folder holds {len(files)} masks; at most {_MAX_LABEL_ID}")
    binaries = []
    for f in files:
        img = _open_image(f, "mask")
        a = np.asarray(img.convert("L") if img.mode not in ("1", "L", "I", "I;16", "F") else img)
        if img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info:
            alpha = np.asarray(img.convert("RGBA"))[..., 3]
            if a.min() == a.max() and alpha.min() != alpha.max():
                a = alpha  # cut-out saved as uniform colour on transparency: the shape is alpha
        if a.shape != shape:
            raise InputError(f, f"mask is {_size(a.shape)} but the photo is {_size(shape)}")
        binaries.append(_binary(a))
    return _stack_to_labels(binaries, [f.name for f in files], folder, warn)


def _stack_to_labels(
    binaries: list[np.ndarray], names: list[str], path: Path, warn: Any
) -> np.ndarray:
    labels = np.zeros(binaries[0].shape, np.uint16)
    for k, (b, name) in enumerate(zip(binaries, names, strict=True), start=1):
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


def _load_labels(
    source: PathLike | Mapping[Any, str] | Sequence[str], masks: np.ndarray | None
) -> dict[int, str]:
    where: Path | None = None
    if isinstance(source, (str, os.PathLike)):
        where = Path(source)
        _check_file(where, LABEL_EXTENSIONS, "labels")
        try:
            data: Any = json.loads(where.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(where, f"malformed labels JSON ({e})") from None
    else:
        data = source
    if isinstance(data, list):
        data = {i: v for i, v in enumerate(data, start=1)}
    if not isinstance(data, Mapping):
        raise InputError(
            where, f'labels JSON is a {type(data).__name__}; expected {{"1": "mug", ...}}'
        )
    out: dict[int, str] = {}
    for k, v in data.items():
        key = _as_id(k)
        if key is None:
            raise InputError(where, f"label key {k!r} is not a mask id (an integer)")
        if not isinstance(v, str) or not v.strip():
            raise InputError(where, f"label of id {key} is {v!r}; expected non-empty text")
        out[key] = v.strip()
    if masks is None:
        if out:
            raise InputError(where, "labels given without masks; labels name mask ids")
        return out
    present = {int(i) for i in np.unique(masks) if i != 0}
    unknown = sorted(set(out) - present)
    if unknown:
        raise InputError(
            where,
            f"labels refer to mask ids {unknown} that are not in the masks (ids present: {sorted(present)})",
        )
    return out


def _as_id(key: Any) -> int | None:
    if isinstance(key, bool):
        return None
    if isinstance(key, int):
        return key
    if isinstance(key, str) and key.strip().lstrip("+-").isdigit():
        return int(key)
    return None
