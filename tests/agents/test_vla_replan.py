"""Replanning of the VLA family: ``n_action_steps`` (receding horizon) and ACT temporal ensembling."""

import json
import math

import numpy as np
import pytest

from fdvla_gym import agents, spec
from fdvla_gym.agents.vla import AGENT_VARIANTS, make_config
from fdvla_gym.agents.vla.replan import TemporalEnsembler
from fdvla_gym.train import PRESETS, agent_kwargs


def make_obs(seed=0, size=32):
    return spec.example_observation(size, seed, instruction="press the button")


def count_model_calls(agent):
    """Wrap the network's chunk sampler; returns the list of act-step indices it was called at."""
    calls, orig = [], agent.core.sample_actions
    agent.core.sample_actions = lambda *a, **k: (calls.append(agent._step), orig(*a, **k))[1]
    return calls


def run(agent, steps):
    out = []
    for i in range(steps):
        agent._step = i
        out.append(agent.act(make_obs(i)))
    return np.stack(out)


def hand_chunks(chunk_size, scale=0.01):
    """predict_chunk replacement: the q-th chunk's row j is scale * (10 q + j) in every dim."""
    made = []

    def predict(obs):
        q = len(made)
        made.append(q)
        rows = scale * (10.0 * q + np.arange(chunk_size, dtype=np.float64))
        return np.repeat(rows[:, None], 7, axis=1)

    return predict, made


@pytest.mark.parametrize("k", [1, 3, 6])
def test_replans_every_n_action_steps_counting_model_calls(k):
    agent = agents.make("smolvla", preset="tiny", chunk_size=6, n_action_steps=k)
    calls = count_model_calls(agent)
    agent.reset(seed=0)
    run(agent, 13)
    assert calls == list(range(0, 13, k))  # the model ran at steps 0, k, 2k, ... only
    agent.reset()
    agent._step = 99
    agent.act(make_obs())
    assert calls[-1] == 99 and len(calls) == math.ceil(13 / k) + 1  # reset empties the queue


def test_receding_horizon_executes_the_first_k_actions_of_each_chunk():
    agent = agents.make("smolvla", preset="tiny", chunk_size=6, n_action_steps=2)
    agent.predict_chunk, made = hand_chunks(6)
    actions = run(agent, 6)[:, 0]
    np.testing.assert_allclose(actions, 0.01 * np.array([0, 1, 10, 11, 20, 21]), rtol=1e-6)
    assert made == [0, 1, 2]


def test_a_chunk_for_deploy_is_the_k_actions_act_would_execute():
    """``act_chunk`` (what deploy sends) gives the same k actions, clipped, as k ``act`` calls."""
    from fdvla_gym.agents.base import ChunkedAgent

    local, served = (agents.make("smolvla", preset="tiny", chunk_size=6, n_action_steps=4)
                     for _ in range(2))  # fmt: skip
    for agent in (local, served):
        agent.predict_chunk, _ = hand_chunks(6, scale=0.3)  # rows past 1 are clipped
    assert isinstance(served, ChunkedAgent) and served.actions_per_call == 4
    want = run(local, 8)
    got = np.concatenate([served.act_chunk(make_obs(i)) for i in (0, 4)])
    assert got.shape == (8, 7) and got.dtype == np.float32
    np.testing.assert_array_equal(got, want)
    assert got.max() == 1.0


def test_temporal_ensembler_hand_computed():
    ens = TemporalEnsembler(coeff=0.5, chunk_size=3)
    chunks = [np.array([[10.0 * q + j] for j in range(3)]) for q in range(4)]
    got = [float(ens.update(c)[0]) for c in chunks]
    w1, w2 = math.exp(-0.5), math.exp(-1.0)
    want = [
        0.0,  # only chunk 0
        (1 + 10 * w1) / (1 + w1),  # chunk 0 (oldest, weight 1), chunk 1
        (2 + 11 * w1 + 20 * w2) / (1 + w1 + w2),  # chunks 0, 1, 2
        (12 + 21 * w1 + 30 * w2) / (1 + w1 + w2),  # chunk 0 is used up: chunks 1, 2, 3
    ]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert len(ens) == 2  # chunks 2 and 3 still predict the next step
    ens.reset()
    assert len(ens) == 0 and float(ens.update(chunks[3])[0]) == 30.0


