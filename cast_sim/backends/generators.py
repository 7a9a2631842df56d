"""Object generators: image-to-3D models that replace shape completion for one object.

A generator gets the object's photo crop, its mask and the partial point cloud the
camera saw, and returns a watertight-ish mesh in its own canonical frame (z up, any
scale and yaw). :func:`generate_object` then fits that mesh to the visible points
with :func:`cast_sim.backends.align.align_to_points` (the paper's learned AlignGen
is replaced by this geometric alignment).

Generators are looked up by name in a registry: the built-in adapters (TripoSR,
TRELLIS, Stable Fast 3D, SAM 3D Objects, each usable only when its package is
importable), anything passed to :func:`register`, and every entry point of the
group ``cast_sim.generators`` (a zero-argument factory returning an
:class:`ObjectGenerator`)::

    [project.entry-points."cast_sim.generators"]
    mygen = "my_package.cast_plugin:make_generator"
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from typing import Protocol, runtime_checkable

import numpy as np
import trimesh

from cast_sim.backends import require
from cast_sim.backends.align import Alignment, align_to_points
from cast_sim.backends.options import GeneratorOptions
from cast_sim.errors import BackendError

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "cast_sim.generators"


@dataclass(frozen=True)
class GeneratorInput:
    """What a generator sees of one object.

    Attributes:
        name: The object's name in the scene (``mug_0``).
        label: Its label (``mug``).
        crop: h x w x 3 uint8 photo crop around the object (with a margin).
        mask: h x w bool object mask in the crop.
        points: N x 3 visible points of the object, world frame (z up, support at z = 0), m.
        box: ``(x0, y0, x1, y1)`` of the crop in photo pixels.
    """

    name: str
    label: str
    crop: np.ndarray
    mask: np.ndarray
    points: np.ndarray
    box: tuple[int, int, int, int]

    def rgba(self, background: int | None = None) -> np.ndarray:
        """The crop with the mask as alpha (or composited on a grey ``background``)."""
        alpha = (self.mask * 255).astype(np.uint8)
        if background is None:
            return np.dstack([self.crop[..., :3], alpha])
        out = np.where(self.mask[..., None], self.crop[..., :3], np.uint8(background))
        return out.astype(np.uint8)


@runtime_checkable
class ObjectGenerator(Protocol):
    """The plugin protocol: one object in, one mesh in the generator's canonical frame out."""

    name: str

    def generate(self, item: GeneratorInput) -> trimesh.Trimesh:
        """A mesh of the object, z up, in the generator's own frame and scale."""
        ...


@dataclass(frozen=True)
class Generated:
    """A generated mesh placed in the world.

    Attributes:
        mesh_world: The aligned mesh, world frame.
        alignment: The similarity that placed it.
        method: ``generator:<name>``.
        warnings: Repairs and fit problems.
    """

    mesh_world: trimesh.Trimesh
    alignment: Alignment
    method: str
    warnings: list[str]


Factory = Callable[[GeneratorOptions], ObjectGenerator]
_REGISTRY: dict[str, Factory] = {}


def register(name: str, factory: Factory) -> None:
    """Add (or replace) a generator factory under ``name``."""
    _REGISTRY[name.lower()] = factory


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name.lower(): ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available() -> list[str]:
    """Every generator name: built-in adapters, registered factories and entry points."""
    return sorted({*_REGISTRY, *_entry_points()})


def _factory(name: str) -> Factory:
    key = name.lower()
    if key in _REGISTRY:
        return _REGISTRY[key]
    eps = _entry_points()
    if key in eps:
        try:
            loaded = eps[key].load()
        except Exception as e:  # noqa: BLE001 - a broken plugin must not crash with a traceback
            raise BackendError(f"generator plugin {name!r} ({eps[key].value}) failed to load: {e}") from None
        return loaded if _takes_options(loaded) else (lambda _opts, f=loaded: f())
    raise BackendError(f"unknown generator {name!r}; expected one of {', '.join(available())} "
                       f"(or a plugin in the entry point group {ENTRY_POINT_GROUP!r})")


