"""``cast_sim/Scene-v0``: a gymnasium MuJoCo environment over an exported scene folder.

    import gymnasium as gym, cast_sim.envs
    env = gym.make("cast_sim/Scene-v0", scene="out/", obs_mode="rgbd", render_mode="rgb_array")

The model is the folder's ``scene.xml`` (compiled through MjSpec so subclasses can attach
a robot, and Scene-v0 its pusher); the objects start from the poses of keyframe ``initial``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco import MujocoEnv

from cast_sim.envs.robot import mount_pose, scene_footprint
from cast_sim.errors import InputError, SceneFormatError
from cast_sim.scene import PLANE, Scene, load

log = logging.getLogger(__name__)

OBS_MODES = ("state", "rgb", "depth", "segmentation", "rgbd")
RENDER_MODES = ("rgb_array", "depth_array")
ACTION_MODES = ("push", "none")
"""Scene-v0's ``action_mode`` values: a kinematic pusher sphere, or a passive scene."""
OBJECT_STATE_SIZE = 13
"""Per object: pos (3), quat wxyz (4), linear velocity (3, world), angular velocity (3, body)."""
ROBOT_SEGMENT = -1
"""Segmentation value of robot and pusher pixels (objects carry their ``mask_id``, background 0)."""

# The pusher of ``action_mode="push"`` (tuned for tabletop objects of 3-30 cm).
PUSHER_BODY = "cast_sim/pusher"
"""Name of the pusher's body, its free joint and its sphere geom (never an object's name)."""
PUSHER_TARGET = "cast_sim/pusher_target"
"""Name of the mocap body the actions move; the pusher body is welded to it."""
PUSHER_RADIUS = 0.015
"""Radius of the pusher sphere, metres."""
PUSHER_MASS = 0.5
"""Mass of the pusher sphere, kg (gravity-compensated: it floats where its target is)."""
PUSHER_WELD_SOLREF = (0.005, 1.0)
"""The weld's time constant (s) and damping ratio: stiff enough to follow its target within
about half a full step at full speed, soft enough for the 2 ms timestep (at least twice it).
A contact can hold the sphere back where a mocap geom would pass through what it touches
(pressing a sloped object into the floor instead of pushing it)."""
PUSH_MAX_STEP = 0.01
"""Pusher displacement per env step for an action component of +-1, metres (0.5 m/s at
the default ``frame_skip`` of 10 x 2 ms)."""
PUSHER_CLEARANCE = 0.08
"""Distance of the pusher's start outside the objects' footprint (opposite the camera)."""
PUSHER_START_HEIGHT = 0.03
"""Height of the pusher centre above the floor at reset, metres."""
PUSH_REACH = 0.15
"""The pusher's workspace: the footprint's bounding square grown by this in x and y..."""
PUSH_HEADROOM = 0.15
"""...and heights from PUSHER_RADIUS to this above the tallest object's top, metres."""
_IMAGES = {
    "rgb": ("rgb",),
    "depth": ("depth",),
    "segmentation": ("segmentation",),
    "rgbd": ("rgb", "depth"),
}