def lerobot_recurrence(chunks, coeff):
    """LeRobot's ACTTemporalEnsembler.update (online weighted mean), batch of one, in numpy."""
    size = chunks[0].shape[0]
    w = np.exp(-coeff * np.arange(size))
    cum = np.cumsum(w)
    ens, count, out = None, None, []
    for c in chunks:
        if ens is None:
            ens, count = c.copy(), np.ones(size, dtype=int)
        else:
            ens = ens * cum[count - 1][:, None] + c[:-1] * w[count][:, None]
            ens = ens / cum[count][:, None]
            count = np.minimum(count + 1, size)
            ens, count = np.concatenate([ens, c[-1:]]), np.concatenate([count, [1]])
        out.append(ens[0])
        ens, count = ens[1:], count[1:]
    return np.stack(out)


@pytest.mark.parametrize("coeff", [0.01, 0.0, -0.3, 1.5])
def test_temporal_ensembler_matches_lerobot(coeff):
    rng = np.random.default_rng(3)
    chunks = [rng.standard_normal((5, 7)) for _ in range(12)]
    ens = TemporalEnsembler(coeff, 5)
    got = np.stack([ens.update(c) for c in chunks])
    np.testing.assert_allclose(got, lerobot_recurrence(chunks, coeff), rtol=1e-10, atol=1e-12)


def test_agent_temporal_ensembling_queries_every_step_and_averages():
    agent = agents.make("fdvla", preset="tiny", chunk_size=4, temporal_ensemble_coeff=0.2)
    assert agent.config.n_action_steps == 1
    calls = count_model_calls(agent)
    agent.reset(seed=0)
    run(agent, 5)
    assert calls == [0, 1, 2, 3, 4]  # the network runs on every step
    agent.predict_chunk, _ = hand_chunks(4)
    agent.reset()
    got = run(agent, 6)
    ref = TemporalEnsembler(0.2, 4)
    predict, _ = hand_chunks(4)
    want = np.stack([np.clip(ref.update(predict(None)), -1, 1) for _ in range(6)])
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[1, 0] == pytest.approx(0.01 * (1 + 10 * math.exp(-0.2)) / (1 + math.exp(-0.2)))
    agent.reset()  # forgets every chunk: the next action is the next chunk's first row
    assert agent.act(make_obs())[0] == pytest.approx(0.01 * 60.0)


def test_deploy_executes_the_ensembled_actions_of_local_act():
    """The deploy chunk rule gives an ensembling agent's averaged actions, one per query, the
    same as ``act`` in evaluation (not the raw first rows of each chunk)."""
    from fdvla_gym.deploy.policy import agent_chunk, chunk_length

    local, served = (
        agents.make("fdvla", preset="tiny", chunk_size=4, temporal_ensemble_coeff=0.2)
        for _ in range(2)
    )
    for agent in (local, served):
        agent.predict_chunk, _ = hand_chunks(4)
        agent.reset()
    assert chunk_length(served) == 1
    want = np.stack([local.act(make_obs(i)) for i in range(5)])
    got = np.concatenate([agent_chunk(served, make_obs(i)) for i in range(5)])
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[1, 0] == pytest.approx(0.01 * (1 + 10 * math.exp(-0.2)) / (1 + math.exp(-0.2)))


def test_ensembling_config_rules():
    assert make_config("smolvla", preset="tiny").n_action_steps == 10  # whole chunk by default
    assert make_config("smolvla", preset="tiny").temporal_ensemble_coeff is None
    with pytest.raises(ValueError, match="n_action_steps must be 1"):
        make_config("smolvla", preset="tiny", temporal_ensemble_coeff=0.01, n_action_steps=5)
    with pytest.raises(ValueError, match="finite"):
        make_config("smolvla", preset="tiny", temporal_ensemble_coeff=float("nan"))
    cfg = make_config("pi0", preset="tiny", temporal_ensemble_coeff=0, n_action_steps=1)
    assert cfg.temporal_ensemble_coeff == 0.0 and cfg.queries_every == 1


@pytest.mark.parametrize(
    "settings", [{"n_action_steps": 3}, {"temporal_ensemble_coeff": 0.1, "n_action_steps": 1}]
)
def test_checkpoint_keeps_replanning(tmp_path, settings):
    agent = agents.make("smolvla_force", preset="tiny", chunk_size=6, **settings)
    agent.save(tmp_path / "ckpt")
    loaded = agents.load(tmp_path / "ckpt")
    for key in ("n_action_steps", "temporal_ensemble_coeff"):
        assert getattr(loaded.config, key) == getattr(agent.config, key)
    calls = count_model_calls(loaded)
    for a in (agent, loaded):
        a.reset(seed=4)
    np.testing.assert_array_equal(run(agent, 7), run(loaded, 7))
    assert len(calls) == (7 if "temporal_ensemble_coeff" in settings else 3)


