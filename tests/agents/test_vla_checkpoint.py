"""Checkpoints: save -> load gives identical actions; corrupt, truncated and pickle files are refused."""

import json
import pickle

import numpy as np
import pytest
import torch

from fdvla_gym import agents
from fdvla_gym.agents.base import CheckpointError

STATS = {
    "observation.state": {
        "mean": [0.5] * 26,
        "std": [2.0] * 26,
        "min": [-3.0] * 26,
        "max": [3.0] * 26,
    },
    "action": {"mean": [0.05] * 7, "std": [0.3] * 7, "min": [-1.0] * 7, "max": [1.0] * 7},
    "observation.force": {"mean": [0.0] * 6, "std": [4.0] * 6, "min": [-9.0] * 6, "max": [9.0] * 6},
}


def make_obs(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "images": {c: rng.integers(0, 256, (40, 40, 3), dtype=np.uint8) for c in ("main", "wrist")},
        "state": rng.standard_normal(26).astype(np.float32),
        "force": rng.standard_normal((24, 6)).astype(np.float32),
        "instruction": "press the emergency button",
    }


@pytest.mark.parametrize("name", ["fdvla", "smolvla_force", "pi0"])
def test_save_load_identical_actions(tmp_path, name):
    torch.manual_seed(1)
    agent = agents.make(name, preset="tiny", stats=STATS, chunk_size=8, n_action_steps=4)
    # perturb a trainable layer so that the test would notice weights not being restored
    with torch.no_grad():
        for p in agent.trainable_parameters():
            p.add_(0.01 * torch.randn_like(p))
    agent.save(tmp_path / "ckpt")
    assert {"config.json", "model.safetensors", "stats.json"} <= {
        p.name for p in (tmp_path / "ckpt").iterdir()
    }
    cfg = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert cfg["agent"] == name and cfg["config"]["chunk_size"] == 8
    loaded = agents.load(tmp_path / "ckpt")
    assert type(loaded) is type(agent) and loaded.name == name and loaded.requires == agent.requires
    for a in (agent, loaded):
        a.reset(seed=11)
    seq1 = [agent.act(make_obs(i)) for i in range(6)]
    seq2 = [loaded.act(make_obs(i)) for i in range(6)]
    np.testing.assert_array_equal(np.stack(seq1), np.stack(seq2))
    sd1, sd2 = agent.core.state_dict(), loaded.core.state_dict()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    torch.testing.assert_close(
        loaded.normalizer.normalize("action", torch.ones(7)),
        agent.normalizer.normalize("action", torch.ones(7)),
    )


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt") / "fdvla"
    agents.make("fdvla", preset="tiny").save(d)
    return d


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_truncated_weights_refused(saved, tmp_path):
    d = _copy(saved, tmp_path / "t")
    w = d / "model.safetensors"
    data = w.read_bytes()
    w.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        agents.load(d)


def test_corrupted_weights_refused(saved, tmp_path):
    d = _copy(saved, tmp_path / "c")
    w = d / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[0:8] = (10**12).to_bytes(8, "little")  # absurd header length
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="model.safetensors"):
        agents.load(d)


def test_garbage_header_refused(saved, tmp_path):
    d = _copy(saved, tmp_path / "g")
    w = d / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[8:40] = b"x" * 32
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        agents.load(d)


def test_pickle_refused(saved, tmp_path):
    # a pickle file in place of the weights
    d = _copy(saved, tmp_path / "p")
    (d / "model.safetensors").write_bytes(pickle.dumps({"w": np.zeros(3)}))
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        agents.load(d)
    # a bare pickle file, and a directory holding only a .pt/.pkl
    f = tmp_path / "model.pkl"
    f.write_bytes(pickle.dumps({"w": 1}))
    with pytest.raises(CheckpointError, match="pickle"):
        agents.load(f)
    only = tmp_path / "only_pickle"
    only.mkdir()
    (only / "model.pt").write_bytes(pickle.dumps({"w": 1}))
    with pytest.raises(CheckpointError, match="pickle"):
        agents.load(only)


def test_weights_of_another_architecture_refused(saved, tmp_path):
    d = _copy(saved, tmp_path / "a")
    cfg = json.loads((d / "config.json").read_text())
    cfg["config"]["expert_width"] = 32
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="does not match"):
        agents.load(d)


@pytest.mark.parametrize("family", ["smolvla", "pi0"])
def test_pretrained_path_roundtrip(tmp_path, family):
    """save_pretrained of a tiny transformers VLM -> VLAConfig(pretrained_path=...) loads those weights."""
    from fdvla_gym.agents.vla import make_config
    from fdvla_gym.agents.vla.backbone import hf_config

    cfg = make_config("smolvla" if family == "smolvla" else "pi0", preset="tiny")
    if family == "smolvla":
        from transformers import SmolVLMForConditionalGeneration as Cls
    else:
        from transformers import PaliGemmaForConditionalGeneration as Cls
    torch.manual_seed(5)
    hf = Cls(hf_config(cfg, n_text_layers=cfg.vlm_total_layers))
    hf.save_pretrained(tmp_path / "vlm")
    name = "smolvla" if family == "smolvla" else "pi0"
    agent = agents.make(name, pretrained_path=str(tmp_path / "vlm"))
    c = agent.config
    assert c.vlm_hidden == cfg.vlm_hidden and c.vlm_total_layers == cfg.vlm_total_layers
    assert len(agent.core.backbone.layers) == c.vlm_layers
    base = hf.model
    src = dict(base.named_parameters())
    mine = dict(agent.core.backbone.vlm.named_parameters())
    # every kept parameter equals the saved one (layers beyond vlm_layers were dropped)
    assert mine and all(torch.equal(v, src[k]) for k, v in mine.items())
    assert len(src) > len(mine) or c.vlm_layers == c.vlm_total_layers
    a = agent.act({**make_obs(), "images": {k: v for k, v in make_obs()["images"].items()}})
    assert a.shape == (7,)


def test_load_takes_acting_settings_over_the_checkpoint_and_refuses_others(tmp_path):
    from fdvla_gym.agent_env import build_agent

    torch.manual_seed(2)
    agent = agents.make("smolvla", preset="tiny", stats=STATS, chunk_size=8, n_action_steps=4)
    agent.save(tmp_path / "ckpt")
    loaded = agents.load(tmp_path / "ckpt", acting={"n_action_steps": 1, "sample_noise_scale": 0})
    assert loaded.config.n_action_steps == 1 and loaded.config.sample_noise_scale == 0
    assert agents.load(tmp_path / "ckpt").config.n_action_steps == 4  # the file is unchanged
    sd1, sd2 = agent.core.state_dict(), loaded.core.state_dict()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    # replanning every step queries the policy on every step: another action sequence
    for a in (agent, loaded):
        a.reset(seed=3)
    seq1 = np.stack([agent.act(make_obs(i)) for i in range(6)])
    seq2 = np.stack([loaded.act(make_obs(i)) for i in range(6)])
    assert not np.array_equal(seq1, seq2)
    assert build_agent(str(tmp_path / "ckpt"), None, num_steps=3).config.num_steps == 3
    with pytest.raises(ValueError, match=r"only acting settings .* not \['chunk_size'\]"):
        agents.load(tmp_path / "ckpt", acting={"chunk_size": 2})
