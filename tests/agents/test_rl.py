"""stable-baselines3 agents: a few hundred timesteps train, save and load on CPU."""

import gymnasium as gym
import numpy as np
import pytest

from fdvla_gym import agents
from fdvla_gym.agents.base import CheckpointError
from fdvla_gym.agents.rl import train_rl


@pytest.mark.parametrize(
    "algorithm, overrides",
    [
        ("sac", {"learning_starts": 50, "batch_size": 32, "buffer_size": 1000}),
        ("ppo", {"n_steps": 64, "batch_size": 32}),
    ],
)
def test_train_save_load_act(tmp_path, algorithm, overrides):
    agent = train_rl(
        algorithm, "PressButton", 200, tmp_path / algorithm, seed=0, progress=False, **overrides
    )
    assert (tmp_path / algorithm / "model.safetensors").exists()
    assert not list((tmp_path / algorithm).glob("*.pkl"))
    loaded = agents.load(tmp_path / algorithm)
    env = gym.make("fdvla_gym/PressButton-v0", obs_mode="state")
    obs, _ = env.reset(seed=1)
    assert np.array_equal(agent.act(obs), loaded.act(obs))
    # the policy learned something: its weights differ from a fresh init
    fresh = agents.make(algorithm, task="PressButton", **overrides)
    trained = dict(loaded.model.policy.state_dict())
    assert any(
        not np.array_equal(v.numpy(), trained[k].numpy())
        for k, v in fresh.model.policy.state_dict().items()
    )
    env.close()


def test_rl_agent_needs_force_when_trained_with_it():
    agent = agents.make("sac", task="PressButton", learning_starts=10, buffer_size=100)
    with pytest.raises(KeyError, match="force"):
        agent.act({"state": np.zeros(26, np.float32)})


def test_corrupt_rl_checkpoint_refused(tmp_path):
    agent = agents.make("ppo", task="PressButton", n_steps=16, batch_size=8)
    agent.save(tmp_path)
    data = (tmp_path / "model.safetensors").read_bytes()
    (tmp_path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        agents.load(tmp_path)