def test_old_checkpoint_without_the_new_fields_loads_as_before(tmp_path):
    # the architecture every fdvla checkpoint had before fdm_dim / force_hidden presets
    old = agents.make("fdvla", preset="tiny", fdm_dim=64, fdm_heads=4, force_hidden=256)
    old.save(tmp_path / "ckpt")
    path = tmp_path / "ckpt" / "config.json"
    payload = json.loads(path.read_text())
    for key in ("temporal_ensemble_coeff", "fdm_dim", "force_hidden", "n_action_steps"):
        del payload["config"][key]
    path.write_text(json.dumps(payload))
    loaded = agents.load(tmp_path / "ckpt")
    assert loaded.config.fdm_dim == 64 and loaded.config.force_hidden == 256
    assert loaded.config.temporal_ensemble_coeff is None
    assert loaded.config.n_action_steps == loaded.config.chunk_size  # the whole chunk, as before
    calls = count_model_calls(loaded)
    loaded.reset(seed=0)
    run(loaded, loaded.config.chunk_size + 1)
    assert calls == [0, loaded.config.chunk_size]


@pytest.mark.parametrize("preset, every", [("cpu", 1), ("paper", 5)])
def test_training_presets_record_replanning(preset, every):
    for name in AGENT_VARIANTS:
        kw = agent_kwargs(name, PRESETS[preset])
        assert kw["n_action_steps"] == every, name  # paper: 0.25 s at 20 Hz
    assert "n_action_steps" not in agent_kwargs("dp3", PRESETS[preset])


def test_cpu_preset_agent_replans_every_step_and_dp3_keeps_8():
    kw = agent_kwargs("fdvla", PRESETS["cpu"])
    agent = agents.make("fdvla", **kw)
    # chunks of 2, not the TrainPreset's 16 (the lever table's best mean over the cells)
    assert agent.config.n_action_steps == 1 and agent.config.chunk_size == 2
    calls = count_model_calls(agent)
    agent.reset(seed=0)
    run(agent, 11)
    assert calls == list(range(11))
    dp3 = agents.make("dp3", **agent_kwargs("dp3", PRESETS["cpu"]))
    assert dp3.config.n_action_steps == 8


def test_episode_noise_keeps_one_latent_per_episode():
    obs = make_obs(3)
    fresh = agents.make("smolvla", preset="tiny", chunk_size=8, image_size=32)
    fresh.reset(seed=1)
    assert not np.array_equal(fresh.predict_chunk(obs), fresh.predict_chunk(obs))
    agent = agents.make("smolvla", preset="tiny", chunk_size=8, image_size=32,
                        sample_noise="episode")  # fmt: skip
    agent.reset(seed=1)
    first = agent.predict_chunk(obs)
    np.testing.assert_array_equal(first, agent.predict_chunk(obs))  # the same latent
    assert not np.array_equal(first, agent.predict_chunk(make_obs(4)))  # still reads the obs
    agent.reset(seed=2)
    assert not np.array_equal(first, agent.predict_chunk(obs))  # a new episode, a new latent
    agent.reset(seed=1)
    np.testing.assert_array_equal(first, agent.predict_chunk(obs))  # same seed, same result
    with pytest.raises(ValueError, match="sample_noise must be one of"):
        make_config("smolvla", preset="tiny", sample_noise="shared")


def test_acting_does_not_switch_the_training_mode():
    agent = agents.make("smolvla", preset="tiny", chunk_size=8, image_size=32)
    assert not agent.core.training  # built for acting: an act toggles nothing
    obs = make_obs(5)
    agent.reset(seed=3)
    acting = agent.predict_chunk(obs)
    assert not agent.core.training
    agent.module().train()  # an act in the middle of training (e.g. a callback) ...
    agent.reset(seed=3)
    np.testing.assert_array_equal(acting, agent.predict_chunk(obs))  # ... acts the same
    assert agent.core.training  # ... and leaves training on
    assert all(m.training for m in agent.core.modules())