def _takes_options(fn: Callable) -> bool:
    import inspect

    try:
        return len(inspect.signature(fn).parameters) >= 1
    except (TypeError, ValueError):
        return False


def check_generator(name: str) -> None:
    """Fail early (BackendError) when ``name`` is unknown or its package is missing."""
    factory = _factory(name)
    check = getattr(factory, "check", None)
    if check is not None:
        check()


def load_generator(options: GeneratorOptions) -> ObjectGenerator:
    """Instantiate the generator ``options.name`` (loads its weights)."""
    gen = _factory(options.name)(options)
    if not isinstance(gen, ObjectGenerator):
        raise BackendError(f"generator {options.name!r} does not implement generate(item) -> Trimesh")
    return gen


def crop_input(name: str, label: str, photo: np.ndarray, mask: np.ndarray, points: np.ndarray,
               margin: float) -> GeneratorInput:
    """The :class:`GeneratorInput` of the object under ``mask`` (H x W bool)."""
    v, u = np.nonzero(mask)
    h, w = mask.shape
    pad_u = round(margin * (u.max() - u.min() + 1))
    pad_v = round(margin * (v.max() - v.min() + 1))
    x0, x1 = max(0, u.min() - pad_u), min(w, u.max() + 1 + pad_u)
    y0, y1 = max(0, v.min() - pad_v), min(h, v.max() + 1 + pad_v)
    return GeneratorInput(name, label, photo[y0:y1, x0:x1, :3].copy(), mask[y0:y1, x0:x1].copy(),
                          np.asarray(points, float), (int(x0), int(y0), int(x1), int(y1)))


def generate_object(
    generator: ObjectGenerator,
    item: GeneratorInput,
    K: np.ndarray,
    world_from_camera: np.ndarray,
    full_mask: np.ndarray,
    options: GeneratorOptions,
) -> Generated:
    """Run ``generator`` on one object and align its mesh to the visible points.

    Raises:
        BackendError: The generator failed or returned an empty mesh.
    """
    try:
        mesh = generator.generate(item)
    except BackendError:
        raise
    except Exception as e:  # noqa: BLE001 - third-party model code: report, don't crash
        raise BackendError(f"generator {generator.name!r} failed on {item.name}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise BackendError(f"generator {generator.name!r} returned no mesh for {item.name}")
    warnings: list[str] = []
    mesh = mesh.copy()
    mesh.merge_vertices()
    if not mesh.is_watertight:
        mesh.fill_holes()
        trimesh.repair.fix_normals(mesh)
        warnings.append(f"generator {generator.name}: mesh was not watertight; holes filled"
                        + ("" if mesh.is_watertight else " (still open)"))
    alignment = align_to_points(mesh, item.points, options.align, camera=(K, world_from_camera),
                                mask=full_mask)
    world = alignment.apply(mesh)
    if world.volume < 0:
        world.invert()
    return Generated(world, alignment, f"generator:{generator.name}", warnings)


# --- built-in adapters ---------------------------------------------------------------

# The adapters target each project's published inference API; they run only where the
# package and weights are installed (none is a dependency of cast-sim).

_Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


def _pil(array: np.ndarray):
    from PIL import Image

    return Image.fromarray(array)


@dataclass
class _Adapter:
    name: str
    module: str
    hint: str
    default_weights: str
    options: GeneratorOptions
    model: object = None

    def _torch_device(self) -> str:
        if self.options.device != "auto":
            return self.options.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"


class TripoSR(_Adapter):
    """TripoSR (``tsr`` package, github.com/VAST-AI-Research/TripoSR), MIT."""

    def generate(self, item: GeneratorInput) -> trimesh.Trimesh:
        tsr = require("tsr.system", "the triposr generator", self.hint)
        import torch

        if self.model is None:
            self.model = tsr.TSR.from_pretrained(self.options.weights or self.default_weights,
                                                 config_name="config.yaml", weight_name="model.ckpt")
            self.model.to(self._torch_device())
        torch.manual_seed(self.options.seed)
        with torch.no_grad():
            codes = self.model([_pil(item.rgba(background=128))], device=self._torch_device())
            mesh = self.model.extract_mesh(codes, True, resolution=256)[0]
        return trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)


