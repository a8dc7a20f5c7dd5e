"""Tests of the DP3-style agent: point-cloud utilities, scheduler, training, act, checkpoints."""

from __future__ import annotations

import inspect
import json

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler

import fdvla_gym.agents as agents
from fdvla_gym.agents.base import CheckpointError, MissingObservationKeyError
from fdvla_gym.agents.dp3 import (
    DP3Agent,
    DP3Config,
    crop_points,
    farthest_point_sample,
    farthest_point_sample_batch,
)
from fdvla_gym.spec import ACTION_DIM, STATE_DIM

N_POINTS = 64  # small clouds keep the tests fast; the tiny preset's 256 is tested by shape


def tiny_agent(**overrides) -> DP3Agent:
    return agents.make("dp3", preset="tiny", **{"num_points": N_POINTS, **overrides})


def make_stats(action_range: float = 1.0) -> dict:
    rng = np.random.default_rng(0)
    smin = rng.uniform(-2, -1, STATE_DIM)
    smax = rng.uniform(1, 3, STATE_DIM)
    smax[3] = smin[3]  # a constant state dimension (zero range) must be handled
    return {
        "observation.state": {
            "min": smin.tolist(),
            "max": smax.tolist(),
            "mean": np.zeros(STATE_DIM).tolist(),
            "std": np.ones(STATE_DIM).tolist(),
        },
        "action": {
            "min": [-action_range] * ACTION_DIM,
            "max": [action_range] * ACTION_DIM,
            "mean": [0.0] * ACTION_DIM,
            "std": [1.0] * ACTION_DIM,
        },
    }


def make_batch(b: int = 4, n: int = N_POINTS, seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.point_cloud": torch.rand(b, 2, n, 3, generator=g),
        "observation.state": torch.rand(b, 2, STATE_DIM, generator=g) * 2 - 1,
        "action": torch.rand(b, 16, ACTION_DIM, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(b, 16, dtype=torch.bool),
        "task": ["insert the plug"] * b,
    }


def make_obs(rng: np.random.Generator, n: int = 300) -> dict:
    return {
        "point_cloud": rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32),
        "state": rng.uniform(-1, 1, STATE_DIM).astype(np.float32),
        "instruction": "press the button",
    }


def train_steps(agent: DP3Agent, batch: dict, steps: int, lr: float = 1e-3) -> None:
    opt = torch.optim.AdamW(
        agent.trainable_parameters(), lr=lr, weight_decay=agent.config.weight_decay
    )
    for _ in range(steps):
        opt.zero_grad()
        agent.compute_loss(batch)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(agent.trainable_parameters(), agent.config.grad_clip)
        opt.step()
        agent.after_optimizer_step()


# ----------------------------------------------------------------------------- point clouds


def test_crop_points_keeps_exactly_the_in_bounds_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-2, 2, (2000, 3)).astype(np.float32)
    pts[0] = [1.0, 0.5, 0.0]  # on the boundary: kept (inclusive)
    pts[1] = [1.0001, 0.0, 0.5]  # just outside in x
    bounds = ((-1.0, -1.0, 0.0), (1.0, 1.0, 1.5))
    out = crop_points(pts, bounds)
    inside = np.all((pts >= [-1, -1, 0]) & (pts <= [1, 1, 1.5]), axis=1)
    assert 0 < len(out) < len(pts)
    np.testing.assert_array_equal(out, pts[inside])  # same points, same order
    assert np.any(np.all(out == pts[0], axis=1))
    assert not np.any(np.all(out == pts[1], axis=1))
    out_t = crop_points(torch.from_numpy(pts), bounds)
    np.testing.assert_array_equal(out_t.numpy(), out)


