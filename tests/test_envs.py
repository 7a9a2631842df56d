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
from cast_sim.envs import BUILTIN_GRIPPER, PickPlaceEnv, SceneEnv, default_target, grasp_width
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
    assert obs.shape == (13 * n,)
    # A resting scene starts from keyframe "initial": the quaternions are unit and the
    # objects stay where they are over a short settle.
    states = obs.reshape(n, 13)
    np.testing.assert_allclose(np.linalg.norm(states[:, 3:7], axis=1), 1.0, atol=1e-9)
    for _ in range(25):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert reward == 0.0 and not terminated and not truncated
    assert np.abs(obs.reshape(n, 13)[:, :3] - states[:, :3]).max() < 0.02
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
    assert visible and visible <= mask_ids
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
    clean = SceneEnv(scene_dir)
    base = clean.reset(seed=0)[0].reshape(-1, 13)
    env = SceneEnv(scene_dir, reset_noise=noise, reset_yaw_noise=0.0)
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
    env = SceneEnv(scene_dir, reset_noise=0.0, reset_yaw_noise=yaw)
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


def test_scripted_pick_lifts_the_target(scene_dir: Path) -> None:
    example = _example("gym_scripted_pick")
    success, lift = example.run(scene_dir)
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
    assert obs.shape == (13 * len(env.unwrapped.object_names),)
    env.close()
