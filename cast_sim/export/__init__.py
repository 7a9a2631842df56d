"""Export stage: convex decomposition, mass and inertia, appearance, MJCF / URDF / USD, preview.

    from cast_sim.export import export, ExportOptions
    result = export(scene, "out/", formats=("mjcf", "urdf", "usd"))

Names load on first use (:mod:`cast_sim.lazy`): the options import nothing heavy.
"""

from cast_sim.lazy import lazy_names

_HOME = {
    "FORMATS": "cast_sim.export.stage",
    "CoacdOptions": "cast_sim.export.options",
    "Decomposition": "cast_sim.export.collision",
    "ExportOptions": "cast_sim.export.options",
    "ExportResult": "cast_sim.export.stage",
    "add_preview": "cast_sim.export.stage",
    "bake_appearance": "cast_sim.export.appearance",
    "compute_collision": "cast_sim.export.collision",
    "compute_mass": "cast_sim.export.mass",
    "decompose_files": "cast_sim.export.decompose",
    "decompose_meshes": "cast_sim.export.collision",
    "density_for_label": "cast_sim.export.mass",
    "export": "cast_sim.export.stage",
    "resolve_formats": "cast_sim.export.stage",
    "write_formats": "cast_sim.export.stage",
    "write_preview": "cast_sim.export.preview",
}
"""Where each name is defined."""

__all__ = sorted(_HOME)

__getattr__, __dir__ = lazy_names(__name__, _HOME)
