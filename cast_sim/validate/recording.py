"""The Rerun recording of a validation: input photo and masks, settle runs, drift curves.

Layout of the ``.rrd``:

- ``/input/photo``, ``/input/masks``: the photo and the instance masks (labelled by object).
- ``/<engine>/<name>``: the object's visual mesh (static) and its pose on the ``sim_time``
  timeline; ``/<engine>/floor`` the support plane; ``/<engine>/camera`` the input camera.
- ``/drift/<engine>/<name>/translation`` (m) and ``.../rotation`` (deg): the drift from the
  start pose over time.

A blueprint lays out the photo, one 3D view per engine and the drift plots.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial.transform import Rotation

from cast_sim.scene import Scene
from cast_sim.validate.report import judge

APPLICATION_ID = "cast_sim_validate"
TIMELINE = "sim_time"


def _blueprint(scene: Scene, engines: tuple[str, ...]) -> rrb.Blueprint:
    views_3d = [rrb.Spatial3DView(origin=f"/{e}", name=f"{e} settle") for e in engines]
    plots = []
    for e in engines:
        for quantity, unit in (("translation", "m"), ("rotation", "deg")):
            plots.append(
                rrb.TimeSeriesView(
                    origin=f"/drift/{e}",
                    contents=[f"/drift/{e}/{n}/{quantity}" for n in scene.names] or "$origin/**",
                    name=f"{e} {quantity} drift ({unit})",
                )
            )
    left = rrb.Vertical(
        rrb.Spatial2DView(origin="/input", name="input photo and masks"),
        *views_3d,
        row_shares=[1] + [2] * len(views_3d),
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[3, 2]), collapse_panels=True
    )


class SettleRecording:
    """Buffers the settle runs of one validation and writes them to one ``.rrd`` file.

    The static content (photo, masks, meshes, floor, camera) is logged at construction,
    poses are buffered by :meth:`record` and sent as columns by :meth:`close`.

    Args:
        path: The ``.rrd`` file to write.
        scene: The scene being validated.
        engines: The engines that will be recorded.
    """

    def __init__(self, path: Path, scene: Scene, engines: tuple[str, ...]) -> None:
        self.path = Path(path)
        self.scene = scene
        self.engines = engines
        self.initial = {o.name: o.world_from_object for o in scene.objects}
        self._samples: dict[str, list[tuple[float, dict[str, np.ndarray]]]] = defaultdict(list)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(APPLICATION_ID, send_properties=False)
        self.stream.save(self.path, default_blueprint=_blueprint(scene, engines))
        self._log_static()

    def _log_static(self) -> None:
        rec, scene = self.stream, self.scene
        if scene.photo is not None:
            rec.log("/input/photo", rr.Image(np.asarray(scene.photo, dtype=np.uint8)), static=True)
        if scene.masks is not None:
            labels = [rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0, 0))] + [
                rr.AnnotationInfo(id=int(o.mask_id), label=o.name) for o in scene.objects
            ]
            rec.log("/input/masks", rr.AnnotationContext(labels), static=True)
            rec.log(
                "/input/masks",
                rr.SegmentationImage(np.asarray(scene.masks, dtype=np.uint16), opacity=0.5),
                static=True,
            )
        camera = scene.camera
        for engine in self.engines:
            rec.log(f"/{engine}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            rec.log(
                f"/{engine}/floor",
                rr.Boxes3D(
                    half_sizes=[[0.5, 0.5, 0.0005]],
                    centers=[[0, 0, -0.0005]],
                    colors=[(150, 140, 120)],
                    fill_mode="solid",
                ),
                static=True,
            )
            rec.log(
                f"/{engine}/camera",
                rr.Transform3D(
                    translation=camera.world_from_camera[:3, 3],
                    mat3x3=camera.world_from_camera[:3, :3],
                ),
                static=True,
            )
            rec.log(
                f"/{engine}/camera",
                rr.Pinhole(
                    image_from_camera=camera.K,
                    resolution=[camera.width, camera.height],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.1,
                ),
                static=True,
            )
            for o in scene.objects:
                mesh = o.mesh
                rec.log(
                    f"/{engine}/{o.name}",
                    rr.Mesh3D(
                        vertex_positions=np.asarray(mesh.vertices, np.float32),
                        triangle_indices=np.asarray(mesh.faces, np.uint32),
                        vertex_normals=np.asarray(mesh.vertex_normals, np.float32),
                        albedo_factor=[float(c) for c in o.color],
                    ),
                    static=True,
                )

    def record(self, engine: str, sim_time: float, poses: dict[str, np.ndarray]) -> None:
        """Buffer the poses of one engine at one simulated time (a :data:`PoseCallback`)."""
        self._samples[engine].append((float(sim_time), {n: np.array(m) for n, m in poses.items()}))

    def close(self) -> Path:
        """Send the buffered poses and drift curves, flush and close the file."""
        rec = self.stream
        for engine, samples in self._samples.items():
            if not samples:
                continue
            times = rr.TimeColumn(TIMELINE, duration=[t for t, _ in samples])
            for name in self.scene.names:
                mats = np.stack([poses[name] for _, poses in samples])
                quat_xyzw = Rotation.from_matrix(mats[:, :3, :3]).as_quat()  # SciPy and Rerun: xyzw
                rec.send_columns(
                    f"/{engine}/{name}",
                    indexes=[times],
                    columns=rr.Transform3D.columns(
                        translation=mats[:, :3, 3], quaternion=quat_xyzw
                    ),
                )
                drift = np.array([judge(self.initial[name], m)[:2] for m in mats])
                rec.send_columns(
                    f"/drift/{engine}/{name}/translation",
                    indexes=[times],
                    columns=rr.Scalars.columns(scalars=drift[:, 0]),
                )
                rec.send_columns(
                    f"/drift/{engine}/{name}/rotation",
                    indexes=[times],
                    columns=rr.Scalars.columns(scalars=drift[:, 1]),
                )
        rec.flush()
        rec.disconnect()
        return self.path
