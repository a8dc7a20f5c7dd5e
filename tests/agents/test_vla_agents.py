"""VLA agents behind the Agent interface: required keys, sensor-free FD-VLA, action queue, configs."""

import numpy as np
import pytest
import torch

from fdvla_gym import agents
from fdvla_gym.agents.base import Agent, MissingObservationKeyError
from fdvla_gym.agents.normalize import Normalizer
from fdvla_gym.agents.vla import AGENT_VARIANTS, make_config

ALL = sorted(AGENT_VARIANTS)
NEEDS_FORCE = ["smolvla_force", "fdvla_force_token", "pi0_force"]


def make_obs(seed=0, size=48, force=True):
    rng = np.random.default_rng(seed)
    obs = {
        "images": {
            c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("main", "wrist")
        },
        "state": rng.standard_normal(26).astype(np.float32),
        "instruction": "insert the plug into the socket",
    }
    if force:
        obs["force"] = rng.standard_normal((24, 6)).astype(np.float32)
    return obs


@pytest.fixture(scope="module")
def tiny_agents():
    torch.manual_seed(0)
    return {name: agents.make(name, preset="tiny") for name in ALL}


def test_all_registered(tiny_agents):
    assert set(ALL) <= set(agents.available())
    for name, agent in tiny_agents.items():
        assert isinstance(agent, Agent)
        assert agent.name == name
        assert {"images", "state", "instruction"} <= agent.requires
        assert ("force" in agent.requires) == (name in NEEDS_FORCE)


@pytest.mark.parametrize("name", ALL)
def test_act_shape_dtype_range(tiny_agents, name):
    agent = tiny_agents[name]
    agent.reset(seed=0)
    a = agent.act(make_obs())
    assert a.shape == (7,) and a.dtype == np.float32
    assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)


def test_fdvla_is_sensor_free(tiny_agents):
    agent = tiny_agents["fdvla"]
    assert "force" not in agent.requires
    agent.reset(seed=3)
    a_none = agent.act(make_obs(force=False))
    obs_nan = make_obs()
    obs_nan["force"] = np.full((24, 6), np.nan, np.float32)
    agent.reset(seed=3)
    a_nan = agent.act(obs_nan)
    agent.reset(seed=3)
    a_real = agent.act(make_obs())
    np.testing.assert_array_equal(a_none, a_nan)
    np.testing.assert_array_equal(a_none, a_real)


def test_read_only_observations_are_copied_not_aliased():
    """A wire- or dataset-decoded observation is a read-only view; the batch must own its data."""
    from fdvla_gym.agents.vla.policy import obs_to_batch

    obs = make_obs()
    originals = {"state": obs["state"].copy(), "force": obs["force"].copy()}
    for arr in (obs["state"], obs["force"], *obs["images"].values()):
        arr.flags.writeable = False
    batch = obs_to_batch(obs, ("main", "wrist"))
    batch["observation.state"].add_(1.0)
    batch["observation.force"].add_(1.0)
    np.testing.assert_array_equal(obs["state"], originals["state"])
    np.testing.assert_array_equal(obs["force"], originals["force"])


@pytest.mark.parametrize("name", NEEDS_FORCE)
def test_force_agents_refuse_obs_without_force(tiny_agents, name):
    with pytest.raises(MissingObservationKeyError, match="force"):
        tiny_agents[name].act(make_obs(force=False))


def test_force_agents_read_force(tiny_agents):
    for name in NEEDS_FORCE:
        agent = tiny_agents[name]
        agent.reset(seed=1)
        a1 = agent.predict_chunk(make_obs())
        obs = make_obs()
        obs["force"] = obs["force"] * 5.0
        agent.reset(seed=1)
        a2 = agent.predict_chunk(obs)
        assert not np.allclose(a1, a2), name


def test_sample_noise_scale_zero_makes_the_chunk_a_function_of_the_observation():
    torch.manual_seed(0)
    sampled = agents.make("smolvla", preset="tiny")
    centred = agents.make("smolvla", preset="tiny", sample_noise_scale=0.0)
    centred.core.load_state_dict(sampled.core.state_dict())
    obs = make_obs()
    chunks = {}
    for name, agent in (("sampled", sampled), ("centred", centred)):
        for seed in (1, 2):
            agent.reset(seed=seed)
            chunks[name, seed] = agent.predict_chunk(obs)
    assert not np.allclose(chunks["sampled", 1], chunks["sampled", 2])
    np.testing.assert_array_equal(chunks["centred", 1], chunks["centred", 2])
    assert not np.allclose(chunks["centred", 1], chunks["sampled", 1])


