"""Every registered id runs under gymnasium's AsyncVectorEnv and SB3's SubprocVecEnv."""

import functools

import gymnasium as gym
import numpy as np
import pytest

import fdvla_gym
from fdvla_gym.envs.wrappers import make_sb3_env


@pytest.mark.parametrize("env_id", fdvla_gym.ENV_IDS)
def test_async_vector_env(env_id):
    envs = gym.vector.AsyncVectorEnv(
        # "module:id" makes spawned workers import fdvla_gym (which registers the ids) first
        [functools.partial(gym.make, f"fdvla_gym:{env_id}", obs_mode="state") for _ in range(2)],
        context="spawn",
    )
    try:
        obs, _ = envs.reset(seed=[5000, 5001])
        assert obs["state"].shape == (2, envs.single_observation_space["state"].shape[0])
        assert not np.array_equal(obs["state"][0], obs["state"][1])
        for _ in range(3):
            obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert reward.shape == (2,) and np.isfinite(obs["state"]).all()
    finally:
        envs.close()


@pytest.mark.parametrize("env_id", fdvla_gym.ENV_IDS)
def test_sb3_subproc_vec_env(env_id):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    task = env_id.split("/")[1].split("-")[0]
    envs = SubprocVecEnv([functools.partial(make_sb3_env, task) for _ in range(2)], "spawn")
    try:
        envs.seed(5000)
        obs = envs.reset()
        actions = np.stack([envs.action_space.sample() for _ in range(2)])
        obs, reward, done, infos = envs.step(actions)
        assert reward.shape == (2,) and all(np.isfinite(v).all() for v in obs.values())
    finally:
        envs.close()
