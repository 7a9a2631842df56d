"""``cast_sim/PickPlace-v0``: lift one object of the exported scene with a robot.

    env = gym.make("cast_sim/PickPlace-v0", scene="out/", target="mug_0", reward_type="dense")

The robot (the built-in floating parallel-jaw gripper, or ``robot_xml=``) is attached to
the scene through MjSpec at the mount described in :mod:`cast_sim.envs.robot`. Only
objects the jaws can close around are targets (:func:`graspable_objects`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco import MujocoEnv

from cast_sim.envs.robot import ROBOT_PREFIX, RobotInfo, attach_robot
from cast_sim.envs.scene_env import SceneEnv
from cast_sim.errors import CastSimError, InputError
from cast_sim.scene import Scene

log = logging.getLogger(__name__)

REWARD_TYPES = ("dense", "sparse")
CONTROL_MODES = ("delta", "absolute")
"""PickPlace-v0's ``control_mode`` values (see :class:`PickPlaceEnv`)."""

# Delta control (``control_mode="delta"``): what an action component of +-1 does per step.
EE_MAX_STEP = 0.01
"""Pinch-point setpoint displacement along a world axis, metres (0.5 m/s at the default
``frame_skip`` of 10 x 2 ms)."""
YAW_MAX_STEP = 0.1
"""Hand yaw setpoint change, radians."""
SETPOINT_MAX_LEAD = 0.05
"""The pinch-point setpoint stays within this of the measured pinch point per axis,
metres, so pressing against an obstacle does not wind the setpoint up (the servo lag at
full speed is about 3 cm)."""
CTRL_MAX_STEP_FRACTION = 0.05
"""``robot_xml`` robots: an actuator's setpoint change, as a fraction of its ctrlrange."""

# Which objects are targets.
BUILTIN_OPENING = 0.10
"""Full opening of the built-in gripper's jaws, metres."""
GRASP_MARGIN = 0.005
"""Clearance per jaw side: graspable objects are at most ``opening - 2 * GRASP_MARGIN``
wide (9 cm for the built-in gripper), metres."""
MIN_GRASP_HEIGHT = 0.02
"""Objects flatter than this (plates, lids) are not targets, metres."""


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


def grasp_report(
    scene: Scene, opening: float = BUILTIN_OPENING, margin: float = GRASP_MARGIN
) -> dict[str, str | None]:
    """Why each object of ``scene`` is not a target, or None when it is graspable.

    Graspable: narrowest horizontal width (:func:`grasp_width`) <= ``opening - 2 *
    margin``, at least :data:`MIN_GRASP_HEIGHT` tall, and not supporting another object.

    Returns:
        Object name -> None (graspable) or a short reason, in ``scene.json`` order.
    """
    supporting = {r.parent for r in scene.relations if r.kind == "support"}
    limit = opening - 2 * margin
    report: dict[str, str | None] = {}
    for o in scene.objects:
        mesh = o.world_mesh
        width, _ = grasp_width(mesh.vertices[:, :2])
        height = float(mesh.extents[2])
        if width > limit:
            report[o.name] = f"{width * 100:.1f} cm wide > {limit * 100:.1f} cm"
        elif height < MIN_GRASP_HEIGHT:
            report[o.name] = f"{height * 100:.1f} cm tall < {MIN_GRASP_HEIGHT * 100:.1f} cm"
        elif o.name in supporting:
            report[o.name] = "another object rests on it"
        else:
            report[o.name] = None
    return report


def graspable_objects(
    scene: Scene, opening: float = BUILTIN_OPENING, margin: float = GRASP_MARGIN
) -> list[str]:
    """Names of the objects a gripper opening ``opening`` metres can take (:func:`grasp_report`)."""
    return [n for n, why in grasp_report(scene, opening, margin).items() if why is None]


def default_target(
    scene: Scene, opening: float = BUILTIN_OPENING, margin: float = GRASP_MARGIN
) -> str:
    """The smallest graspable object (:func:`grasp_report`), by bounding-box volume."""
    report = grasp_report(scene, opening, margin)
    volumes = {o.name: float(np.prod(o.world_mesh.extents)) for o in scene.objects}
    candidates = [(volumes[n], n) for n, why in report.items() if why is None]
    if not candidates:
        reasons = "; ".join(f"{n}: {why}" for n, why in report.items())
        raise CastSimError(
            f"no object fits a {opening * 100:.0f} cm gripper opening with nothing on top ({reasons}); "
            f"pass opening= for a wider gripper"
        )
    return min(candidates)[1]


