"""Load an exported scene folder into a simulator in one call.

    import pybullet
    from cast_sim import load_pybullet

    client = pybullet.connect(pybullet.DIRECT)
    bodies = load_pybullet("out/s", client)      # {"mug_0": 1, ..., "support_plane": 0}
    pybullet.stepSimulation(physicsClientId=client)

:func:`load_pybullet` builds what the PyBullet validation engine settles: each
``urdf/<name>.urdf`` at its ``scene.json`` pose with the URDF's inertia, a ground plane
at z = 0 and the scene's gravity. This module imports no simulator until it is called
(``import cast_sim`` stays light).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from cast_sim.errors import InputError, SceneFormatError

if TYPE_CHECKING:
    import numpy as np

# ----------------------------------------------------------------------------- constants
FLOOR_KEY = "support_plane"
"""Key of the ground plane's body id in :func:`load_pybullet`'s result (no object can be
named so)."""
RESTITUTION = 0.0
"""Restitution of the plane and of every object: settled scenes do not bounce."""
URDF_DIR = "urdf"
"""Folder of the per-object URDFs inside the scene folder (``urdf/<name>.urdf``)."""


def _client_id(client: Any) -> int:
    """The physics client id of ``client``: an int, or a ``pybullet_utils`` BulletClient."""
    cid = getattr(client, "_client", client)
    if isinstance(cid, bool) or not isinstance(cid, int):
        raise InputError(
            None, f"PyBullet client {client!r}: expected the id pybullet.connect() returned "
                  "or a pybullet_utils.bullet_client.BulletClient"
        )
    return cid


def _quat_xyzw(rotation: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    # SciPy and PyBullet both order quaternions x, y, z, w (cast-sim's MJCF is w first).
    return Rotation.from_matrix(rotation).as_quat().tolist()


def load_pybullet(scene_dir: str | Path, client: Any) -> dict[str, int]:
    """Load every object of an exported scene, a ground plane and gravity into PyBullet.

    Each ``urdf/<name>.urdf`` is loaded with ``URDF_USE_INERTIA_FROM_FILE`` (the exported
    mass and inertia, not PyBullet's estimate from the hulls) with its link frame (the
    object frame) at the object's ``world_from_object``; its friction is the object's and
    its restitution 0. The ground is ``pybullet_data``'s ``plane.urdf`` (top at z = 0, fixed,
    lateral friction 1: each object slides with its own coefficient), the validation's own
    (:func:`cast_sim.validate.pybullet_settle.load_floor`). Gravity is the
    scene's; the time step is left as the client has it (PyBullet's default 1/240 s is
    what the validation uses).

    Args:
        scene_dir: A folder written by ``cast-sim export`` with the ``urdf`` format.
        client: A connected physics client: the id ``pybullet.connect`` returned, or a
            ``pybullet_utils.bullet_client.BulletClient``.

    Returns:
        Object name -> body id, in scene order, then :data:`FLOOR_KEY` -> the plane's id.
        PyBullet reports a body's pose at its centre of mass: :func:`world_from_object`
        gives the object frame.

    Raises:
        SceneFormatError: ``scene.json`` cannot be read, a URDF is missing or PyBullet
            cannot load it (nothing stays loaded then).
        InputError: ``client`` is not a connected PyBullet client.
    """
    from cast_sim.scene import load
    from cast_sim.validate.pybullet_settle import import_pybullet, load_floor

    scene_dir = Path(scene_dir)
    scene = load(scene_dir)
    urdfs = [scene_dir / URDF_DIR / f"{o.name}.urdf" for o in scene.objects]
    missing = [f"{URDF_DIR}/{u.name}" for u in urdfs if not u.is_file()]
    if missing:
        raise SceneFormatError(
            f"{scene_dir}: missing URDF file(s) {', '.join(missing)}; export with --format urdf"
        )
    pybullet = import_pybullet()
    cid = _client_id(client)
    if not pybullet.isConnected(physicsClientId=cid):
        raise InputError(None, f"PyBullet client {cid} is not connected (pybullet.connect first)")

    loaded: list[int] = []
    bodies: dict[str, int] = {}
    try:
        plane = load_floor(pybullet, cid)
        loaded.append(plane)
        for o, urdf in zip(scene.objects, urdfs):
            t = o.world_from_object
            try:
                # basePosition/baseOrientation place the URDF link frame (== the object frame).
                body = pybullet.loadURDF(
                    str(urdf),
                    basePosition=t[:3, 3].tolist(),
                    baseOrientation=_quat_xyzw(t[:3, :3]),
                    flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                    physicsClientId=cid,
                )
            except pybullet.error as e:
                raise SceneFormatError(f"{urdf}: PyBullet cannot load it ({e})") from None
            loaded.append(body)
            bodies[o.name] = body
            pybullet.changeDynamics(
                body, -1, lateralFriction=o.friction, restitution=RESTITUTION, physicsClientId=cid
            )
        pybullet.setGravity(*scene.gravity, physicsClientId=cid)
    except BaseException:
        for body in loaded:
            pybullet.removeBody(body, physicsClientId=cid)
        raise
    bodies[FLOOR_KEY] = plane
    return bodies


def world_from_object(body: int, client: Any) -> np.ndarray:
    """The 4x4 ``world_from_object`` of a body :func:`load_pybullet` loaded.

    PyBullet's base pose is the body's centre-of-mass (inertial) frame; this brings it back
    to the URDF link frame, the object frame of ``scene.json``.
    """
    import numpy as np
    from scipy.spatial.transform import Rotation

    from cast_sim.validate.pybullet_settle import import_pybullet

    pybullet = import_pybullet()
    cid = _client_id(client)
    position, quat_xyzw = pybullet.getBasePositionAndOrientation(body, physicsClientId=cid)
    info = pybullet.getDynamicsInfo(body, -1, physicsClientId=cid)

    def rigid(p: Any, q: Any) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(q).as_matrix()
        m[:3, 3] = p
        return m

    world_from_com = rigid(position, quat_xyzw)
    link_from_com = rigid(info[3], info[4])  # the inertial frame in the link frame
    return world_from_com @ np.linalg.inv(link_from_com)
