"""``cast_sim/PickPlace-v0``: lift one object of the exported scene with a robot.

    env = gym.make("cast_sim/PickPlace-v0", scene="out/", target="mug_0", reward_type="dense")

The robot (the built-in floating parallel-jaw gripper, or ``robot_xml=``) is attached to
the scene through MjSpec at the mount described in :mod:`cast_sim.envs.robot`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from cast_sim.envs.robot import ROBOT_PREFIX, RobotInfo, attach_robot
from cast_sim.envs.scene_env import SceneEnv
from cast_sim.errors import CastSimError, InputError
from cast_sim.scene import Scene

log = logging.getLogger(__name__)

REWARD_TYPES = ("dense", "sparse")
BUILTIN_OPENING = 0.10
"""Full opening of the built-in gripper's jaws, metres."""
MIN_GRASP_HEIGHT = 0.02


def grasp_width(points_xy: np.ndarray, steps: int = 90) -> tuple[float, float]:
    """Narrowest horizontal width of a point set and the direction it is measured along.

    Args:
        points_xy: N x 2 points (world xy).
        steps: Directions tried over 180 degrees.

    Returns:
        (width in metres, angle in radians of the direction the jaws close along).
    """
    angles = np.linspace(0.0, np.pi, steps, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    proj = np.asarray(points_xy, float) @ dirs.T
    widths = proj.max(axis=0) - proj.min(axis=0)
    k = int(np.argmin(widths))
    return float(widths[k]), float(angles[k])


def default_target(scene: Scene, opening: float = BUILTIN_OPENING, margin: float = 0.01) -> str:
    """The smallest graspable object: narrow enough for the jaws, nothing stacked on it.

    Graspable: narrowest horizontal width <= ``opening - 2 * margin``, at least
    :data:`MIN_GRASP_HEIGHT` tall, and not supporting another object. Smallest: by
    bounding-box volume.
    """
    supporting = {r.parent for r in scene.relations if r.kind == "support"}
    candidates, report = [], []
    for o in scene.objects:
        mesh = o.world_mesh
        width, _ = grasp_width(mesh.vertices[:, :2])
        height = float(mesh.extents[2])
        report.append(f"{o.name} ({width * 100:.1f} cm wide)")
        if (
            width <= opening - 2 * margin
            and height >= MIN_GRASP_HEIGHT
            and o.name not in supporting
        ):
            candidates.append((float(np.prod(mesh.extents)), o.name))
    if not candidates:
        raise CastSimError(
            f"no object fits a {opening * 100:.0f} cm gripper opening with nothing on top; objects: "
            f"{', '.join(report)}; pass target= explicitly"
        )
    return min(candidates)[1]


class PickPlaceEnv(SceneEnv):
    """Lift ``target`` at least ``lift_height`` above where it started, holding it.

    Action: one number per robot actuator, the actuator's control (its ``ctrlrange`` is
    the action space). For the built-in gripper that is five position targets in the
    mount frame: x, y, z of the pinch point (metres; z is its height above the floor),
    yaw (radians) and the half-opening of the jaws (0 closed .. 0.05 open); see
    :meth:`gripper_action` to build one from a world position.

    Observation (``obs_mode="state"``): a flat float64 vector: robot joint positions,
    robot joint velocities, end-effector position (3, world), target position minus
    end-effector position (3), target lift above its start (1), then the 13 numbers per
    object of :class:`SceneEnv`. Other ``obs_mode`` values give a Dict as in SceneEnv.

    Reward: ``dense`` = reach + grasp + lift, in [0, 3]: reach = 1 - tanh(10 d) with d the
    distance end effector to target centre of mass; grasp = 1 while two or more robot
    bodies touch the target; lift = clip(lift / lift_height, 0, 1) while grasped.
    ``sparse`` = 1 on success, else 0. Success (``info["is_success"]``, terminates the
    episode): grasped and lifted by ``lift_height``. Truncation: ``max_episode_steps``
    (300 by default in the registration).

    Args:
        scene: The exported scene folder.
        target: Object to lift (default: :func:`default_target`).
        robot_xml: Any MJCF robot instead of the built-in gripper (mount convention in
            :mod:`cast_sim.envs.robot`).
        ee_site: The robot's end-effector site (unprefixed) when ``robot_xml`` is given.
        opening: Largest object width the robot's gripper can take, for the default target.
        lift_height: Lift counted as success, metres.
        reward_type: ``dense`` or ``sparse``.
        clearance: Mount distance outside the objects' footprint, metres.
        **kwargs: Everything :class:`SceneEnv` takes (obs_mode, reset_noise, render_mode...).
    """

    def __init__(
        self,
        scene: str | Path,
        *,
        target: str | None = None,
        robot_xml: str | Path | None = None,
        ee_site: str | None = None,
        opening: float = BUILTIN_OPENING,
        lift_height: float = 0.05,
        reward_type: str = "dense",
        clearance: float = 0.15,
        **kwargs: Any,
    ) -> None:
        if reward_type not in REWARD_TYPES:
            raise InputError(
                None, f"reward_type {reward_type!r} is not one of {', '.join(REWARD_TYPES)}"
            )
        self._robot_args = (robot_xml, ee_site, clearance)
        self.reward_type = reward_type
        self.lift_height = float(lift_height)
        self._opening = float(opening)
        self._target_arg = target
        super().__init__(scene, **kwargs)

        m = self.model
        self.target = target or default_target(self.scene, opening)
        if self.target not in self.object_names:
            raise InputError(
                None,
                f"target {self.target!r} is not an object; objects are: {', '.join(self.object_names)}",
            )
        self._target_index = self.object_names.index(self.target)
        self._target_body = m.body(self.target).id
        self._ee_site = m.site(self.robot.ee_site).id
        self._robot_joints = [j for j in range(m.njnt) if m.joint(j).name.startswith(ROBOT_PREFIX)]
        self._robot_qpos = np.concatenate(
            [np.arange(m.jnt_qposadr[j], m.jnt_qposadr[j] + len(self.robot.home_qpos[m.joint(j).name]))
             for j in self._robot_joints]
        ).astype(int)  # fmt: skip
        dof_counts = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3}
        self._robot_dof = np.concatenate(
            [np.arange(m.jnt_dofadr[j], m.jnt_dofadr[j] + dof_counts.get(int(m.jnt_type[j]), 1))
             for j in self._robot_joints]
        ).astype(int)  # fmt: skip
        for j in self._robot_joints:
            adr = m.jnt_qposadr[j]
            value = self.robot.home_qpos[m.joint(j).name]
            self._initial_qpos[adr : adr + len(value)] = value
        for a in range(m.nu):
            self._initial_ctrl[a] = self.robot.home_ctrl.get(m.actuator(a).name, 0.0)
        self._start_z = 0.0
        self.observation_space = self._make_observation_space()

    # ----------------------------------------------------------------------- the robot

    def _customize_spec(self, spec: mujoco.MjSpec) -> None:
        robot_xml, ee_site, clearance = self._robot_args
        self.robot: RobotInfo = attach_robot(
            spec, self.scene, robot_xml, ee_site=ee_site, clearance=clearance
        )

    def _robot_body_ids(self) -> set[int]:
        m = self.model
        return {b for b in range(m.nbody) if m.body(b).name.startswith(ROBOT_PREFIX)}

    def gripper_action(self, pinch: np.ndarray, close_angle: float, opening: float) -> np.ndarray:
        """The built-in gripper's action that moves its pinch point to a world position.

        Args:
            pinch: Target of the pinch point (between the pads), world metres.
            close_angle: World heading (radians) of the direction the jaws close along.
            opening: Full jaw opening, metres (0 closes on whatever is between them).
        """
        if not self.robot.builtin:
            raise CastSimError(
                "gripper_action() drives the built-in gripper only; this env has robot_xml"
            )
        p = self.robot.mount_from_world(np.asarray(pinch, float))
        # Jaws close along the hand's y axis; the jaws are symmetric, so yaw is taken mod pi.
        yaw = close_angle - self.robot.mount_yaw - np.pi / 2
        yaw = float(np.mod(yaw + np.pi / 2, np.pi) - np.pi / 2)
        action = np.array([p[0], p[1], p[2], yaw, opening / 2], dtype=np.float32)
        return np.clip(action, self.action_space.low, self.action_space.high)

    # ------------------------------------------------------------------- observations

    def _state_size(self) -> int:
        return len(self._robot_qpos) + len(self._robot_dof) + 7 + super()._state_size()

    def _state(self) -> np.ndarray:
        ee = self.data.site_xpos[self._ee_site]
        target = self.data.xipos[self._target_body]
        return np.concatenate([
            self.data.qpos[self._robot_qpos], self.data.qvel[self._robot_dof], ee, target - ee,
            [self.lift()], super()._state(),
        ])  # fmt: skip

    def _make_observation_space(self):
        if not hasattr(self, "_robot_dof"):
            return None  # SceneEnv's constructor asks before the robot's joints are known
        return super()._make_observation_space()

    # ---------------------------------------------------------------------- the task

    def lift(self) -> float:
        """Height of the target's origin above its height at reset, metres."""
        return float(self.data.xpos[self._target_body][2] - self._start_z)

    def grasped(self) -> bool:
        """True when at least two distinct robot bodies touch the target."""
        m, d = self.model, self.data
        robot = self._robot_bodies
        touching = set()
        for c in d.contact[: d.ncon]:
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            if b1 == self._target_body and b2 in robot:
                touching.add(b2)
            elif b2 == self._target_body and b1 in robot:
                touching.add(b1)
        return len(touching) >= 2

    def _on_reset(self) -> None:
        self._robot_bodies = self._robot_body_ids()
        self._start_z = float(self.data.xpos[self._target_body][2])

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self.do_simulation(np.asarray(action, dtype=np.float64), self.frame_skip)
        ee = self.data.site_xpos[self._ee_site]
        distance = float(np.linalg.norm(self.data.xipos[self._target_body] - ee))
        grasped = self.grasped()
        lift = self.lift()
        success = grasped and lift >= self.lift_height
        reach = 1.0 - float(np.tanh(10.0 * distance))
        lift_term = float(np.clip(lift / self.lift_height, 0.0, 1.0)) if grasped else 0.0
        if self.reward_type == "dense":
            reward = reach + float(grasped) + lift_term
        else:
            reward = float(success)
        info = {
            "is_success": success, "grasped": grasped, "lift": lift, "distance": distance,
            "reward_reach": reach, "reward_grasp": float(grasped), "reward_lift": lift_term,
        }  # fmt: skip
        return self._get_obs(), reward, success, False, info