class PickPlaceEnv(SceneEnv):
    """Lift ``target`` at least ``lift_height`` above where it started, holding it.

    Action (``control_mode``), for the built-in gripper five numbers, one per actuator
    (x, y, z, yaw, grip), every actuator a position servo:

    - ``"delta"`` (default): ``Box(-1, 1, shape=(5,), float32)``, the robosuite/ManiSkill
      convention. ``a[:3]`` moves the pinch-point setpoint by ``a[:3] * EE_MAX_STEP``
      along world x, y, z (1 cm per step at +-1), ``a[3]`` turns the hand's yaw setpoint
      by ``a[3] * YAW_MAX_STEP`` (0.1 rad), and ``a[4]`` sets the jaws: -1 closed .. +1
      fully open (10 cm), linearly. Setpoints stay inside the actuators' ranges and
      within :data:`SETPOINT_MAX_LEAD` of the measured pinch point. With ``robot_xml``,
      every action component is in [-1, 1] and moves its actuator's setpoint by
      ``a * CTRL_MAX_STEP_FRACTION`` of that actuator's ctrlrange.
    - ``"absolute"``: the actuators' controls themselves (their ``ctrlrange`` is the
      action space). For the built-in gripper: x, y, z of the pinch point in the mount
      frame (metres; z is its height above the floor), yaw (radians) and the jaws'
      half-opening (0 closed .. 0.05 open).

    :meth:`gripper_action` builds the built-in gripper's action, in either mode, that
    heads for a world position.

    Targets: only objects the jaws can close around (:func:`graspable_objects`: at most
    ``opening - 2 * GRASP_MARGIN`` wide, not flat, nothing resting on them) are offered,
    as :attr:`targets`; naming another one is an InputError listing them.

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

    ``reset()`` info: SceneEnv's keys (``scene``, ``object_names``, ``initial_poses``,
    ``success_criterion``, ``action_mode`` = the control mode) with ``target`` set, plus
    ``targets`` (the graspable objects), ``target_start`` (its centre of mass, world),
    ``lift_height`` and ``ee_pos``. ``step`` info: ``is_success``, ``grasped``, ``lift``,
    ``distance``, ``ee_pos`` and the reward terms.

    Args:
        scene: The exported scene folder.
        target: Object to lift, one of :attr:`targets` (default: :func:`default_target`).
        control_mode: ``delta`` or ``absolute`` (above).
        robot_xml: Any MJCF robot instead of the built-in gripper (mount convention in
            :mod:`cast_sim.envs.robot`).
        ee_site: The robot's end-effector site (unprefixed) when ``robot_xml`` is given.
        opening: Full jaw opening of the robot's gripper, metres (decides the targets).
        lift_height: Lift counted as success, metres.
        reward_type: ``dense`` or ``sparse``.
        clearance: Mount distance outside the objects' footprint, metres.
        **kwargs: Everything :class:`SceneEnv` takes (obs_mode, reset_noise, render_mode...)
            except ``action_mode``.
    """

    action_modes = CONTROL_MODES

    def __init__(
        self,
        scene: str | Path,
        *,
        target: str | None = None,
        control_mode: str = "delta",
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
        if control_mode not in CONTROL_MODES:
            raise InputError(
                None, f"control_mode {control_mode!r} is not one of {', '.join(CONTROL_MODES)}"
            )
        if "action_mode" in kwargs:
            raise InputError(
                None,
                f"PickPlace-v0 takes control_mode= ({', '.join(CONTROL_MODES)}), not action_mode=",
            )
        self._robot_args = (robot_xml, ee_site, clearance)
        self.control_mode = control_mode
        self.reward_type = reward_type
        self.lift_height = float(lift_height)
        self._opening = float(opening)
        super().__init__(scene, action_mode=control_mode, **kwargs)
        self.target = self._choose_target(target)
        m = self.model
        self._target_index = self.object_names.index(self.target)
        self._target_body = m.body(self.target).id
        self._ee_site = m.site(self.robot.ee_site).id
        self._index_robot()
        self._start_z = 0.0
        self._target_start = np.zeros(3)
        self.observation_space = self._make_observation_space()

    def _choose_target(self, target: str | None) -> str:
        """``target`` when the jaws can take it (else InputError), or :func:`default_target`;
        sets :attr:`targets`."""
        report = grasp_report(self.scene, self._opening)
        self.targets: tuple[str, ...] = tuple(n for n, why in report.items() if why is None)
        """The objects this env accepts as ``target`` (graspable by its jaws)."""
        offered = ", ".join(self.targets) or "(none)"
        if target is not None and target not in self.object_names:
            raise InputError(
                None,
                f"target {target!r} is not an object; objects are: {', '.join(self.object_names)}; "
                f"graspable targets: {offered}",
            )
        if target is not None and report[target] is not None:
            raise InputError(
                None,
                f"target {target!r} cannot be grasped by a {self._opening * 100:.0f} cm gripper "
                f"({report[target]}); graspable targets: {offered}",
            )
        return target or default_target(self.scene, self._opening)

    def _index_robot(self) -> None:
        """The robot's joints and their qpos/dof addresses, its home pose and controls in the
        initial state, and its actuators' control ranges (checked for ``delta`` control)."""
        m = self.model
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
        self._ctrl_low, self._ctrl_high = m.actuator_ctrlrange.T.copy()
        if self.control_mode == "delta" and not self.robot.builtin:
            unlimited = [
                m.actuator(a).name for a in range(m.nu) if self._ctrl_high[a] <= self._ctrl_low[a]
            ]
            if unlimited:
                raise InputError(
                    self.robot.xml,
                    f"control_mode 'delta' needs a ctrlrange on every actuator; none on: "
                    f"{', '.join(unlimited)} (give one, or pass control_mode='absolute')",
                )

    # ----------------------------------------------------------------------- the robot

    def _customize_spec(self, spec: mujoco.MjSpec) -> None:
        robot_xml, ee_site, clearance = self._robot_args
        self.robot: RobotInfo = attach_robot(
            spec, self.scene, robot_xml, ee_site=ee_site, clearance=clearance
        )

    def _set_action_space(self):
        if self.control_mode == "absolute":
            return MujocoEnv._set_action_space(self)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.model.nu,), dtype=np.float32)
        return self.action_space

    def _robot_body_ids(self) -> set[int]:
        m = self.model
        return {b for b in range(m.nbody) if m.body(b).name.startswith(ROBOT_PREFIX)}

    def gripper_action(self, pinch: np.ndarray, close_angle: float, opening: float) -> np.ndarray:
        """The built-in gripper's action that heads its pinch point for a world position.

        In ``absolute`` mode the action's setpoints are the pose itself; in ``delta`` mode
        it is the normalised step towards it (clipped to [-1, 1], so a far pose takes
        several steps: call it every step).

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
        goal = np.clip([p[0], p[1], p[2], yaw, opening / 2], self._ctrl_low, self._ctrl_high)
        if self.control_mode == "absolute":
            return goal.astype(np.float32)
        ctrl = self.data.ctrl
        move = self.robot.world_from_mount(goal[:3]) - self.robot.world_from_mount(ctrl[:3])
        lo, hi = self._ctrl_low[4], self._ctrl_high[4]
        action = [*(move / EE_MAX_STEP), (goal[3] - ctrl[3]) / YAW_MAX_STEP,
                  2 * (goal[4] - lo) / (hi - lo) - 1]  # fmt: skip
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _ctrl_from_action(self, action: np.ndarray) -> np.ndarray:
        """The actuator controls of ``action`` (already of the action space's shape)."""
        if self.control_mode == "absolute":
            return action
        a = np.clip(action, -1.0, 1.0)
        lo, hi = self._ctrl_low, self._ctrl_high
        if not self.robot.builtin:
            return np.clip(self.data.ctrl + a * CTRL_MAX_STEP_FRACTION * (hi - lo), lo, hi)
        # Built-in gripper: ctrl = (x, y, z) of the pinch point in the mount frame, yaw, grip.
        ctrl = self.data.ctrl.copy()
        c, s = np.cos(self.robot.mount_yaw), np.sin(self.robot.mount_yaw)
        dx, dy, dz = a[:3] * EE_MAX_STEP
        xyz = ctrl[:3] + [c * dx + s * dy, -s * dx + c * dy, dz]
        measured = self.robot.mount_from_world(self.data.site_xpos[self._ee_site])
        ctrl[:3] = np.clip(xyz, measured - SETPOINT_MAX_LEAD, measured + SETPOINT_MAX_LEAD)
        ctrl[3] += a[3] * YAW_MAX_STEP
        ctrl[4] = lo[4] + 0.5 * (a[4] + 1.0) * (hi[4] - lo[4])
        return np.clip(ctrl, lo, hi)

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
        self._target_start = self.data.xipos[self._target_body].copy()

    def _get_reset_info(self) -> dict[str, Any]:
        return {
            **super()._get_reset_info(),
            "target": self.target,
            "targets": list(self.targets),
            "target_start": self._target_start.copy(),
            "lift_height": self.lift_height,
            "success_criterion": (
                f"{self.target} touched by two robot bodies and lifted >= {self.lift_height:g} m "
                "above its height at reset"
            ),
            "ee_pos": self.data.site_xpos[self._ee_site].copy(),
        }

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        ctrl = self._ctrl_from_action(self._checked_action(action))
        self.do_simulation(ctrl, self.frame_skip)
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
            "ee_pos": ee.copy(), "reward_reach": reach, "reward_grasp": float(grasped),
            "reward_lift": lift_term,
        }  # fmt: skip
        return self._get_obs(), reward, success, False, info