class SceneEnv(MujocoEnv):
    """The exported scene: objects fall, slide and settle, optionally nudged by a pusher.

    Action (``action_mode``):

    - ``"push"`` (default): ``Box(-1, 1, shape=(3,), float32)``, a normalised delta of a
      pusher sphere of radius :data:`PUSHER_RADIUS`: its target (a mocap body) moves by
      ``action * PUSH_MAX_STEP`` (1 cm per step at +-1) along world x, y, z, interpolated
      over the step's physics substeps, and stays in a box around the objects
      (:data:`PUSH_REACH`, :data:`PUSH_HEADROOM`). The sphere is a gravity-compensated body
      of :data:`PUSHER_MASS` welded to the target (the usual way to drive a body from a
      mocap): it follows within about half a step at full speed, and what it touches is
      pushed rather than passed through. It starts :data:`PUSHER_CLEARANCE` outside the
      objects' footprint on the far side from the camera, at :data:`PUSHER_START_HEIGHT`.
    - ``"none"``: a passive env (nothing acts on the scene). The action space is the
      zero-size ``Box(0, 0, shape=(0,), float32)``; ``step`` takes an empty array (e.g.
      ``env.action_space.sample()``) or None. Use it to watch a scene settle, not to
      train a policy.

    Observation (``obs_mode="state"``): a flat float64 vector, 13 numbers per object in the
    order of ``scene.json`` (``object_names``): position (3, world, object frame origin),
    quaternion wxyz (4), linear velocity (3, world frame) and angular velocity (3, object
    frame; MuJoCo's free-joint convention); with the pusher, the sphere's world position (3) last.
    With another ``obs_mode`` it is a Dict with that vector as ``"state"`` plus images from
    the ``input`` camera: ``"rgb"`` (H x W x 3 uint8), ``"depth"`` (H x W x 1 float32
    metres along the optical axis) and ``"segmentation"`` (H x W x 1 int32: an object's
    ``mask_id`` as in ``masks.png``, 0 background, -1 robot or pusher). ``"rgbd"`` gives
    rgb and depth.

    Reward 0, never terminates (no task; truncation by ``max_episode_steps``, 1000 in the
    registration). ``reset()`` info: ``scene`` (folder), ``object_names``,
    ``initial_poses`` (name -> pos + quat wxyz after reset noise), ``target`` (None),
    ``success_criterion``, ``action_mode``, and with the pusher ``pusher_pos`` (the sphere)
    and ``pusher_target``. ``step`` info: ``pusher_pos`` and ``pusher_target`` with the pusher.

    Args:
        scene: The exported scene folder (with ``scene.json`` and ``scene.xml``).
        action_mode: ``push`` or ``none`` (above).
        obs_mode: One of ``state``, ``rgb``, ``depth``, ``segmentation``, ``rgbd``.
        reset_noise: Half-width in metres of the uniform xy noise added to the pose of every
            object resting on the floor at reset (objects stacked on it move with it).
        reset_yaw_noise: Half-width in radians of the uniform yaw noise at reset; None means
            0.1 rad when ``reset_noise`` > 0, else 0.
        frame_skip: Physics steps per environment step (the exported timestep is 2 ms).
        render_mode: ``rgb_array`` or ``depth_array`` (metres), rendered offscreen.
        width: Image width of renders and camera observations (default: the photo's).
        height: Image height (default: the photo's). Keep the photo's aspect ratio: the
            camera keeps its vertical field of view.
        camera: Camera rendered by ``render()``; observations always use ``input``.
        sleep: Let MuJoCo put resting objects to sleep (they wake when touched). Much faster
            for resting scenes; turn off for exact, always-integrated dynamics.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": list(RENDER_MODES), "render_fps": 50}
    action_modes: ClassVar[tuple[str, ...]] = ACTION_MODES
    """Valid ``action_mode`` values (a subclass with its own actions replaces them)."""

    def __init__(
        self,
        scene: str | Path,
        *,
        action_mode: str = "push",
        obs_mode: str = "state",
        reset_noise: float = 0.0,
        reset_yaw_noise: float | None = None,
        frame_skip: int = 10,
        render_mode: str | None = None,
        width: int | None = None,
        height: int | None = None,
        camera: str = "input",
        sleep: bool = True,
    ) -> None:
        self._check_modes(action_mode, obs_mode, render_mode, reset_noise, reset_yaw_noise)
        # Absolute: MujocoEnv resolves relative model paths against its own assets folder.
        self.scene_dir = Path(scene).resolve()
        self.scene: Scene = load(self.scene_dir)
        if not self.scene.objects:
            raise SceneFormatError(f"{self.scene_dir}: the scene has no objects")
        self.object_names = self.scene.names
        self.action_mode = action_mode
        self.obs_mode = obs_mode
        self.reset_noise = float(reset_noise)
        self.reset_yaw_noise = (
            (0.1 if reset_noise > 0 else 0.0) if reset_yaw_noise is None else float(reset_yaw_noise)
        )
        width = int(width or self.scene.camera.width)
        height = int(height or self.scene.camera.height)

        xml = self.scene_dir / str(self.scene.files.get("mjcf", "scene.xml"))
        object_qpos = self._compile(xml, sleep)
        self.metadata = {
            **self.metadata,
            "render_fps": round(1.0 / (self._compiled.opt.timestep * frame_skip)),
        }

        super().__init__(
            str(xml),
            frame_skip,
            observation_space=None,
            render_mode=render_mode,
            width=width,
            height=height,
            camera_name=camera,
        )
        self._index_model(xml, camera, object_qpos)
        self._roots = _support_roots(self.scene)
        self._renderers: dict[str, mujoco.Renderer] = {}
        self._segment_of_geom = self._segment_table()
        self.observation_space = self._make_observation_space()

    def _check_modes(self, action_mode: str, obs_mode: str, render_mode: str | None,
                     reset_noise: float, reset_yaw_noise: float | None) -> None:
        """InputError for a mode not among the valid ones, or a negative reset noise."""
        if action_mode not in self.action_modes:
            raise InputError(
                None,
                f"action_mode {action_mode!r} is not one of {', '.join(self.action_modes)}",
            )
        if obs_mode not in OBS_MODES:
            raise InputError(None, f"obs_mode {obs_mode!r} is not one of {', '.join(OBS_MODES)}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise InputError(
                None, f"render_mode {render_mode!r} is not one of {', '.join(RENDER_MODES)}"
            )
        if reset_noise < 0 or (reset_yaw_noise is not None and reset_yaw_noise < 0):
            raise InputError(None, "reset_noise and reset_yaw_noise must be >= 0")

    def _compile(self, xml: Path, sleep: bool) -> list[np.ndarray]:
        """Compile ``xml`` through MjSpec (keyframes removed, :meth:`_customize_spec` applied)
        into ``self._compiled``; returns the objects' keyframe poses (qpos, 7 each)."""
        if not xml.is_file():
            raise SceneFormatError(f"{xml}: missing (export the scene with the mjcf format)")
        spec = mujoco.MjSpec.from_file(str(xml))
        object_qpos = _keyframe_object_poses(spec, self.object_names)
        for key in list(spec.keys):
            spec.delete(key)  # an attached robot changes nq: initial poses are set by name instead
        self._customize_spec(spec)
        if sleep:
            spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
        try:
            self._compiled = spec.compile()
        except ValueError as e:
            raise SceneFormatError(f"{xml}: MuJoCo could not compile the scene: {e}") from e
        return object_qpos

    def _index_model(self, xml: Path, camera: str, object_qpos: list[np.ndarray]) -> None:
        """Look up the cameras, the objects' joints and bodies, the pusher; set the initial state."""
        m = self.model
        if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "input") < 0:
            raise SceneFormatError(f"{xml}: no camera named 'input'")
        self._camera_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._camera_id < 0:
            cams = ", ".join(m.camera(i).name for i in range(m.ncam))
            raise InputError(None, f"camera {camera!r} is not in the model; cameras are: {cams}")
        self._qpos_adr = np.array([m.joint(f"{n}_joint").qposadr[0] for n in self.object_names])
        self._dof_adr = np.array([m.joint(f"{n}_joint").dofadr[0] for n in self.object_names])
        self._body_ids = np.array([m.body(n).id for n in self.object_names])
        self._initial_qpos = m.qpos0.copy()
        for adr, pose in zip(self._qpos_adr, object_qpos):
            self._initial_qpos[adr : adr + 7] = pose
        self._initial_ctrl = np.zeros(m.nu)
        # The pusher target's mocap index, or None without one (action_mode "none", subclasses).
        self._pusher: int | None = None
        if self.action_mode == "push":
            self._pusher = int(m.body(PUSHER_TARGET).mocapid[0])
            self._pusher_body = int(m.body(PUSHER_BODY).id)
            self._pusher_qpos = int(m.joint(PUSHER_BODY).qposadr[0])
            self._initial_qpos[self._pusher_qpos : self._pusher_qpos + 7] = [*self._pusher_start, 1, 0, 0, 0]

    # --------------------------------------------------------------- hooks for subclasses

    def _customize_spec(self, spec: mujoco.MjSpec) -> None:
        """Edit the scene's MjSpec before compiling (PickPlace attaches its robot here)."""
        if self.action_mode == "push":
            self._add_pusher(spec)

    def _add_pusher(self, spec: mujoco.MjSpec) -> None:
        centre, radius = scene_footprint(self.scene)
        top = max(float(o.world_mesh.bounds[1, 2]) for o in self.scene.objects)
        reach = radius + PUSH_REACH
        self.pusher_low = np.array([centre[0] - reach, centre[1] - reach, PUSHER_RADIUS])
        self.pusher_high = np.array([centre[0] + reach, centre[1] + reach, top + PUSH_HEADROOM])
        start, _ = mount_pose(self.scene, PUSHER_CLEARANCE)
        start[2] = PUSHER_START_HEIGHT
        self._pusher_start = np.clip(start, self.pusher_low, self.pusher_high)
        spec.worldbody.add_body(name=PUSHER_TARGET, mocap=True, pos=self._pusher_start.tolist())
        body = spec.worldbody.add_body(name=PUSHER_BODY, pos=self._pusher_start.tolist(), gravcomp=1.0)
        body.add_freejoint(name=PUSHER_BODY)
        body.add_geom(
            name=PUSHER_BODY,
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[PUSHER_RADIUS, 0.0, 0.0],
            rgba=[0.9, 0.3, 0.1, 1.0],
            mass=PUSHER_MASS,
        )
        weld = spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1=PUSHER_BODY, name2=PUSHER_TARGET,
                                 objtype=mujoco.mjtObj.mjOBJ_BODY)
        # Anchor at the centre, no offset, identity relative rotation, full torque scale.
        weld.data = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0]
        weld.solref = list(PUSHER_WELD_SOLREF)

    def _set_action_space(self) -> spaces.Box:
        if self.action_mode == "push":
            self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        else:
            self.action_space = spaces.Box(0.0, 0.0, shape=(0,), dtype=np.float32)
        return self.action_space

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model = self._compiled
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    def _state_size(self) -> int:
        return OBJECT_STATE_SIZE * len(self.object_names) + (3 if self._pusher is not None else 0)

    def _state(self) -> np.ndarray:
        if self._pusher is None:
            return self.object_states().ravel()
        return np.concatenate([self.object_states().ravel(), self.pusher_pos()])

    def pusher_pos(self) -> np.ndarray:
        """World position of the pusher sphere's centre (``action_mode="push"`` only)."""
        if self._pusher is None:
            raise InputError(None, f"action_mode {self.action_mode!r} has no pusher; use 'push'")
        return self.data.xpos[self._pusher_body].copy()

    def pusher_target(self) -> np.ndarray:
        """World position of the pusher's target, which the actions move (``"push"`` only)."""
        if self._pusher is None:
            raise InputError(None, f"action_mode {self.action_mode!r} has no pusher; use 'push'")
        return self.data.mocap_pos[self._pusher].copy()

    # --------------------------------------------------------------------- observations

    def object_states(self) -> np.ndarray:
        """N x 13 array: pos, quat wxyz, linear velocity (world), angular velocity (body)."""
        qpos, qvel = self.data.qpos, self.data.qvel
        out = np.empty((len(self.object_names), OBJECT_STATE_SIZE))
        for i, (qa, da) in enumerate(zip(self._qpos_adr, self._dof_adr)):
            out[i, :7] = qpos[qa : qa + 7]
            out[i, 7:] = qvel[da : da + 6]
        return out

    def _make_observation_space(self) -> spaces.Space:
        state = spaces.Box(-np.inf, np.inf, shape=(self._state_size(),), dtype=np.float64)
        if self.obs_mode == "state":
            return state
        h, w = self.height, self.width
        parts: dict[str, spaces.Space] = {"state": state}
        for kind in _IMAGES[self.obs_mode]:
            if kind == "rgb":
                parts["rgb"] = spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8)
            elif kind == "depth":
                parts["depth"] = spaces.Box(0.0, np.inf, shape=(h, w, 1), dtype=np.float32)
            else:
                parts["segmentation"] = spaces.Box(
                    ROBOT_SEGMENT, 65535, shape=(h, w, 1), dtype=np.int32
                )
        return spaces.Dict(parts)

    def _get_obs(self) -> np.ndarray | dict[str, np.ndarray]:
        state = self._state()
        if self.obs_mode == "state":
            return state
        obs: dict[str, np.ndarray] = {"state": state}
        for kind in _IMAGES[self.obs_mode]:
            image = self.render_camera(kind, camera="input")
            obs[kind] = image if kind == "rgb" else image[..., None]
        return obs

    # ------------------------------------------------------------------------ rendering

    def _segment_table(self) -> np.ndarray:
        m = self.model
        table = np.zeros(m.ngeom, dtype=np.int32)
        mask_of_body = {m.body(o.name).id: o.mask_id for o in self.scene.objects}
        robot_bodies = self._robot_body_ids()
        for g in range(m.ngeom):
            body = int(m.geom_bodyid[g])
            if body in mask_of_body:
                table[g] = mask_of_body[body]
            elif body in robot_bodies:
                table[g] = ROBOT_SEGMENT
        return table

    def _robot_body_ids(self) -> set[int]:
        if self.action_mode != "push":
            return set()
        return {int(self.model.body(PUSHER_BODY).id)}

    def render_camera(self, kind: str = "rgb", camera: str | None = None) -> np.ndarray:
        """One image from ``camera`` (default: the render camera) at the env's size.

        Args:
            kind: ``rgb`` (H x W x 3 uint8), ``depth`` (H x W float32 metres) or
                ``segmentation`` (H x W int32, see the class docstring).
            camera: A camera name of the model.
        """
        cam = (
            self._camera_id
            if camera is None
            else mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        )
        renderer = self._renderers.get("main")
        if renderer is None:
            renderer = self._renderers["main"] = mujoco.Renderer(
                self.model, self.height, self.width
            )
        renderer.disable_depth_rendering()
        renderer.disable_segmentation_rendering()
        if kind == "depth":
            renderer.enable_depth_rendering()
        elif kind == "segmentation":
            renderer.enable_segmentation_rendering()
        elif kind != "rgb":
            raise InputError(None, f"image kind {kind!r} is not one of rgb, depth, segmentation")
        renderer.update_scene(self.data, camera=cam)
        image = renderer.render()
        if kind == "segmentation":
            ids, types = image[..., 0], image[..., 1]
            is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
            seg = np.zeros(ids.shape, dtype=np.int32)
            seg[is_geom] = self._segment_of_geom[ids[is_geom]]
            return seg
        return image.astype(np.float32) if kind == "depth" else image.copy()

    def render(self) -> np.ndarray | None:
        """The render camera's view: rgb (``rgb_array``) or metric depth (``depth_array``)."""
        if self.render_mode is None:
            return None
        return self.render_camera("rgb" if self.render_mode == "rgb_array" else "depth")

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        super().close()

    # --------------------------------------------------------------------- reset / step

    def reset_model(self) -> np.ndarray | dict[str, np.ndarray]:
        qpos = self._initial_qpos.copy()
        if self.reset_noise > 0 or self.reset_yaw_noise > 0:
            self._perturb(qpos)
        if self._pusher is not None:
            self.data.mocap_pos[self._pusher] = self._pusher_start
        self.set_state(qpos, np.zeros(self.model.nv))
        self.data.ctrl[:] = self._initial_ctrl
        self._on_reset()
        return self._get_obs()

    def _on_reset(self) -> None:
        pass

    def _get_reset_info(self) -> dict[str, Any]:
        poses = self.object_states()[:, :7]
        info: dict[str, Any] = {
            "scene": str(self.scene_dir),
            "object_names": list(self.object_names),
            "initial_poses": {n: poses[i].copy() for i, n in enumerate(self.object_names)},
            "target": None,
            "success_criterion": "none: Scene-v0 has no task (reward 0, never terminates)",
            "action_mode": self.action_mode,
        }
        if self._pusher is not None:
            info["pusher_pos"], info["pusher_target"] = self.pusher_pos(), self.pusher_target()
        return info

    def _checked_action(self, action: Any) -> np.ndarray:
        """``action`` as a float64 vector of the action space's shape, else InputError."""
        shape = self.action_space.shape
        a = np.zeros(shape) if action is None and shape == (0,) else np.asarray(action, float)
        if a.shape != shape:
            raise InputError(
                None,
                f"action has shape {a.shape}; action_mode {self.action_mode!r} takes shape {shape}",
            )
        if not np.all(np.isfinite(a)):
            raise InputError(None, f"action {a.tolist()} is not finite")
        return a

    def _perturb(self, qpos: np.ndarray) -> None:
        # One draw per support tree, in a fixed order: a stack moves as one (the mug stays on
        # its plate) and the same seed gives the same scene.
        index = {n: i for i, n in enumerate(self.object_names)}
        for root, members in self._roots.items():
            dx, dy = self.np_random.uniform(-self.reset_noise, self.reset_noise, size=2)
            yaw = self.np_random.uniform(-self.reset_yaw_noise, self.reset_yaw_noise)
            pivot = qpos[self._qpos_adr[index[root]] : self._qpos_adr[index[root]] + 2].copy()
            c, s = np.cos(yaw), np.sin(yaw)
            qz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            for name in members:
                a = self._qpos_adr[index[name]]
                rel = qpos[a : a + 2] - pivot
                qpos[a : a + 2] = pivot + [
                    c * rel[0] - s * rel[1] + dx,
                    s * rel[0] + c * rel[1] + dy,
                ]
                quat = np.empty(4)
                mujoco.mju_mulQuat(quat, qz, qpos[a + 3 : a + 7].copy())
                qpos[a + 3 : a + 7] = quat

    def step(self, action: np.ndarray | None) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        a = self._checked_action(action)
        if self._pusher is None:
            self.do_simulation(np.zeros(self.model.nu), self.frame_skip)
            return self._get_obs(), 0.0, False, False, {}
        self._push(np.clip(a, -1.0, 1.0) * PUSH_MAX_STEP)
        return self._get_obs(), 0.0, False, False, {"pusher_pos": self.pusher_pos(),
                                                    "pusher_target": self.pusher_target()}

    def _push(self, delta: np.ndarray) -> None:
        # The mocap pose advances in equal sub-steps, so contacts see a steady motion
        # rather than a 1 cm jump per env step.
        start = self.data.mocap_pos[self._pusher].copy()
        goal = np.clip(start + delta, self.pusher_low, self.pusher_high)
        self.data.ctrl[:] = 0.0
        for k in range(1, self.frame_skip + 1):
            self.data.mocap_pos[self._pusher] = start + (goal - start) * (k / self.frame_skip)
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_rnePostConstraint(self.model, self.data)