def test_fps_selects_the_cube_corners_among_interior_points():
    rng = np.random.default_rng(0)
    corners = np.array(
        [[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float32
    )
    interior = rng.uniform(0.1, 0.9, (600, 3)).astype(np.float32)
    pts = np.concatenate([interior, corners])
    perm = rng.permutation(len(pts))
    pts = pts[perm]
    corner_idx = [int(np.where(perm == 600 + k)[0][0]) for k in range(8)]
    for start in (corner_idx[0], corner_idx[5]):
        out = farthest_point_sample(pts, 8, start_index=start)
        assert out.shape == (8, 3) and out.dtype == np.float32
        np.testing.assert_array_equal(out[0], pts[start])
        assert {tuple(p) for p in out} == {tuple(c) for c in corners}
    # more samples than corners: the corners come first, then interior points
    out = farthest_point_sample(pts, 20, start_index=corner_idx[2])
    assert {tuple(p) for p in out[:8]} == {tuple(c) for c in corners}
    assert len({tuple(p) for p in out}) == 20
    assert np.all((out[8:] > 0.05) & (out[8:] < 0.95))


def test_fps_is_greedy_and_deterministic_on_a_line():
    line = np.zeros((101, 3), dtype=np.float32)
    line[:, 0] = np.linspace(0, 1, 101)
    out = farthest_point_sample(line, 5, start_index=0)
    np.testing.assert_allclose(out[:, 0], [0.0, 1.0, 0.5, 0.25, 0.75], atol=1e-6)
    np.testing.assert_array_equal(out, farthest_point_sample(line, 5, start_index=0))
    out = farthest_point_sample(line, 2, start_index=30)
    np.testing.assert_allclose(out[:, 0], [0.3, 1.0], atol=1e-6)


def test_fps_shapes_padding_and_mask():
    rng = np.random.default_rng(1)
    few = rng.normal(size=(5, 3)).astype(np.float32)
    out = farthest_point_sample(few, 12)
    assert out.shape == (12, 3)
    assert {tuple(p) for p in out} == {tuple(p) for p in few}  # every point once ...
    np.testing.assert_array_equal(out[5:10], out[:5])  # ... then cycled
    out_t = farthest_point_sample(torch.from_numpy(few), 12)
    assert isinstance(out_t, torch.Tensor)
    np.testing.assert_array_equal(out_t.numpy(), out)

    batch = torch.from_numpy(rng.normal(size=(3, 200, 3)).astype(np.float32))
    mask = torch.ones(3, 200, dtype=torch.bool)
    mask[:, 100:] = False  # the far half may not be chosen
    mask[2, 3:] = False  # the third cloud has only 3 valid points
    batch[:, 100:] *= 100.0
    out = farthest_point_sample_batch(batch, 16, mask=mask)
    assert out.shape == (3, 16, 3)
    assert float(out.abs().max()) < 50.0
    for b in range(2):  # each sampled point is one of the valid ones, no duplicates
        assert len({tuple(p) for p in out[b].tolist()}) == 16
    assert {tuple(p) for p in out[2].tolist()} == {tuple(p) for p in batch[2, :3].tolist()}
    with pytest.raises(ValueError, match="empty"):
        farthest_point_sample(np.zeros((0, 3), np.float32), 4)


def test_agent_crops_then_downsamples_the_cloud():
    bounds = ((-0.2, -0.2, 0.0), (0.2, 0.2, 0.3))
    agent = tiny_agent(crop_bounds=bounds)
    rng = np.random.default_rng(2)
    cloud = rng.uniform(-1, 1, (2, 1000, 3)).astype(np.float32)  # mostly outside the box
    inside = np.all((cloud >= bounds[0]) & (cloud <= bounds[1]), axis=-1)
    assert 0 < inside.sum(1).min() < N_POINTS  # fewer in-box points than samples: padding
    out = agent.prepare_points(torch.from_numpy(cloud))
    assert out.shape == (2, N_POINTS, 3)
    for b in range(2):
        kept = {tuple(p) for p in out[b].tolist()}
        assert kept == {tuple(p) for p in cloud[b][inside[b]].tolist()}


def test_fps_cache_samples_each_distinct_training_cloud_once_with_the_same_result(monkeypatch):
    import fdvla_gym.agents.dp3.policy as policy

    agent = tiny_agent()
    agent.set_stats(make_stats())
    batch = make_batch(n=200)  # more points than num_points: FPS runs
    points = batch["observation.point_cloud"]
    points[1] = points[0]  # 8 clouds (4 samples x 2 steps), 6 distinct
    state = batch["observation.state"]
    sampled = []
    real_fps = policy.farthest_point_sample_batch
    monkeypatch.setattr(policy, "farthest_point_sample_batch",
                        lambda p, *a, **k: sampled.append(len(p)) or real_fps(p, *a, **k))  # fmt: skip
    first, _ = agent._encoder_inputs(points, state, training=True)
    again, _ = agent._encoder_inputs(points.clone(), state, training=True)  # next epoch
    assert sampled == [6]  # the repeat and the second call were served from the cache
    plain, _ = agent._encoder_inputs(points, state)  # act's path: no cache
    assert sampled == [6, 8]
    assert torch.equal(first, plain) and torch.equal(again, plain)

    # a full cache still returns every cloud's exact sample, and stores no more
    monkeypatch.setattr(policy, "FPS_CACHE_MAX_CLOUDS", 2)
    full = tiny_agent()
    full.set_stats(make_stats())
    capped, _ = full._encoder_inputs(points, state, training=True)
    assert len(full._fps_cache) == 2 and torch.equal(capped, plain)
    full.fps_cache = False
    off, _ = full._encoder_inputs(points, state, training=True)
    assert torch.equal(off, plain) and sampled[-1] == 8


# ----------------------------------------------------------------------------- scheduler


def test_scheduler_is_diffusers_ddim_with_dp3_settings(monkeypatch):
    agent = tiny_agent()
    sched = agent.noise_scheduler
    assert type(sched) is DDIMScheduler
    assert sched.config.num_train_timesteps == 100
    assert sched.config.beta_schedule == "squaredcos_cap_v2"
    assert sched.config.clip_sample is True
    assert sched.config.prediction_type == "sample"
    assert agent.config.num_inference_steps == 10
    # no hand-written noise schedule anywhere in the package
    import fdvla_gym.agents.dp3 as dp3_pkg
    from fdvla_gym.agents.dp3 import config, encoder, pointcloud, policy, unet

    for module in (dp3_pkg, config, encoder, pointcloud, policy, unet):
        src = inspect.getsource(module)
        for marker in (
            "alphas_cumprod",
            "alpha_bar",
            "cumprod",
            "math.cos",
            "torch.cos",
            "sqrt_alpha",
        ):
            assert marker not in src, f"{module.__name__} contains {marker!r}"

    # training noises with the scheduler's add_noise; sampling runs its step() 10 times per chunk
    calls = {"add_noise": 0, "step": 0}
    real_add, real_step = sched.add_noise, sched.step

    def add_noise(*a, **k):
        calls["add_noise"] += 1
        return real_add(*a, **k)

    def step(*a, **k):
        calls["step"] += 1
        return real_step(*a, **k)

    monkeypatch.setattr(sched, "add_noise", add_noise)
    monkeypatch.setattr(sched, "step", step)
    agent.compute_loss(make_batch())
    agent.reset(seed=0)
    agent.act(make_obs(np.random.default_rng(0)))
    assert calls == {"add_noise": 1, "step": 10}
    assert len(sched.timesteps) == 10


# ----------------------------------------------------------------------------- training


def test_overfit_one_batch_reduces_loss_by_90_percent():
    torch.manual_seed(0)
    agent = tiny_agent()
    agent.set_stats(make_stats())
    batch = make_batch()
    batch["action_is_pad"][0, 12:] = True

    def eval_loss() -> float:
        torch.manual_seed(123)  # same noise and timesteps every evaluation
        with torch.no_grad():
            return float(np.mean([agent.compute_loss(batch)["loss"].item() for _ in range(4)]))

    before = eval_loss()
    train_steps(agent, batch, steps=90)
    after = eval_loss()
    assert after < 0.1 * before, (before, after)
    # the (EMA) policy now reproduces the memorised chunks by DDIM sampling
    chunk = agent.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    err = (chunk - batch["action"]).abs()[~batch["action_is_pad"]]
    assert chunk.shape == (4, 16, ACTION_DIM)
    assert float(err.mean()) < 0.1, float(err.mean())


def test_loss_is_masked_by_action_is_pad(monkeypatch):
    agent = tiny_agent()  # no stats: identity normalisation, so the target is the raw action
    batch = make_batch()
    batch["action_is_pad"][:, 10:] = True
    out = agent.compute_loss(batch)
    assert set(out) >= {"loss"} and out["loss"].ndim == 0 and out["loss"].requires_grad
    # with a predictor that outputs zeros the masked loss is the mean square of the valid targets
    monkeypatch.setattr(agent.model, "forward", lambda traj, t, pts, st: torch.zeros_like(traj))
    changed = dict(batch, action=batch["action"].clone())
    changed["action"][:, 10:] = 50.0  # padded steps: must not count
    expected = (batch["action"][:, :10] ** 2).mean()
    torch.testing.assert_close(agent.compute_loss(changed)["loss"], expected)
    unmasked = dict(changed, action_is_pad=torch.zeros(4, 16, dtype=torch.bool))
    assert agent.compute_loss(unmasked)["loss"] > 100.0


def test_single_step_cloud_is_repeated_over_the_observation_steps():
    agent = tiny_agent()
    batch = make_batch()
    single = dict(batch, **{"observation.point_cloud": batch["observation.point_cloud"][:, 1]})
    repeated = batch["observation.point_cloud"][:, 1:].expand(-1, 2, -1, -1)
    with pytest.warns(UserWarning, match="repeating"):
        torch.manual_seed(3)
        a = agent.compute_loss(single)["loss"]
    torch.manual_seed(3)
    b = agent.compute_loss(dict(batch, **{"observation.point_cloud": repeated}))["loss"]
    torch.testing.assert_close(a, b)


def test_ema_follows_the_model_and_is_not_trained_directly():
    agent = tiny_agent()
    params = agent.trainable_parameters()
    ema_ids = {id(p) for p in agent.ema.parameters()}
    assert not ema_ids & {id(p) for p in params}
    assert agent.ema_decay(1) == 0.0 and 0.0 < agent.ema_decay(10) < agent.ema_decay(1000) <= 0.9999
    train_steps(agent, make_batch(), steps=5)
    model_w = agent.model.unet.final_conv[1].weight
    ema_w = agent.ema.module.unet.final_conv[1].weight
    assert int(agent.ema.n_averaged) == 5
    assert not torch.equal(model_w, ema_w)
    assert agent.inference_model is agent.ema.module
    assert agent.config.n_obs_steps == 2 and agent.config.chunk_size == 16
    assert agent.config.lr == 1e-4 and agent.config.weight_decay == 1e-6


def test_min_max_normalisation_round_trips_and_handles_zero_range():
    agent = tiny_agent()
    agent.set_stats(make_stats(action_range=2.0))
    stats = make_stats()["observation.state"]
    x = torch.tensor([stats["min"], stats["max"]], dtype=torch.float32)
    y = agent.normalizer.normalize("observation.state", x)
    assert torch.isfinite(y).all()
    expected = torch.tensor([-1.0, 1.0])[:, None].expand_as(y).clone()
    expected[:, 3] = 0.0  # the constant dimension maps to 0
    torch.testing.assert_close(y, expected)
    torch.testing.assert_close(agent.normalizer.unnormalize("observation.state", y), x)
    a = agent.normalizer.normalize("action", torch.full((ACTION_DIM,), 2.0))
    torch.testing.assert_close(a, torch.ones(ACTION_DIM))
    with pytest.raises(ValueError, match="action"):
        agent.set_stats({"observation.state": stats})


# ----------------------------------------------------------------------------- acting


def test_act_returns_clipped_actions_and_replans_every_8_steps(monkeypatch):
    agent = tiny_agent()
    agent.set_stats(make_stats(action_range=4.0))  # raw chunks exceed [-1, 1]: act must clip
    chunks: list[np.ndarray] = []
    histories: list[dict] = []
    real = agent.predict_action_chunk

    def spy(batch, generator=None):
        histories.append({k: v.clone() for k, v in batch.items()})
        out = real(batch, generator)
        chunks.append(out[0].numpy().copy())
        return out

    monkeypatch.setattr(agent, "predict_action_chunk", spy)
    rng = np.random.default_rng(0)
    agent.reset(seed=0)
    observations = [make_obs(rng) for _ in range(20)]
    actions = [agent.act(o) for o in observations]
    assert len(chunks) == 3  # steps 0, 8 and 16
    for a in actions:
        assert a.shape == (ACTION_DIM,) and a.dtype == np.float32
        assert np.all(a >= -1.0) and np.all(a <= 1.0)
    raw = np.concatenate([c[:8] for c in chunks])[:20]
    assert np.abs(raw).max() > 1.0  # clipping was exercised
    np.testing.assert_allclose(np.stack(actions), np.clip(raw, -1, 1), atol=1e-6)
    # history: the first observation is repeated at episode start, then the last two
    pc = histories[0]["observation.point_cloud"]
    assert pc.shape == (1, 2, 300, 3)
    torch.testing.assert_close(pc[0, 0], pc[0, 1])
    pc8 = histories[1]["observation.point_cloud"][0]
    torch.testing.assert_close(pc8[0], torch.from_numpy(observations[7]["point_cloud"]))
    torch.testing.assert_close(pc8[1], torch.from_numpy(observations[8]["point_cloud"]))
    # reset clears the queue and the history: the next act samples a new chunk
    agent.reset(seed=0)
    np.testing.assert_array_equal(agent.act(observations[0]), actions[0])
    assert len(chunks) == 4


def test_act_without_point_cloud_names_the_key():
    agent = tiny_agent()
    agent.reset(seed=0)
    obs = make_obs(np.random.default_rng(0))
    del obs["point_cloud"]
    with pytest.raises(MissingObservationKeyError, match="point_cloud"):
        agent.act(obs)
    assert agent.requires == frozenset({"point_cloud", "state"})
    assert isinstance(agent, agents.Agent)


# ----------------------------------------------------------------------------- checkpoints


def test_save_load_gives_identical_actions(tmp_path):
    torch.manual_seed(0)
    agent = tiny_agent(crop_bounds=((-0.4, -0.4, -0.4), (0.4, 0.4, 0.4)))
    agent.set_stats(make_stats(action_range=0.5))
    train_steps(agent, make_batch(), steps=3)
    agent.save(tmp_path / "ckpt")
    assert {p.name for p in (tmp_path / "ckpt").iterdir()} == {
        "config.json",
        "model.safetensors",
        "stats.json",
    }
    cfg = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert cfg["agent"] == "dp3" and cfg["config"]["preset"] == "smoke"  # "tiny": older name

    loaded = agents.load(tmp_path / "ckpt")
    assert isinstance(loaded, DP3Agent)
    assert loaded.config == agent.config
    for k, v in agent.state_tensors().items():
        assert torch.equal(v, loaded.state_tensors()[k]), k
    # the EMA and the raw weights are both saved, and they differ
    keys = agent.state_tensors()
    assert not torch.equal(
        keys["model.unet.final_conv.1.weight"], keys["ema.unet.final_conv.1.weight"]
    )
    rng = np.random.default_rng(3)
    observations = [make_obs(rng) for _ in range(10)]
    for a in (agent, loaded):
        a.reset(seed=11)
    for o in observations:
        np.testing.assert_array_equal(agent.act(o), loaded.act(o))


def test_corrupt_or_mismatched_checkpoints_raise_checkpoint_error(tmp_path):
    agent = tiny_agent()
    agent.save(tmp_path / "ok")
    weights = (tmp_path / "ok" / "model.safetensors").read_bytes()

    trunc = tmp_path / "trunc"
    agent.save(trunc)
    (trunc / "model.safetensors").write_bytes(weights[: len(weights) // 2])
    with pytest.raises(CheckpointError):
        agents.load(trunc)

    garbage = tmp_path / "garbage"
    agent.save(garbage)
    (garbage / "model.safetensors").write_bytes(b"\x80\x04not a safetensors file" * 10)
    with pytest.raises(CheckpointError):
        agents.load(garbage)

    other = tmp_path / "other"
    agent.save(other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["config"]["down_dims"] = [16, 32, 64]
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="do not match"):
        agents.load(other)

    # an agent without stats saves and loads too (stats.json holds null)
    assert agents.load(tmp_path / "ok").has_stats is False


# ----------------------------------------------------------------------------- config


def test_presets():
    tiny = DP3Config.from_preset("tiny")
    paper = DP3Config.from_preset("paper")
    cpu = DP3Config.from_preset("cpu")
    assert tiny.num_points == 256 and tiny.down_dims == (32, 64, 128)
    assert cpu.down_dims == (128, 256, 384)
    assert paper.num_points == 1024 and paper.down_dims == (512, 1024, 2048)
    for c in (tiny, cpu, paper):
        assert (c.n_obs_steps, c.horizon, c.n_action_steps) == (2, 16, 8)
        assert c.obs_feature_dim == 128 and c.global_cond_dim == 256
        assert c.kernel_size == 5 and c.n_groups == 8
    agent = agents.make("dp3", preset="tiny")
    assert agent.config.num_points == 256
    out = agent.prepare_points(torch.rand(2, 1024, 3))
    assert out.shape == (2, 256, 3)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"horizon": 0}, "horizon"),
        ({"n_action_steps": 20}, "n_action_steps"),
        ({"num_points": -1}, "num_points"),
        ({"down_dims": (30, 64, 128)}, "down_dims"),
        ({"horizon": 10}, "horizon"),
        ({"kernel_size": 4}, "kernel_size"),
        ({"beta_schedule": "cosine"}, "beta_schedule"),
        ({"prediction_type": "noise"}, "prediction_type"),
        ({"lr": 0.0}, "lr"),
        ({"num_inference_steps": 200}, "num_inference_steps"),
        ({"ema_max_decay": 1.5}, "ema_max_decay"),
        ({"crop_bounds": ((0, 0, 0), (1, -1, 1))}, "crop_bounds"),
        ({"not_a_field": 1}, "not_a_field"),
    ],
)
def test_config_validation_names_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        agents.make("dp3", preset="tiny", **overrides)


def test_unknown_preset_is_refused():
    with pytest.raises(ValueError, match="preset"):
        DP3Config.from_preset("huge")
