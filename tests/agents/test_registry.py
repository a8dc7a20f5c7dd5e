"""Every registered agent builds through agents.make and acts inside the action space."""

import gymnasium as gym
import numpy as np
import pytest

from fdvla_gym import ENV_IDS, agents
from fdvla_gym.agents.base import CheckpointError
from fdvla_gym.agents.scripted import PRIVILEGED_AGENTS, PRIVILEGED_ENV
from fdvla_gym.evaluate import obs_mode_for

# tiny settings so every agent builds in seconds
OVERRIDES = {
    "sac": {"learning_starts": 10, "batch_size": 8, "buffer_size": 500},
    "ppo": {"n_steps": 16, "batch_size": 8},
}


def _make(name, env):
    if name in PRIVILEGED_AGENTS:
        return agents.make(name, env=env)
    kwargs = dict(OVERRIDES.get(name, {}))
    if name not in ("random", "sac", "ppo"):
        kwargs["preset"] = "tiny"
    if name in ("sac", "ppo"):
        kwargs["task"] = env.unwrapped.task.name
    return agents.make(name, **kwargs)


def test_available_lists_every_family():
    names = set(agents.available())
    assert {"smolvla", "smolvla_force", "fdvla", "fdvla_force_token", "pi0", "pi0_force"} <= names
    assert {"dp3", "sac", "ppo", "scripted", "random"} <= names


@pytest.mark.parametrize("name", agents.available())
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_agent_acts_on_env_observation(name, env_id):
    probe_env = gym.make(env_id, obs_mode="state")
    agent = _make(name, probe_env)
    mode = "state" if PRIVILEGED_ENV in agent.requires else obs_mode_for(agent)
    env = (
        probe_env
        if mode == "state"
        else gym.make(env_id, obs_mode=mode, image_size=64, point_cloud_size=256)
    )
    if name in PRIVILEGED_AGENTS:
        agent = _make(name, env)
    obs, _ = env.reset(seed=0)
    agent.reset(seed=0)
    for _ in range(3):
        action = agent.act(obs)
        assert action.shape == (7,) and action.dtype == np.float32
        assert env.action_space.contains(action), action
        obs, *_ = env.step(action)
    env.close()
    if env is not probe_env:
        probe_env.close()


def test_unknown_agent_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown agent 'gpt5'.*available agents: .*fdvla"):
        agents.make("gpt5")


@pytest.mark.parametrize("name", ["smolvla", "fdvla", "dp3", "ppo"])
def test_an_unknown_config_field_is_a_value_error_naming_it(name):
    with pytest.raises(ValueError, match=r"unknown .* config field\(s\) \['not_a_field'\]"):
        agents.make(name, preset="smoke", not_a_field=3)


def test_load_refuses_non_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        agents.load(tmp_path / "nothing")
    (tmp_path / "model.pkl").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(CheckpointError, match="pickle"):
        agents.load(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        agents.load(tmp_path)


def test_scripted_agent_needs_its_env():
    with pytest.raises(ValueError, match="env=env"):
        agents.make("scripted")


def test_random_agent_is_seeded():
    a, b = agents.make("random"), agents.make("random")
    a.reset(seed=3)
    b.reset(seed=3)
    obs = {"state": np.zeros(26, np.float32)}
    assert np.array_equal(a.act(obs), b.act(obs))


@pytest.mark.parametrize("name", ["fdvla", "dp3", "sac"])
def test_invalid_config_in_checkpoint_names_the_file(tmp_path, name):
    import json

    env = gym.make("fdvla_gym/PressButton-v1", obs_mode="state")
    agent = _make(name, env)
    env.close()
    agent.save(tmp_path)
    payload = json.loads((tmp_path / "config.json").read_text())
    payload["config"]["not_a_field"] = 1
    (tmp_path / "config.json").write_text(json.dumps(payload))
    with pytest.raises(CheckpointError, match=r"config\.json holds an invalid .* config"):
        agents.load(tmp_path)
