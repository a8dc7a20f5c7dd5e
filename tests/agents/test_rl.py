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
    env = gym.make("fdvla_gym/PressButton-v1", obs_mode="state")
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


def _weights(agent) -> dict[str, np.ndarray]:
    return {k: v.numpy().copy() for k, v in agent.model.policy.state_dict().items()}


def test_same_seed_same_training(tmp_path):
    overrides = {"learning_starts": 40, "batch_size": 16, "buffer_size": 500}
    first = train_rl("sac", "PressButton", 120, tmp_path / "a", seed=3, progress=False, **overrides)
    second = train_rl(
        "sac", "PressButton", 120, tmp_path / "b", seed=3, progress=False, **overrides
    )
    a, b = _weights(first), _weights(second)
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_monitor_log_and_periodic_checkpoint(tmp_path):
    out = tmp_path / "ppo"
    train_rl(
        "ppo", "PressButton", 320, out, progress=False, save_every=64, n_steps=64, batch_size=32
    )
    rows = (out / "monitor.csv").read_text().splitlines()
    # a JSON header line, the column names, then one row per finished 150-step episode
    assert rows[1].split(",")[:3] == ["r", "l", "t"] and "is_success" in rows[1]
    assert len(rows) - 2 == 320 // 150
    assert agents.load(out).name == "ppo"


def test_interrupted_training_keeps_a_loadable_checkpoint(tmp_path, monkeypatch):
    from fdvla_gym.envs.env import ContactRichEnv

    calls = {"n": 0}
    step = ContactRichEnv.step

    def step_then_interrupt(self, action):
        calls["n"] += 1
        if calls["n"] == 100:
            raise KeyboardInterrupt
        return step(self, action)

    monkeypatch.setattr(ContactRichEnv, "step", step_then_interrupt)
    out = tmp_path / "sac"
    with pytest.raises(KeyboardInterrupt):
        train_rl("sac", "PressButton", 1000, out, progress=False, save_every=None,
                 learning_starts=20, batch_size=16, buffer_size=500)  # fmt: skip
    loaded = agents.load(out)
    assert loaded.name == "sac"
    # the weights saved on Ctrl-C are the trained ones, not a fresh init
    fresh = agents.make(
        "sac", task="PressButton", learning_starts=20, batch_size=16, buffer_size=500
    )
    saved, init = _weights(loaded), _weights(fresh)
    assert any(not np.array_equal(saved[k], init[k]) for k in saved)


def test_training_into_a_trained_agent_is_refused_and_keeps_it(tmp_path):
    out = tmp_path / "ppo"
    kwargs = {"progress": False, "save_every": None, "n_steps": 16, "batch_size": 8}
    train_rl("ppo", "PressButton", 16, out, seed=0, **kwargs)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(ValueError, match="already holds a trained agent.*--overwrite"):
        train_rl("ppo", "PressButton", 16, out, seed=1, **kwargs)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    train_rl("ppo", "PressButton", 16, out, seed=1, overwrite=True, **kwargs)
    assert agents.load(out).name == "ppo"