def test_action_queue_replans_every_n_action_steps():
    agent = agents.make("smolvla", preset="tiny", chunk_size=6, n_action_steps=3)
    calls = []
    orig = agent.predict_chunk

    def counting(obs):
        calls.append(1)
        return orig(obs)

    agent.predict_chunk = counting
    agent.reset(seed=0)
    actions = [agent.act(make_obs(i)) for i in range(7)]
    assert len(calls) == 3  # steps 0, 3, 6
    agent.reset()
    agent.act(make_obs())
    assert len(calls) == 4  # reset clears the queue
    assert all(a.shape == (7,) for a in actions)


def test_same_seed_same_actions_and_different_seed_differs(tiny_agents):
    agent = tiny_agents["fdvla"]
    agent.reset(seed=7)
    c1 = agent.predict_chunk(make_obs())
    agent.reset(seed=7)
    c2 = agent.predict_chunk(make_obs())
    agent.reset(seed=8)
    c3 = agent.predict_chunk(make_obs())
    np.testing.assert_array_equal(c1, c2)
    assert not np.allclose(c1, c3)
    assert c1.shape == (agent.config.chunk_size, 7)


def test_stats_normalisation_roundtrip_and_effect():
    stats = {
        "observation.state": {
            "mean": [1.0] * 26,
            "std": [2.0] * 26,
            "min": [-5.0] * 26,
            "max": [5.0] * 26,
        },
        "action": {"mean": [0.1] * 7, "std": [0.5] * 7, "min": [-1.0] * 7, "max": [1.0] * 7},
        "observation.force": {
            "mean": [0.0] * 6,
            "std": [3.0] * 6,
            "min": [-9.0] * 6,
            "max": [9.0] * 6,
        },
    }
    n = Normalizer(stats, {"observation.state": "mean_std", "action": "min_max"})
    x = torch.randn(4, 26)
    torch.testing.assert_close(
        n.unnormalize("observation.state", n.normalize("observation.state", x)), x
    )
    torch.testing.assert_close(
        n.normalize("observation.state", torch.full((26,), 3.0)), torch.ones(26)
    )
    torch.testing.assert_close(
        n.normalize("action", torch.tensor([-1.0, 1.0, 0.0] + [0.0] * 4))[:3],
        torch.tensor([-1.0, 1.0, 0.0]),
    )
    assert torch.equal(n.normalize("observation.force", x), x)  # no mode -> identity
    n2 = Normalizer.from_dict(n.to_dict())
    torch.testing.assert_close(n2.normalize("action", x[:, :7]), n.normalize("action", x[:, :7]))
    with pytest.raises(ValueError, match="mode"):
        Normalizer(stats, {"action": "zscore"})
    # (window, 6) force broadcast from (6,) stats
    n3 = Normalizer(stats, {"observation.force": "mean_std"})
    f = torch.ones(2, 24, 6) * 3.0
    torch.testing.assert_close(n3.normalize("observation.force", f), torch.ones(2, 24, 6))
    # an agent made without stats uses identity until set_stats
    agent = agents.make("smolvla", preset="tiny")
    assert torch.equal(agent.normalizer.normalize("observation.state", x), x)
    agent.set_stats(stats)
    torch.testing.assert_close(agent.normalizer.normalize("observation.state", x), (x - 1.0) / 2.0)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"chunk_size": 0}, "chunk_size"),
        ({"n_action_steps": 99}, "n_action_steps"),
        ({"image_size": 30}, "image_size"),
        ({"force_mode": "raw"}, "force_mode"),
        ({"preset": "huge"}, "preset"),
        ({"vlm_layers": 9}, "vlm_layers"),
        ({"lr": -1.0}, "lr"),
        ({"state_norm": "zscore"}, "state_norm"),
        ({"sample_noise_scale": -0.5}, "sample_noise_scale"),
        ({"sample_noise_scale": float("nan")}, "sample_noise_scale"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        make_config("fdvla", **kwargs)


def test_pi0_rejects_fdm_modes():
    from fdvla_gym.agents.vla import VLAConfig

    with pytest.raises(ValueError, match="force_mode"):
        VLAConfig(family="pi0", force_mode="distilled")
