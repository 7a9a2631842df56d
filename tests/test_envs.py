"""Gymnasium environments over the bundled example, exported once for the module."""

from __future__ import annotations

import importlib.util
import shutil
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cast_sim.envs  # noqa: F401 - registers the ids
from cast_sim.envs import (
    BUILTIN_GRIPPER,
    PickPlaceEnv,
    SceneEnv,
    default_target,
    grasp_width,
    graspable_objects,
)
from cast_sim.envs.pick_place import EE_MAX_STEP, GRASP_MARGIN
from cast_sim.envs.scene_env import PUSH_MAX_STEP, PUSHER_RADIUS, ROBOT_SEGMENT
from cast_sim.errors import InputError

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "assets" / "example"


@pytest.fixture
def scene_dir(exported_example: Path) -> Path:
    # The session's export of the bundled example (conftest); the envs only read it.
    return exported_example


def _example(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _check(env: gym.Env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the unbounded-Box and non-normalised-action hints
        check_env(env.unwrapped, skip_render_check=False)


def test_scene_env_passes_check_env(scene_dir: Path) -> None:
    env = gym.make("cast_sim/Scene-v0", scene=str(scene_dir), render_mode="rgb_array")
    _check(env)
    obs, _ = env.reset(seed=0)
    n = len(env.unwrapped.object_names)
    assert obs.shape == (13 * n + 3,)  # objects, then the pusher's position
    # A resting scene starts from keyframe "initial": the quaternions are unit and the
    # objects stay where they are over a short settle.
    states = obs[: 13 * n].reshape(n, 13)
    np.testing.assert_allclose(np.linalg.norm(states[:, 3:7], axis=1), 1.0, atol=1e-9)
    for _ in range(25):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert reward == 0.0 and not terminated and not truncated
    assert np.abs(obs[: 13 * n].reshape(n, 13)[:, :3] - states[:, :3]).max() < 0.02
    env.close()


def test_pick_place_passes_check_env(scene_dir: Path) -> None:
    env = gym.make(
        "cast_sim/PickPlace-v0", scene=str(scene_dir), reward_type="sparse", render_mode="rgb_array"
    )
    _check(env)
    u = env.unwrapped
    assert u.target == default_target(u.scene)
    assert env.action_space.shape == (5,)
    env.close()


def test_camera_obs_modes_pass_check_env(scene_dir: Path) -> None:
    env = SceneEnv(scene_dir, obs_mode="segmentation", width=160, height=120)
    _check(env)
    obs, _ = env.reset(seed=0)
    seg = obs["segmentation"][..., 0]
    visible = set(np.unique(seg)) - {0}
    mask_ids = {o.mask_id for o in env.scene.objects}
    # The default pusher may be in view: its pixels are ROBOT_SEGMENT (-1).
    assert visible & mask_ids and visible <= mask_ids | {ROBOT_SEGMENT}
    env.close()
    env = SceneEnv(scene_dir, obs_mode="rgbd", width=160, height=120)
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (120, 160, 3) and obs["depth"].shape == (120, 160, 1)
    # The camera looks down at the objects from about a metre away.
    assert 0.3 < float(np.median(obs["depth"])) < 3.0
    env.close()


def test_renders_at_camera_size(scene_dir: Path) -> None:
    env = gym.make("cast_sim/Scene-v0", scene=str(scene_dir), render_mode="rgb_array")
    cam = env.unwrapped.scene.camera
    env.reset(seed=0)
    rgb = env.render()
    assert rgb.shape == (cam.height, cam.width, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 5  # an image, not a blank buffer
    env.close()
    env = gym.make("cast_sim/Scene-v0", scene=str(scene_dir), render_mode="depth_array")
    env.reset(seed=0)
    depth = env.render()
    assert depth.shape == (cam.height, cam.width) and depth.dtype == np.float32
    env.close()


def test_reset_noise_within_bound_and_seeded(scene_dir: Path) -> None:
    noise = 0.02
    clean = SceneEnv(scene_dir, action_mode="none")  # the objects' state only
    base = clean.reset(seed=0)[0].reshape(-1, 13)
    env = SceneEnv(scene_dir, action_mode="none", reset_noise=noise, reset_yaw_noise=0.0)
    a = env.reset(seed=1)[0].reshape(-1, 13)
    b = env.reset(seed=1)[0].reshape(-1, 13)
    c = env.reset(seed=2)[0].reshape(-1, 13)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    d = a[:, :2] - base[:, :2]
    assert np.abs(d).max() <= noise + 1e-12
    assert np.linalg.norm(d, axis=1).min() > 0  # every object moved
    np.testing.assert_allclose(a[:, 2], base[:, 2])  # heights untouched
    yaw = 0.1
    env = SceneEnv(scene_dir, action_mode="none", reset_noise=0.0, reset_yaw_noise=yaw)
    r = env.reset(seed=3)[0].reshape(-1, 13)
    # Yaw about z of quaternion q relative to q0: angle of q * conj(q0).
    w = np.abs(np.sum(r[:, 3:7] * base[:, 3:7], axis=1))
    angle = 2 * np.arccos(np.clip(w, 0, 1))
    assert angle.max() <= yaw + 1e-9 and angle.max() > 0


def test_stepping_is_reproducible(scene_dir: Path) -> None:
    def rollout() -> np.ndarray:
        env = gym.make("cast_sim/PickPlace-v0", scene=str(scene_dir), reset_noise=0.01)
        env.action_space.seed(5)
        env.reset(seed=5)
        for _ in range(20):
            obs, *_ = env.step(env.action_space.sample())
        env.close()
        return obs

    np.testing.assert_array_equal(rollout(), rollout())


@pytest.mark.parametrize("control_mode", ["delta", "absolute"])
def test_scripted_pick_lifts_the_target(scene_dir: Path, control_mode: str) -> None:
    example = _example("gym_scripted_pick")
    success, lift = example.run(scene_dir, control_mode=control_mode)
    assert success
    assert lift >= 0.05


def test_random_policy_example_runs(scene_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _example("gym_random_policy").main([str(scene_dir), "--steps", "20"]) == 0
    out = capsys.readouterr().out
    assert "cast_sim/Scene-v0" in out and "cast_sim/PickPlace-v0" in out


def test_robot_xml_attaches_any_mjcf(scene_dir: Path, tmp_path: Path) -> None:
    robot = tmp_path / "my_robot.xml"
    shutil.copy(BUILTIN_GRIPPER, robot)
    env = PickPlaceEnv(scene_dir, robot_xml=robot, ee_site="pinch")
    env.reset(seed=0)
    assert not env.robot.builtin and env.robot.ee_site == "robot/pinch"
    # The mount is outside the footprint, on the floor, facing the scene centre.
    centre = np.mean([o.world_from_object[:2, 3] for o in env.scene.objects], axis=0)
    heading = np.array([np.cos(env.robot.mount_yaw), np.sin(env.robot.mount_yaw)])
    assert env.robot.mount_pos[2] == 0.0 and heading @ (centre - env.robot.mount_pos[:2]) > 0
    with pytest.raises(Exception, match="built-in"):
        env.gripper_action(np.zeros(3), 0.0, 0.1)
    env.close()
    with pytest.raises(InputError, match="pinch"):
        PickPlaceEnv(scene_dir, robot_xml=robot, ee_site="no_such_site")


def test_bad_options_name_the_valid_ones(scene_dir: Path) -> None:
    with pytest.raises(InputError, match="rgbd"):
        SceneEnv(scene_dir, obs_mode="pointcloud")
    with pytest.raises(InputError, match="mug"):
        PickPlaceEnv(scene_dir, target="teapot")


def test_grasp_width_of_a_rectangle() -> None:
    # 4 cm x 10 cm rectangle turned by 30 degrees: the jaws close across the 4 cm side.
    t = np.radians(30)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    pts = np.array([[-0.02, -0.05], [0.02, -0.05], [0.02, 0.05], [-0.02, 0.05]]) @ rot.T
    width, angle = grasp_width(pts, steps=180)
    assert width == pytest.approx(0.04, abs=1e-3)
    assert np.mod(angle - t, np.pi) == pytest.approx(0.0, abs=0.02)


def test_scene_path_may_be_relative(scene_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # gym.make("cast_sim/Scene-v0", scene="out/") from the folder that holds out/.
    monkeypatch.chdir(scene_dir.parent)
    env = gym.make("cast_sim/Scene-v0", scene=scene_dir.name)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (13 * len(env.unwrapped.object_names) + 3,)  # objects, pusher
    env.close()


# ------------------------------------------------------------- gym conventions (issue)


@pytest.fixture(scope="module")
def push_env(exported_example: Path):
    env = SceneEnv(exported_example)  # action_mode="push" is the default
    yield env
    env.close()


@pytest.fixture(scope="module")
def delta_env(exported_example: Path):
    # A mug is graspable (8 cm across, the jaws open 10 cm); delta control is the default.
    env = PickPlaceEnv(exported_example, target="mug_0")
    yield env
    env.close()


def test_passive_scene_passes_check_env(scene_dir: Path) -> None:
    env = SceneEnv(scene_dir, action_mode="none")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    assert env.action_space.shape == (0,)
    obs, info = env.reset(seed=0)
    assert info["action_mode"] == "none" and "pusher_pos" not in info
    assert obs.shape == (13 * len(env.object_names),)
    # Both spellings of "no action" step the passive scene.
    for action in (env.action_space.sample(), np.zeros(0), None):
        env.step(action)
    with pytest.raises(InputError, match=r"shape \(3,\)"):
        env.step(np.zeros(3))
    env.close()


def test_pusher_moves_by_the_scaled_step_and_pushes(push_env: SceneEnv) -> None:
    env = push_env
    assert env.action_space.shape == (3,)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    _, info = env.reset(seed=0)
    start = info["pusher_target"]
    np.testing.assert_allclose(info["pusher_pos"], start)
    obs, _, _, _, step_info = env.step(np.array([1.0, -0.5, 0.25], np.float32))
    step = PUSH_MAX_STEP * np.array([1, -0.5, 0.25])
    np.testing.assert_allclose(env.pusher_target() - start, step)
    np.testing.assert_allclose(obs[-3:], env.pusher_pos())
    np.testing.assert_allclose(step_info["pusher_pos"], env.pusher_pos())
    np.testing.assert_allclose(step_info["pusher_target"], env.pusher_target())
    # The sphere follows its target through the weld: part way after one step, there after a few.
    moved = (env.pusher_pos() - start) @ step / (step @ step)
    assert 0.2 < moved < 1.0
    for _ in range(5):
        env.step(np.zeros(3))
    np.testing.assert_allclose(env.pusher_pos(), env.pusher_target(), atol=2e-4)
    for _ in range(5):  # out-of-range actions clip to a full step; the floor bounds the pusher
        env.step(np.array([0.0, 0.0, -5.0]))
    assert env.pusher_target()[2] == pytest.approx(PUSHER_RADIUS)
    assert env.pusher_pos()[2] == pytest.approx(PUSHER_RADIUS, abs=1e-3)
    # Driven at the nearest object, the pusher moves it.
    env.reset(seed=0)
    states = env.object_states()
    k = int(np.argmin(np.linalg.norm(states[:, :2] - env.pusher_pos()[:2], axis=1)))
    for _ in range(40):
        env.step(np.clip(np.r_[(states[k, :2] - env.pusher_pos()[:2]) / PUSH_MAX_STEP, 0], -1, 1))
    assert np.linalg.norm(env.object_states()[k, :2] - states[k, :2]) > 0.01
    with pytest.raises(InputError, match="not finite"):
        env.step(np.array([np.nan, 0.0, 0.0]))


def test_pick_place_delta_is_default_and_absolute_passes_check_env(scene_dir: Path) -> None:
    env = PickPlaceEnv(scene_dir, control_mode="absolute")
    _check(env)
    assert env.control_mode == "absolute" and env.action_space.high[2] == pytest.approx(0.6)
    env.close()
    with pytest.raises(InputError, match="control_mode 'joint' is not one of delta, absolute"):
        PickPlaceEnv(scene_dir, control_mode="joint")
    with pytest.raises(InputError, match="not action_mode"):
        PickPlaceEnv(scene_dir, action_mode="push")
    with pytest.raises(InputError, match="action_mode 'arm' is not one of push, none"):
        SceneEnv(scene_dir, action_mode="arm")


def test_delta_action_moves_the_end_effector(delta_env: PickPlaceEnv) -> None:
    env = delta_env
    assert env.control_mode == "delta" and env.action_space.shape == (5,)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    env.reset(seed=0)
    ee = env.data.site_xpos[env._ee_site].copy()
    # Along world x towards the scene (the mount faces it: inside the reach), down, jaws open.
    sx = 1.0 if np.cos(env.robot.mount_yaw) >= 0 else -1.0
    direction = np.array([sx, 0.0, -0.5])
    for _ in range(8):
        env.step(np.r_[direction, 0.0, 1.0].astype(np.float32))
    for _ in range(15):  # hold: the servos settle on the setpoint
        *_, info = env.step(np.array([0, 0, 0, 0, 1.0], np.float32))
    moved = info["ee_pos"] - ee
    np.testing.assert_allclose(moved, 8 * EE_MAX_STEP * direction, atol=0.003)
    # Jaws: -1 closes them fully, +1 opens them fully (10 cm).
    env.step(np.array([0, 0, 0, 0, -1.0], np.float32))
    assert env.data.ctrl[4] == pytest.approx(0.0)
    env.step(np.array([0, 0, 0, 0, 1.0], np.float32))
    assert env.data.ctrl[4] == pytest.approx(0.05)


def test_reset_info_describes_the_episode(
    push_env: SceneEnv, delta_env: PickPlaceEnv, exported_example: Path
) -> None:
    _, info = push_env.reset(seed=0)
    assert info["scene"] == str(exported_example.resolve())
    assert info["object_names"] == push_env.object_names and info["target"] is None
    assert info["action_mode"] == "push" and "success_criterion" in info
    assert list(info["initial_poses"]) == push_env.object_names
    np.testing.assert_allclose(
        info["initial_poses"]["mug_0"],
        push_env.object_states()[push_env.object_names.index("mug_0"), :7],
    )
    _, info = delta_env.reset(seed=0)
    assert info["target"] == "mug_0" and info["action_mode"] == "delta"
    assert "mug_0" in info["success_criterion"] and info["lift_height"] == 0.05
    assert info["targets"] == list(delta_env.targets)
    assert set(info["initial_poses"]) == set(delta_env.object_names)
    assert info["target_start"].shape == (3,) and info["ee_pos"].shape == (3,)
    *_, info = delta_env.step(delta_env.action_space.sample())
    assert {"is_success", "grasped", "lift", "distance", "ee_pos"} <= set(info)


def test_only_graspable_objects_are_targets(delta_env: PickPlaceEnv, scene_dir: Path) -> None:
    # The example's bowl (14.5 cm) and plate (18.5 cm, the mug stands on it) are wider than
    # the 10 cm jaws; the mug (8 cm), bottle and cones fit.
    scene = delta_env.scene
    widths = {o.name: grasp_width(o.world_mesh.vertices[:, :2])[0] for o in scene.objects}
    assert widths["bowl_0"] > 0.10 and widths["plate_0"] > 0.10 and widths["mug_0"] < 0.09
    targets = delta_env.targets
    assert {"mug_0", "bottle_0"} <= set(targets)
    assert "bowl_0" not in targets and "plate_0" not in targets
    assert all(widths[t] <= 0.10 - 2 * GRASP_MARGIN for t in targets)
    assert default_target(scene) in targets
    assert list(targets) == graspable_objects(scene)
    # A narrower gripper takes fewer objects: the 8 cm mug no longer fits 8 cm jaws.
    assert "mug_0" not in graspable_objects(scene, opening=0.08)
    with pytest.raises(
        InputError, match=r"'bowl_0' cannot be grasped.*graspable targets: .*mug_0"
    ) as e:
        PickPlaceEnv(scene_dir, target="bowl_0")
    assert "\n" not in str(e.value)


def test_robot_xml_delta_moves_each_actuator(scene_dir: Path, tmp_path: Path) -> None:
    robot = tmp_path / "my_robot.xml"
    shutil.copy(BUILTIN_GRIPPER, robot)
    env = PickPlaceEnv(scene_dir, robot_xml=robot, ee_site="pinch")
    env.reset(seed=0)
    before = env.data.ctrl.copy()
    env.step(np.array([0, 0, -1, 0, 0], np.float32))
    low, high = env.model.actuator_ctrlrange.T
    assert env.data.ctrl[2] - before[2] == pytest.approx(-0.05 * (high[2] - low[2]))
    env.close()