class StableFast3D(_Adapter):
    """Stable Fast 3D (``sf3d`` package, github.com/Stability-AI/stable-fast-3d)."""

    def generate(self, item: GeneratorInput) -> trimesh.Trimesh:
        sf3d = require("sf3d.system", "the sf3d generator", self.hint)
        import torch

        if self.model is None:
            self.model = sf3d.SF3D.from_pretrained(self.options.weights or self.default_weights,
                                                   config_name="config.yaml",
                                                   weight_name="model.safetensors")
            self.model.to(self._torch_device()).eval()
        torch.manual_seed(self.options.seed)
        with torch.no_grad():
            mesh, _ = self.model.run_image(_pil(item.rgba()), bake_resolution=512)
        mesh = mesh if isinstance(mesh, trimesh.Trimesh) else mesh.to_geometry()
        out = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
        out.apply_transform(_Y_UP_TO_Z_UP)  # glTF convention: y up
        return out


class Trellis(_Adapter):
    """TRELLIS image-to-3D (``trellis`` package, github.com/microsoft/TRELLIS), MIT."""

    def generate(self, item: GeneratorInput) -> trimesh.Trimesh:
        pipelines = require("trellis.pipelines", "the trellis generator", self.hint)
        if self.model is None:
            self.model = pipelines.TrellisImageTo3DPipeline.from_pretrained(
                self.options.weights or self.default_weights)
            self.model.to(self._torch_device())
        out = self.model.run(_pil(item.rgba()), seed=self.options.seed, formats=["mesh"])
        mesh = out["mesh"][0]
        verts = mesh.vertices.detach().cpu().numpy()
        faces = mesh.faces.detach().cpu().numpy()
        result = trimesh.Trimesh(verts, faces, process=True)
        result.apply_transform(_Y_UP_TO_Z_UP)
        return result


class Sam3dObjects(_Adapter):
    """SAM 3D Objects (``sam3d_objects`` package, github.com/facebookresearch/sam-3d-objects)."""

    def generate(self, item: GeneratorInput) -> trimesh.Trimesh:
        module = require("sam3d_objects", "the sam3d generator", self.hint)
        if self.model is None:
            self.model = module.Inference(self.options.weights or self.default_weights, compile=False)
        out = self.model(item.crop[..., :3], item.mask, seed=self.options.seed)
        mesh = out.get("mesh") if isinstance(out, dict) else getattr(out, "mesh", None)
        if mesh is None:
            raise BackendError("sam3d: the inference output holds no mesh (only Gaussian splats?)")
        result = mesh if isinstance(mesh, trimesh.Trimesh) else trimesh.Trimesh(
            np.asarray(mesh.vertices), np.asarray(mesh.faces), process=True)
        result = result.copy()
        result.apply_transform(_Y_UP_TO_Z_UP)
        return result


def _builtin(cls: type[_Adapter], name: str, module: str, hint: str, weights: str) -> None:
    def factory(options: GeneratorOptions) -> ObjectGenerator:
        require(module, f"the {name} generator", hint)
        return cls(name, module, hint, weights, options)  # type: ignore[return-value]

    factory.check = lambda: require(module, f"the {name} generator", hint)  # type: ignore[attr-defined]
    register(name, factory)


_builtin(TripoSR, "triposr", "tsr", "pip install git+https://github.com/VAST-AI-Research/TripoSR.git",
         "stabilityai/TripoSR")
_builtin(Trellis, "trellis", "trellis", "install TRELLIS from https://github.com/microsoft/TRELLIS "
         "(its setup.sh)", "JeffreyXiang/TRELLIS-image-large")
_builtin(StableFast3D, "sf3d", "sf3d", "pip install git+https://github.com/Stability-AI/stable-fast-3d.git",
         "stabilityai/stable-fast-3d")
_builtin(Sam3dObjects, "sam3d", "sam3d_objects",
         "install SAM 3D Objects from https://github.com/facebookresearch/sam-3d-objects",
         "facebook/sam-3d-objects")
