"""Issue 12: what was written before the contract still loads and resumes (older preset name
``tiny``, DP3's older ``stats.json`` layout)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_train import KW, SyntheticDemos, make_agent

from fdvla_gym import agents
from fdvla_gym.train import TrainingRunError, train


def _rewrite_config(ckpt, **changes):
    path = ckpt / "config.json"
    payload = json.loads(path.read_text())
    payload["config"].update(changes)
    path.write_text(json.dumps(payload))


def test_a_checkpoint_of_the_older_preset_name_loads_as_smoke(tmp_path):
    agent = agents.make("fdvla", preset="smoke")
    agent.save(tmp_path / "ckpt")
    _rewrite_config(tmp_path / "ckpt", preset="tiny")
    loaded = agents.load(tmp_path / "ckpt")
    assert loaded.config.preset == "smoke" and loaded.config == agent.config


def test_a_run_written_with_the_older_preset_name_resumes(tmp_path):
    out = tmp_path / "run"
    train(make_agent(), SyntheticDemos(), steps=2, out_dir=out, seed=0, save_every=2, **KW)
    _rewrite_config(out / "checkpoints" / "last" / "agent", preset="tiny")
    res = train(make_agent(), SyntheticDemos(), steps=3, out_dir=out, seed=0, resume=True, **KW)
    assert res["step"] == 3


def test_a_cpu_run_of_the_older_spelling_resumes_with_the_lr_it_trained_with(tmp_path):
    # before the one vocabulary a cpu-preset VLA run stored the size name "tiny" and the
    # config's lr, while the trainer used the preset's lr (train.json records it)
    out = tmp_path / "run"
    kw = {**KW, "lr": None}
    first = make_agent()
    first.config.lr = 3e-4
    train(first, SyntheticDemos(), steps=2, out_dir=out, seed=0, save_every=2, **kw)
    _rewrite_config(out / "checkpoints" / "last" / "agent", preset="tiny", lr=1e-4)
    resumed = make_agent()
    resumed.config.lr, resumed.config.preset = 3e-4, "cpu"
    res = train(resumed, SyntheticDemos(), steps=3, out_dir=out, seed=0, resume=True, **kw)
    assert res["step"] == 3
    # a difference that changes training still refuses the resume
    _rewrite_config(out / "checkpoints" / "last" / "agent", preset="tiny", chunk_size=7)
    with pytest.raises(TrainingRunError, match="chunk_size"):
        train(make_agent(), SyntheticDemos(), steps=4, out_dir=out, seed=0, resume=True, **kw)


def test_dp3_reads_the_older_stats_layout(tmp_path):
    rng = np.random.default_rng(0)
    lo = rng.uniform(-2, -1, 26)
    stats = {
        "observation.state": {"min": lo.tolist(), "max": (lo + 3).tolist(), "count": [5]},
        "action": {"min": [-2.0] * 7, "max": [2.0] * 7, "mean": [0.0] * 7, "std": [1.0] * 7},
        "observation.point_cloud": {"min": [-1.0, -1.0, 0.0], "max": [1.0, 1.0, 2.0]},
    }
    agent = agents.make("dp3", preset="smoke")
    agent.set_stats(stats)
    ckpt = agent.save(tmp_path / "ckpt")
    # the layout DP3 wrote before the one normaliser, in a checkpoint without a file manifest
    (ckpt / "stats.json").write_text(json.dumps({"stats": stats}, indent=2))
    payload = json.loads((ckpt / "config.json").read_text())
    del payload["files"]
    (ckpt / "config.json").write_text(json.dumps(payload))
    loaded = agents.load(ckpt)
    x = torch.as_tensor(rng.uniform(-3, 3, (4, 26)), dtype=torch.float32)
    assert loaded.has_stats
    for key, value in (("observation.state", x), ("action", x[:, :7])):
        torch.testing.assert_close(
            loaded.normalizer.normalize(key, value), agent.normalizer.normalize(key, value)
        )
    (ckpt / "stats.json").write_text(json.dumps({"stats": None}))
    assert agents.load(ckpt).has_stats is False
