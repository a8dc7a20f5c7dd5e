"""Generic training loop: runs, logs, checkpoints atomically, resumes exactly, is seeded."""

import csv
import json

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from fdvla_gym import agents
from fdvla_gym.train import (
    PRESETS,
    CosineWithWarmup,
    TrainPreset,
    agent_kwargs,
    latest_checkpoint,
    scaled_schedule,
    train,
)


class SyntheticDemos(Dataset):
    """Random samples in the DemoDataset format (images (3, H, W) in [0, 1], chunked actions)."""

    def __init__(self, n=12, chunk=6, size=32, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.main = torch.rand(n, 3, size, size, generator=g)
        self.wrist = torch.rand(n, 3, size, size, generator=g)
        self.state = torch.randn(n, 26, generator=g)
        self.force = torch.randn(n, 24, 6, generator=g)
        self.action = torch.randn(n, chunk, 7, generator=g) * 0.3
        self.pad = torch.zeros(n, chunk, dtype=torch.bool)
        self.pad[::3, -2:] = True
        self.tasks = ["insert the plug into the socket", "press the emergency button"]

    def __len__(self):
        return len(self.state)

    def __getitem__(self, i):
        return {
            "observation.images.main": self.main[i],
            "observation.images.wrist": self.wrist[i],
            "observation.state": self.state[i],
            "observation.force": self.force[i],
            "action": self.action[i],
            "action_is_pad": self.pad[i],
            "task": self.tasks[i % 2],
        }

    @property
    def stats(self):
        return {
            "observation.state": {
                "mean": self.state.mean(0).tolist(),
                "std": self.state.std(0).tolist(),
            },
            "action": {
                "mean": self.action.mean((0, 1)).tolist(),
                "std": self.action.std((0, 1)).tolist(),
            },
            "observation.force": {
                "mean": self.force.mean((0, 1)).tolist(),
                "std": self.force.std((0, 1)).tolist(),
            },
        }


def make_agent(seed=0, freeze_vlm=True):
    torch.manual_seed(seed)
    agent = agents.make("fdvla", preset="tiny", chunk_size=6, freeze_vlm=freeze_vlm)
    agent.set_stats(SyntheticDemos().stats)
    return agent


def weights(agent):
    return {k: v.clone() for k, v in agent.core.state_dict().items()}


KW = dict(batch_size=4, lr=1e-3, warmup_steps=1, decay_steps=4, progress=False)


def test_train_logs_checkpoints_and_updates_weights(tmp_path):
    agent = make_agent()
    before = weights(agent)
    res = train(agent, SyntheticDemos(), steps=4, out_dir=tmp_path, seed=0, save_every=2, **KW)
    after = weights(agent)
    assert any(not torch.equal(before[k], after[k]) for k in before if "expert" in k)
    assert all(
        torch.equal(before[k], after[k]) for k in before if k.startswith("backbone.")
    )  # frozen
    rows = list(csv.DictReader((tmp_path / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    # a randomly initialised VLM that is not frozen is trained too
    learner = make_agent(freeze_vlm=False)
    start = weights(learner)
    train(
        learner,
        SyntheticDemos(),
        steps=2,
        out_dir=tmp_path / "unfrozen",
        seed=0,
        save_every=2,
        **KW,
    )
    assert any(
        not torch.equal(start[k], v)
        for k, v in weights(learner).items()
        if k.startswith("backbone.")
    )
    assert {"loss", "loss_flow", "loss_dist", "target_var", "lr", "samples_per_s"} <= set(rows[0])
    ck = tmp_path / "checkpoints"
    assert sorted(p.name for p in ck.iterdir()) == ["000002", "000004", "last"]
    assert latest_checkpoint(tmp_path).name == "000004"
    assert res["checkpoint"] == latest_checkpoint(tmp_path) / "agent"
    state = ck / "000004" / "training_state"
    assert {
        "optimizer.safetensors",
        "optimizer.json",
        "scheduler.json",
        "rng.safetensors",
        "rng.json",
        "train.json",
    } <= {p.name for p in state.iterdir()}
    assert not any(p.suffix in {".pt", ".pkl", ".bin"} for p in ck.rglob("*"))
    assert json.loads((state / "train.json").read_text())["step"] == 4
    loaded = agents.load(res["checkpoint"])
    obs = {
        "images": {c: np.zeros((32, 32, 3), np.uint8) for c in ("main", "wrist")},
        "state": np.zeros(26, np.float32),
        "instruction": "press the emergency button",
    }
    agent.reset(seed=0)
    loaded.reset(seed=0)
    np.testing.assert_array_equal(agent.act(obs), loaded.act(obs))


def test_resume_is_exact(tmp_path):
    straight = make_agent()
    r1 = train(
        straight, SyntheticDemos(), steps=4, out_dir=tmp_path / "a", seed=3, save_every=4, **KW
    )
    split = make_agent()
    first = train(
        split, SyntheticDemos(), steps=2, out_dir=tmp_path / "b", seed=3, save_every=2, **KW
    )
    # a fresh process would rebuild the agent from scratch: do the same here
    resumed = make_agent(seed=123)
    r2 = train(
        resumed,
        SyntheticDemos(),
        steps=4,
        out_dir=tmp_path / "b",
        seed=3,
        resume=True,
        save_every=2,
        **KW,
    )
    w1, w2 = weights(straight), weights(resumed)
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    assert r1["last_losses"] == r2["last_losses"]
    rows_a = list(csv.DictReader((tmp_path / "a" / "train_log.csv").open()))
    rows_b = list(csv.DictReader((tmp_path / "b" / "train_log.csv").open()))
    assert [r["loss"] for r in rows_a] == [r["loss"] for r in rows_b]
    assert [r["loss_dist"] for r in rows_a] == [r["loss_dist"] for r in rows_b]
    # training time carries over: the resumed run counts the first run's seconds up to its
    # last checkpoint (not the saving after it: no wall-clock tolerance on a loaded machine)
    assert 0 < r2["resumed_elapsed_s"] <= first["elapsed_s"]
    assert r2["elapsed_s"] > r2["resumed_elapsed_s"] > 0
    assert float(rows_b[-1]["elapsed_s"]) >= float(rows_b[0]["elapsed_s"])


def test_fixed_seed_identical_and_other_seed_differs(tmp_path):
    runs = []
    for i, seed in enumerate([5, 5, 6]):
        agent = make_agent()
        train(agent, SyntheticDemos(), steps=3, out_dir=tmp_path / str(i), seed=seed, **KW)
        rows = list(csv.DictReader((tmp_path / str(i) / "train_log.csv").open()))
        runs.append([r["loss"] for r in rows])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_resume_without_checkpoint_is_refused(tmp_path):
    from fdvla_gym.agents.base import CheckpointError

    with pytest.raises(CheckpointError, match="resume"):
        train(make_agent(), SyntheticDemos(), steps=2, out_dir=tmp_path, resume=True, **KW)


def test_schedule_and_presets():
    s = CosineWithWarmup(warmup_steps=10, decay_steps=110, peak_lr=1e-4, decay_lr=2.5e-6)
    assert s(0) == pytest.approx(1 / 11)
    assert s(9) == pytest.approx(10 / 11)
    assert s(10) == pytest.approx(1.0)
    assert s(110) == pytest.approx(0.025)
    assert s(500) == pytest.approx(0.025)
    assert scaled_schedule(3000, 1000, 30000) == (100, 3000)
    assert scaled_schedule(40000, 1000, 30000) == (1000, 30000)
    assert set(PRESETS) == {"smoke", "cpu", "paper"}
    for name, p in PRESETS.items():
        assert isinstance(p, TrainPreset) and p.name == name and p.steps > 0 and p.batch_size > 0
    assert PRESETS["paper"].chunk_size == 50 and PRESETS["paper"].image_size is None
    # each agent resolves its own size for the preset's name (one vocabulary)
    assert agent_kwargs("dp3", PRESETS["paper"]) == {"preset": "paper"}
    assert agent_kwargs("fdvla", PRESETS["smoke"])["preset"] == "smoke"


def test_train_agent_builds_dataset_and_agent_from_preset(tmp_path, monkeypatch):
    import fdvla_gym.data

    seen = {}
    episodes_asked = []

    class FakeDemoDataset(SyntheticDemos):
        def __init__(self, data_dir, chunk_size, n_obs_steps, **kwargs):
            seen.update(data_dir=data_dir, chunk_size=chunk_size, n_obs_steps=n_obs_steps)
            episodes_asked.append(kwargs.get("episodes"))
            assert not kwargs.get("include_point_cloud", False)  # VLA agents use no point cloud
            super().__init__(n=8, chunk=chunk_size)

    monkeypatch.setattr(fdvla_gym.data, "DemoDataset", FakeDemoDataset)
    from fdvla_gym.train import train_agent

    res = train_agent("smolvla_force", tmp_path / "demos", preset="smoke", steps=2, out_dir=tmp_path / "run",
                      seed=0, progress=False)  # fmt: skip
    assert seen == {
        "data_dir": tmp_path / "demos",
        "chunk_size": PRESETS["smoke"].chunk_size,
        "n_obs_steps": 1,
    }
    agent = res["agent"]
    assert agent.config.image_size == PRESETS["smoke"].image_size and agent.config.preset == "smoke"
    # stats came from the dataset
    mean = torch.tensor(FakeDemoDataset(None, 10, 1).stats["observation.state"]["mean"])
    torch.testing.assert_close(
        agent.normalizer.unnormalize("observation.state", torch.zeros(26)), mean
    )
    assert (
        res["step"] == 2
        and (tmp_path / "run" / "checkpoints" / "last" / "agent" / "model.safetensors").exists()
    )
    # an episode subset reaches the dataset; the default is every episode
    train_agent("smolvla_force", tmp_path / "demos", preset="smoke", steps=1, out_dir=tmp_path / "sub",
                seed=0, progress=False, episodes=[0, 2])  # fmt: skip
    assert episodes_asked[0] is None and episodes_asked[-1] == [0, 2]


def test_a_training_run_directory_loads_as_its_latest_checkpoint(tmp_path):
    """``fdvla-gym eval --agent <train --out>``: the run's ``checkpoints/last/agent``."""
    from fdvla_gym.agent_env import build_agent, checkpoint_dir
    from fdvla_gym.deploy.policy import agent_factory

    agent = make_agent()
    train(agent, SyntheticDemos(), steps=4, out_dir=tmp_path, seed=0, save_every=2, **KW)
    last = checkpoint_dir(tmp_path)
    assert last == (tmp_path / "checkpoints" / "000004" / "agent").resolve()
    assert checkpoint_dir(last) == last  # a checkpoint is itself
    loaded = build_agent(str(tmp_path))
    assert all(torch.equal(v, weights(agent)[k]) for k, v in weights(loaded).items())
    served = weights(agent_factory(str(tmp_path))())
    assert all(torch.equal(v, weights(agent)[k]) for k, v in served.items())


def test_two_processes_read_the_global_batch_of_one_with_the_same_sample_seeds():
    from itertools import islice

    from fdvla_gym.spec import SAMPLE_SEED_KEY
    from fdvla_gym.train.data_order import PositionedDataset, StreamSampler, sample_seed

    one = list(islice(iter(StreamSampler(7, 3, 8, 4, positions=True)), 12))
    ranks = [list(islice(iter(StreamSampler(7, 3, 8, 2, r, 2, positions=True)), 6)) for r in (0, 1)]
    # step by step, rank 0's half then rank 1's half is the one-process batch
    split = [x for s in range(3) for r in ranks for x in r[2 * s : 2 * s + 2]]
    assert split == one and [p for _, p in one] == list(range(8, 20))
    sample = PositionedDataset(SyntheticDemos(n=7), seed=3)[one[5]]
    assert sample[SAMPLE_SEED_KEY] == sample_seed(3, one[5][1]) != sample_seed(3, one[6][1])


@pytest.mark.slow  # inductor compiles for a minute or more on 2 busy cores
def test_compile_gives_the_eager_losses_up_to_rounding(tmp_path):
    logs = []
    for i, compile_ in enumerate([False, True]):
        agent = make_agent(freeze_vlm=False)  # fdvla: the distillation losses are compiled too
        train(agent, SyntheticDemos(), steps=3, out_dir=tmp_path / str(i), seed=5,
              compile=compile_, **KW)  # fmt: skip
        rows = list(csv.DictReader((tmp_path / str(i) / "train_log.csv").open()))
        logs.append([float(r["loss"]) for r in rows])
    np.testing.assert_allclose(logs[1], logs[0], rtol=1e-4)


def test_an_agent_without_compile_support_is_refused_before_the_run_starts(tmp_path):
    from fdvla_gym.agents.dp3 import DP3Agent

    agent = agents.make("dp3", preset="smoke")
    assert isinstance(agent, DP3Agent)
    with pytest.raises(ValueError, match="DP3Agent does not support compile=True"):
        train(agent, SyntheticDemos(), steps=1, out_dir=tmp_path / "run", compile=True, **KW)
    assert not (tmp_path / "run").exists()


def test_keyframes_are_the_frames_where_the_action_jumps_within_an_episode():
    from fdvla_gym.train.data_order import keyframes, oversampled_indices

    z = [-0.03, -0.03, -0.03, 0.67, 0.67, 0.67, -0.4, -0.4, -0.4]  # press, lift | next episode
    actions = np.zeros((9, 7))
    actions[:, 2] = z
    episodes = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1])
    key = keyframes(actions, episodes, threshold=0.3, span=2)
    # the lift and the frame after it; not the next episode's first frame (no frame before it)
    np.testing.assert_array_equal(np.flatnonzero(key), [3, 4])
    np.testing.assert_array_equal(np.flatnonzero(keyframes(actions, episodes, span=1)), [3])
    one_episode = np.zeros(9, dtype=int)  # the same jump inside an episode is a keyframe
    np.testing.assert_array_equal(np.flatnonzero(keyframes(actions, one_episode)), [3, 4, 6, 7])
    epoch = oversampled_indices(key, 3)
    assert np.bincount(epoch).tolist() == [1, 1, 1, 3, 3, 1, 1, 1, 1]
    with pytest.raises(ValueError, match="keyframe_repeat must be an integer >= 1"):
        oversampled_indices(key, 0)


def test_an_oversampled_stream_reads_each_keyframe_repeat_times_per_epoch_and_resumes():
    from itertools import islice

    from fdvla_gym.train.data_order import StreamSampler, oversampled_indices

    indices = oversampled_indices(np.array([False, True, False, False, True]), 4)  # 11 per epoch
    stream = list(islice(iter(StreamSampler(5, 2, 0, 3, indices=indices)), 33))
    for epoch in range(3):
        assert np.bincount(stream[11 * epoch : 11 * (epoch + 1)]).tolist() == [1, 4, 1, 1, 4]
    resumed = list(islice(iter(StreamSampler(5, 2, 9, 3, indices=indices)), 24))
    assert resumed == stream[9:]


def test_keyframe_repeat_reaches_the_trainers_sampler(monkeypatch, tmp_path):
    import fdvla_gym.train.loop as loop

    class EpisodeDemos(SyntheticDemos):
        def frame_actions(self):
            first = np.zeros((len(self), 7), dtype=np.float32)
            first[5:, 2] = 0.7  # one jump (a lift): frames 5 and 6 are keyframes
            return first, np.zeros(len(first), dtype=int)

    seen = []
    real = loop.StreamSampler
    monkeypatch.setattr(
        loop, "StreamSampler", lambda *a, **k: seen.append(k["indices"]) or real(*a, **k)
    )
    torch.manual_seed(0)
    agent = agents.make("smolvla", preset="tiny", chunk_size=6, image_size=32, keyframe_repeat=3)
    agent.set_stats(EpisodeDemos().stats)
    train(agent, EpisodeDemos(), steps=1, batch_size=4, out_dir=tmp_path / "r", progress=False)
    counts = np.bincount(seen[-1], minlength=12)
    assert counts[5] == counts[6] == 3 and (np.delete(counts, [5, 6]) == 1).all()
    plain = SyntheticDemos()  # a dataset without episodes cannot say which frames are keyframes
    with pytest.raises(ValueError, match="keyframe_repeat=3 needs a dataset of demo episodes"):
        train(agent, plain, steps=1, batch_size=4, out_dir=tmp_path / "p", progress=False)
    with pytest.raises(ValueError, match="keyframe_repeat must be an integer >= 1"):
        agents.make("smolvla", preset="tiny", keyframe_repeat=0)
