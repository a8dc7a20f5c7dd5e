"""Every registered id builds, passes gymnasium's checker, and the SB3 view passes SB3's."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fdvla_gym
from fdvla_gym import ENV_IDS
from fdvla_gym.envs.registration import MAX_EPISODE_STEPS, env_id_for, task_name_for
from fdvla_gym.envs.wrappers import make_sb3_env
from fdvla_gym.spec import TASK_NAMES


def test_env_ids_exported():
    assert len(ENV_IDS) == 3
    assert set(ENV_IDS) == {f"fdvla_gym/{t}-v1" for t in TASK_NAMES}
    for env_id in ENV_IDS:
        assert env_id in gym.registry
        assert gym.spec(env_id).max_episode_steps == MAX_EPISODE_STEPS[task_name_for(env_id)]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id, image_size=32)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env_on_wrapper(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = make_sb3_env(env_id)
    try:
        sb3_check_env(env, warn=True)
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"state", "force"}
    finally:
        env.close()


def test_task_name_lookup():
    assert env_id_for("press_button") == "fdvla_gym/PressButton-v1"
    assert env_id_for("InsertPlug") == "fdvla_gym/InsertPlug-v1"
    with pytest.raises(ValueError, match="unknown task 'Juggle'"):
        env_id_for("Juggle")


def test_bad_constructor_arguments_are_named():
    with pytest.raises(ValueError, match="obs_mode"):
        gym.make(ENV_IDS[0], obs_mode="lidar")
    with pytest.raises(ValueError, match="force_sensor"):
        gym.make(ENV_IDS[0], force_sensor="atomic")
    with pytest.raises(ValueError, match="appearance"):
        gym.make(ENV_IDS[0], appearance="neon")


def test_version():
    assert isinstance(fdvla_gym.__version__, str)
    assert np.__version__
