"""Quadric decimation that keeps a mesh a closed solid (shared by completion and export)."""

from __future__ import annotations

import numpy as np
import trimesh


def decimate_watertight(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh | None:
    """``mesh`` simplified to at most ``max_faces`` triangles, or None if no try stays watertight.

    Open3D's quadric decimation occasionally opens a mesh at the requested count; a slightly
    smaller target usually does not, so 100 %, 90 % and 75 % of ``max_faces`` are tried.
    """
    import open3d as o3d

    o3m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, float)),
                                    o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))
    for target in (max_faces, int(max_faces * 0.9), int(max_faces * 0.75)):
        out = o3m.simplify_quadric_decimation(target_number_of_triangles=target)
        out.remove_degenerate_triangles()
        out.remove_unreferenced_vertices()
        result = trimesh.Trimesh(np.asarray(out.vertices), np.asarray(out.triangles), process=True)
        if result.is_watertight and result.is_volume and len(result.faces) <= max_faces:
            return result
    return None