def _keyframe_object_poses(spec: mujoco.MjSpec, names: list[str]) -> list[np.ndarray]:
    """qpos (pos + quat wxyz) of each object in keyframe ``initial``, else the body pose."""
    sizes = {mujoco.mjtJoint.mjJNT_FREE: 7, mujoco.mjtJoint.mjJNT_BALL: 4}
    offsets, adr = {}, 0
    for j in spec.joints:
        offsets[j.name] = adr
        adr += sizes.get(j.type, 1)
    key = next((k for k in spec.keys if k.name == "initial"), None)
    key_qpos = np.asarray(key.qpos, float) if key is not None else np.zeros(0)
    poses = []
    for n in names:
        joint = f"{n}_joint"
        if joint not in offsets:
            raise SceneFormatError(f"scene.xml: object {n!r} has no free joint {joint!r}")
        if key_qpos.size == adr:
            poses.append(key_qpos[offsets[joint] : offsets[joint] + 7].copy())
        else:
            body = spec.body(n)
            poses.append(np.array([*body.pos, *body.quat], float))
    if key is None:
        log.warning("scene.xml has no keyframe 'initial'; starting from the bodies' poses")
    return poses


def _support_roots(scene: Scene) -> dict[str, list[str]]:
    """Objects grouped by the floor-resting object at the bottom of their support chain."""
    names = set(scene.names)
    parent = {
        r.child: r.parent for r in scene.relations if r.kind == "support" and r.parent in names
    }
    groups: dict[str, list[str]] = {}
    for n in scene.names:
        root, seen = n, {n}
        while root in parent and parent[root] != PLANE and parent[root] not in seen:
            root = parent[root]
            seen.add(root)
        groups.setdefault(root, []).append(n)
    return {r: groups[r] for r in scene.names if r in groups}
