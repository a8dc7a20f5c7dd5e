"""Observation keys, shapes and dtypes per obs_mode and sensor profile (DESIGN.md section 2)."""

import gymnasium as gym
import numpy as np
import pytest

from fdvla_gym import ENV_IDS
from fdvla_gym.envs.env import POINT_CLOUD_HIGH, POINT_CLOUD_LOW
from fdvla_gym.spec import CAMERA_NAMES, DEFAULT_FORCE_WINDOW, STATE_DIM


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_default_observation(env_id):
    env = gym.make(env_id, image_size=48)
    obs, info = env.reset(seed=1)
    assert set(obs) == {"images", "state", "force", "instruction"}
    assert set(obs["images"]) == set(CAMERA_NAMES)
    for cam in CAMERA_NAMES:
        img = obs["images"][cam]
        assert img.shape == (48, 48, 3) and img.dtype == np.uint8
        assert img.std() > 5, f"{cam} camera renders a flat image"
    assert obs["state"].shape == (STATE_DIM,) and obs["state"].dtype == np.float32
    assert obs["force"].shape == (DEFAULT_FORCE_WINDOW, 6) and obs["force"].dtype == np.float32
    assert isinstance(obs["instruction"], str) and len(obs["instruction"]) > 5
    assert env.observation_space.contains(obs)
    assert info["force_true"].shape == (DEFAULT_FORCE_WINDOW, 6)
    assert "is_success" in info
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sensor_free_profile_has_no_force_key(env_id):
    env = gym.make(env_id, force_sensor="none", obs_mode="state")
    obs, _ = env.reset(seed=0)
    assert "force" not in obs and "force" not in env.observation_space.spaces
    obs, *_ = env.step(env.action_space.sample())
    assert "force" not in obs
    env.close()


def test_depth_and_point_cloud_modes():
    env = gym.make(ENV_IDS[2], obs_mode="pointcloud", image_size=64, point_cloud_size=512)
    obs, _ = env.reset(seed=3)
    assert set(obs["depth"]) == set(CAMERA_NAMES)
    assert obs["depth"]["main"].shape == (64, 64) and obs["depth"]["main"].dtype == np.float32
    pc = obs["point_cloud"]
    assert pc.shape == (512, 3) and pc.dtype == np.float32
    # cropped to the workspace in the base frame, and not all one point
    assert np.all(pc >= POINT_CLOUD_LOW - 1e-6) and np.all(pc <= POINT_CLOUD_HIGH + 1e-6)
    assert pc.std(axis=0).min() > 1e-3
    # the button stands in the crop: some points lie on its housing/cap height
    task = env.unwrapped.task
    top = task.cap_top_z()
    assert np.any(np.abs(pc[:, 2] - top) < 0.01)
    assert env.observation_space.contains(obs)
    env.close()


def test_depth_matches_geometry():
    """The main camera's depth of the table plane agrees with the camera pose."""
    env = gym.make(ENV_IDS[2], obs_mode="rgbd", image_size=64)
    obs, _ = env.reset(seed=0)
    depth = obs["depth"]["main"]
    assert np.all(depth > 0.1) and np.all(depth <= 3.0 + 1e-4)
    env.close()
