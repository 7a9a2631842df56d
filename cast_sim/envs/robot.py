"""Attaching a robot to an exported scene with MjSpec, and where it stands.

Mount convention (for the built-in gripper and any ``robot_xml``): the robot model's
world frame is placed at the *mount*, a frame on the floor (z = 0) beside the scene,
``clearance`` metres outside the objects' footprint on the far side from the camera,
with +x pointing at the scene centre and +z up. An arm whose base sits at its model
origin and faces +x (MuJoCo Menagerie's convention) therefore stands beside the table
facing the objects. Every name of the robot gets the prefix ``robot/``; its keyframe
``home`` (else its first keyframe, else qpos0) is the reset state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from cast_sim.errors import InputError
from cast_sim.scene import Scene

BUILTIN_GRIPPER = Path(__file__).parent / "assets" / "gripper.xml"
ROBOT_PREFIX = "robot/"
EE_SITE_CANDIDATES = ("pinch", "grasp_site", "gripper", "ee_site", "attachment_site", "tcp")
"""Sites tried, in order, as the end effector when ``ee_site`` is not given."""


@dataclass(frozen=True)
class RobotInfo:
    """What an environment needs to know about the attached robot.

    Attributes:
        xml: The robot's MJCF file.
        builtin: True for cast-sim's floating gripper (its action helpers apply).
        ee_site: Prefixed name of the end-effector site (reach reward, observation).
        mount_pos: Mount origin in the world, metres.
        mount_yaw: Mount heading about z, radians (+x of the mount towards the scene).
        home_qpos: Prefixed joint name -> its qpos at reset.
        home_ctrl: Prefixed actuator name -> its control at reset.
    """

    xml: Path
    builtin: bool
    ee_site: str
    mount_pos: np.ndarray
    mount_yaw: float
    home_qpos: dict[str, np.ndarray] = field(default_factory=dict)
    home_ctrl: dict[str, float] = field(default_factory=dict)

    def world_from_mount(self, point: np.ndarray) -> np.ndarray:
        """A point in mount coordinates expressed in the world."""
        c, s = np.cos(self.mount_yaw), np.sin(self.mount_yaw)
        p = np.asarray(point, float)
        return self.mount_pos + np.array([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]])

    def mount_from_world(self, point: np.ndarray) -> np.ndarray:
        """A world point expressed in mount coordinates."""
        c, s = np.cos(self.mount_yaw), np.sin(self.mount_yaw)
        d = np.asarray(point, float) - self.mount_pos
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])


def scene_footprint(scene: Scene) -> tuple[np.ndarray, float]:
    """Centre (x, y) and radius of the objects' footprint on the floor."""
    pts = np.concatenate([o.world_mesh.bounds[:, :2] for o in scene.objects])
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    corners = np.concatenate([_corners(o) for o in scene.objects])
    return centre, float(np.max(np.linalg.norm(corners - centre, axis=1)))


def _corners(o) -> np.ndarray:
    lo, hi = o.world_mesh.bounds[:, :2]
    return np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])


def mount_pose(scene: Scene, clearance: float = 0.15) -> tuple[np.ndarray, float]:
    """Mount origin (on the floor) and heading: beyond the objects, facing the camera side.

    The mount stands opposite the camera (along the camera's viewing direction projected
    on the floor) so the robot does not hide the scene from the ``input`` camera.

    Returns:
        (position (3,), yaw in radians of the mount's +x axis).
    """
    centre, radius = scene_footprint(scene)
    forward = scene.camera.world_from_camera[:3, 2][:2]
    norm = np.linalg.norm(forward)
    forward = forward / norm if norm > 1e-6 else np.array([1.0, 0.0])
    pos = centre + (radius + clearance) * forward
    yaw = float(np.arctan2(-forward[1], -forward[0]))
    return np.array([pos[0], pos[1], 0.0]), yaw


def _home(child: mujoco.MjSpec) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    model = child.compile()
    data = mujoco.MjData(model)
    keys = [model.key(i).name for i in range(model.nkey)]
    if keys:
        mujoco.mj_resetDataKeyframe(model, data, keys.index("home") if "home" in keys else 0)
    sizes = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
    qpos = {}
    for j in range(model.njnt):
        adr, n = model.jnt_qposadr[j], sizes.get(int(model.jnt_type[j]), 1)
        qpos[ROBOT_PREFIX + model.joint(j).name] = data.qpos[adr : adr + n].copy()
    ctrl = {ROBOT_PREFIX + model.actuator(a).name: float(data.ctrl[a]) for a in range(model.nu)}
    return qpos, ctrl


def _fit_builtin_reach(child: mujoco.MjSpec, reach: float, half_width: float) -> None:
    # The gripper's slides cover the whole footprint, whatever the scene's size.
    for axis, lo, hi in (("x", -0.1, reach), ("y", -half_width, half_width)):
        child.joint(axis).range = [lo, hi]
        child.actuator(axis).ctrlrange = [lo, hi]


def attach_robot(
    spec: mujoco.MjSpec,
    scene: Scene,
    robot_xml: str | Path | None = None,
    *,
    ee_site: str | None = None,
    clearance: float = 0.15,
) -> RobotInfo:
    """Attach ``robot_xml`` (default: the built-in gripper) at the scene's mount, in place.

    Args:
        spec: The scene's MjSpec (its keyframes already removed).
        scene: The scene (for the mount pose).
        robot_xml: Any MJCF robot; its world frame goes to the mount (module docstring).
        ee_site: End-effector site of the robot, unprefixed; default: the first of
            :data:`EE_SITE_CANDIDATES` the robot has.
        clearance: Distance of the mount outside the objects' footprint, metres.

    Returns:
        The robot's :class:`RobotInfo`.
    """
    builtin = robot_xml is None
    xml = Path(robot_xml) if robot_xml is not None else BUILTIN_GRIPPER
    if not xml.is_file():
        raise InputError(xml, "robot MJCF not found")
    try:
        child = mujoco.MjSpec.from_file(str(xml))
    except ValueError as e:
        raise InputError(xml, f"MuJoCo cannot read this robot MJCF: {e}") from e
    pos, yaw = mount_pose(scene, clearance)
    if builtin:
        _, radius = scene_footprint(scene)
        _fit_builtin_reach(child, reach=2 * radius + clearance + 0.05, half_width=radius + 0.1)
    sites = [s.name for s in child.sites]
    site = ee_site or next((c for c in EE_SITE_CANDIDATES if c in sites), None)
    if site is None or site not in sites:
        raise InputError(
            xml,
            f"no end-effector site {ee_site or ''!r}; pass ee_site= one of: {', '.join(sites) or '(none)'}",
        )
    home_qpos, home_ctrl = _home(child)
    for key in list(child.keys):
        child.delete(key)
    frame = spec.worldbody.add_frame(
        pos=pos.tolist(), quat=[np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    )
    spec.attach(child, prefix=ROBOT_PREFIX, frame=frame)
    return RobotInfo(
        xml=xml,
        builtin=builtin,
        ee_site=ROBOT_PREFIX + site,
        mount_pos=pos,
        mount_yaw=yaw,
        home_qpos=home_qpos,
        home_ctrl=home_ctrl,
    )
