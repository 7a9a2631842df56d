"""Monocular depth from learned models: Depth Anything V2 / DPT (transformers) and MoGe.

Metric models give metres directly. Relative models (Depth Anything V2 "relative",
DPT/MiDaS) predict a disparity-like map d, proportional to inverse depth up to an
unknown scale and shift. We take the shift as zero (``z = 1 / (s d)``, the usual
reading of these outputs: a plane alone cannot observe a disparity shift, since
any shifted plane is still a plane) and fix the single scale ``s`` with, in order of
preference:

1. a known object size: the largest principal extent of the points under the
   object's mask equals ``object_size`` metres;
2. the camera height: the support plane fitted (RANSAC, :func:`fit_support_plane`)
   to the unscaled points lies ``camera_height`` metres below the camera;
3. ``assumed_camera_height`` with a warning.

Because the unscaled point cloud is ``z0 r(u, v)``, every one of these is a single
global factor on ``z0``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cast_sim.backends import require
from cast_sim.backends.options import OUTPUT_KINDS, DepthOptions
from cast_sim.diagnostics import Diagnostics
from cast_sim.errors import BackendError

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class DepthEstimate:
    """A metric depth map from a learned model.

    Attributes:
        depth: H x W float32 metres along the camera z axis, NaN = missing.
        backend: ``transformers:<model_type>`` or ``moge:v1`` / ``moge:v2``.
        weights: The model name or folder the weights came from.
        metric: True when the model itself predicted metres (no scale alignment).
        fx: Focal length x used (the model's own for MoGe), pixels.
        fy: Focal length y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        scale: Factor applied to the unscaled relative depth (1 for metric output).
        alignment: How the scale was chosen (``model``, ``object_size``, ``camera_height``,
            ``assumed_camera_height``).
        warnings: What went wrong or was assumed.
    """

    depth: np.ndarray
    backend: str
    weights: str
    metric: bool
    fx: float
    fy: float
    cx: float
    cy: float
    scale: float = 1.0
    alignment: str = "model"
    warnings: list[str] = field(default_factory=list)

    def record(self) -> dict[str, object]:
        """What to store in ``scene.json`` ``inputs`` (``depth_source`` and friends)."""
        return {"depth_source": "model", "depth_backend": self.backend, "depth_weights": self.weights,
                "depth_metric": self.metric, "depth_alignment": self.alignment,
                "depth_scale": float(self.scale)}


def _device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _is_moge(model: str, options: DepthOptions) -> bool:
    if options.backend not in ("auto", "transformers", "moge"):
        raise BackendError(f"depth backend {options.backend!r} is not one of auto, transformers, moge")
    if options.backend != "auto":
        return options.backend == "moge"
    return "moge" in Path(model).name.lower() or "moge" in model.lower().split("/")[0]


def estimate_depth(
    photo: np.ndarray,
    model: str,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    options: DepthOptions = DepthOptions(),  # noqa: B008 - frozen, shared
    masks: np.ndarray | None = None,
) -> DepthEstimate:
    """Run a depth model on ``photo`` and return metric depth at the photo's size.

    Args:
        photo: H x W x 3 uint8.
        model: A Hugging Face model id (from the local cache when ``HF_HUB_OFFLINE=1``)
            or a folder written by ``save_pretrained``; for MoGe its id or checkpoint.
        fx: Focal length x of the photo, pixels (MoGe replaces it with its own estimate).
        fy: Focal length y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        options: See :class:`DepthOptions`.
        masks: Optional H x W instance masks (kept out of the plane fit; the object
            of ``object_size``).

    Raises:
        BackendError: The package is missing, the weights cannot be loaded, or the
            output cannot be made metric.
    """
    if options.output not in OUTPUT_KINDS:
        raise BackendError(f"depth output {options.output!r} is not one of {', '.join(OUTPUT_KINDS)}")
    if _is_moge(model, options):
        raw, metric, backend, intr = _run_moge(photo, model, options)
        fx, fy, cx, cy = intr
        kind = "metric" if metric else "depth"
    else:
        raw, kind, backend = _run_transformers(photo, model, options)
    warnings: list[str] = []
    if kind == "metric":
        depth = np.where(np.isfinite(raw) & (raw > 0), raw, np.nan).astype(np.float32)
        return DepthEstimate(depth, backend, model, True, fx, fy, cx, cy, warnings=warnings)
    if kind == "disparity":
        good = np.isfinite(raw) & (raw > np.nanmax(raw) / options.max_relative_range)
        z0 = np.where(good, 1.0 / np.where(good, raw, 1.0), np.nan)
    else:
        z0 = np.where(np.isfinite(raw) & (raw > 0), raw, np.nan)
    z0 = z0 / np.nanmedian(z0)  # unit median so plane thresholds in metres are sensible
    scale, how = align_scale(z0, fx, fy, cx, cy, options, masks, warnings)
    depth = (z0 * scale).astype(np.float32)
    return DepthEstimate(depth, backend, model, False, fx, fy, cx, cy, float(scale), how, warnings)


def align_scale(
    z0: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    options: DepthOptions,
    masks: np.ndarray | None,
    warnings: list[str],
) -> tuple[float, str]:
    """The factor that makes relative depth ``z0`` metric (see the module docstring)."""
    from cast_sim.geometry import backproject
    from cast_sim.reconstruct.plane import fit_support_plane

    pts = backproject(z0, fx, fy, cx, cy)
    if options.object_size is not None:
        if masks is None or not np.any(masks):
            raise BackendError("object_size needs object masks (give --masks or a segmentation model)")
        mid = options.object_mask_id
        if mid is None:
            ids, counts = np.unique(masks[masks > 0], return_counts=True)
            mid = int(ids[np.argmax(counts)])
        obj = pts[(masks == mid) & np.isfinite(z0)]
        if len(obj) < 10:
            raise BackendError(f"object_size: mask {mid} has too few depth points ({len(obj)})")
        centred = obj - obj.mean(axis=0)
        _, _, axes = np.linalg.svd(centred, full_matrices=False)
        extent = float(np.ptp(centred @ axes.T, axis=0).max())
        return options.object_size / extent, "object_size"
    height = options.camera_height
    how = "camera_height"
    if height is None:
        height, how = options.assumed_camera_height, "assumed_camera_height"
        msg = (f"relative depth scaled by assuming the camera is {height:g} m above the support "
               "plane; give camera_height (or an object size) for a true scale")
        Diagnostics(log, warnings).warn(msg)
    exclude = masks > 0 if masks is not None else None
    try:
        plane = fit_support_plane(pts, exclude=exclude)
    except Exception as e:  # noqa: BLE001 - any failure of the fit means no plane to align to
        raise BackendError(f"relative depth: no support plane to align the scale to ({e})") from None
    return height / abs(plane.offset_camera), how


def _run_transformers(photo: np.ndarray, model: str, options: DepthOptions) -> tuple[np.ndarray, str, str]:
    transformers = require("transformers", "the depth backend")
    torch = require("torch", "the depth backend")
    from PIL import Image

    try:
        processor = transformers.AutoImageProcessor.from_pretrained(model)
        net = transformers.AutoModelForDepthEstimation.from_pretrained(model)
    except (OSError, ValueError) as e:
        raise BackendError(
            f"cannot load depth model {model!r}: {e}. Give a folder written by save_pretrained or a "
            "Hugging Face id already in the cache (e.g. depth-anything/Depth-Anything-V2-Small-hf)"
        ) from None
    device = _device(options.device)
    net = net.to(device).eval()
    h, w = photo.shape[:2]
    inputs = processor(images=Image.fromarray(photo[..., :3]), return_tensors="pt").to(device)
    with torch.no_grad():
        pred = net(**inputs).predicted_depth
    pred = torch.nn.functional.interpolate(pred[:, None].float(), size=(h, w), mode="bilinear",
                                           align_corners=False)[0, 0]
    raw = pred.cpu().numpy().astype(np.float64)
    model_type = getattr(net.config, "model_type", "unknown")
    kind = options.output
    if kind == "auto":
        kind = "metric" if getattr(net.config, "depth_estimation_type", "relative") == "metric" else "disparity"
    return raw, kind, f"transformers:{model_type}"


def _run_moge(photo: np.ndarray, model: str, options: DepthOptions) -> tuple[np.ndarray, bool, str, tuple[float, float, float, float]]:
    torch = require("torch", "the MoGe depth backend")
    name = model.lower()
    version = "v2" if ("moge-2" in name or "v2" in name) else "v1"
    hint = "pip install git+https://github.com/microsoft/MoGe.git"
    module = require(f"moge.model.{version}", "the MoGe depth backend", hint)
    try:
        net = module.MoGeModel.from_pretrained(model)
    except (OSError, ValueError) as e:
        raise BackendError(f"cannot load MoGe weights {model!r}: {e}") from None
    device = _device(options.device)
    net = net.to(device).eval()
    image = torch.tensor(photo[..., :3] / 255.0, dtype=torch.float32, device=device).permute(2, 0, 1)
    with torch.no_grad():
        out = net.infer(image)
    depth = out["depth"].cpu().numpy().astype(np.float64)
    if "mask" in out:
        depth = np.where(out["mask"].cpu().numpy().astype(bool), depth, np.nan)
    h, w = photo.shape[:2]
    k = out["intrinsics"].cpu().numpy()  # normalised by the image size
    intr = (float(k[0, 0] * w), float(k[1, 1] * h), float(k[0, 2] * w), float(k[1, 2] * h))
    # MoGe-2 predicts metric scale; MoGe-1 is scale-invariant (aligned like relative depth).
    return depth, version == "v2", f"moge:{version}", intr
