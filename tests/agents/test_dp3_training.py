"""DP3 through the shared trainer: point clouds from the dataset, EMA updates, exact resume."""

import os
import shutil

import pytest
import torch
from safetensors.torch import load_file

from fdvla_gym import agents
from fdvla_gym.data import collect
from fdvla_gym.train import train_agent


@pytest.fixture(scope="module")
def pointcloud_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("dp3data") / "press_button"
    collect("PressButton", 1, out, image_size=32, obs_mode="pointcloud", progress=False)
    return out


def test_train_updates_ema_and_resumes_exactly(pointcloud_dataset, tmp_path):
    run = tmp_path / "run"
    train_agent(
        "dp3",
        pointcloud_dataset,
        preset="smoke",
        steps=4,
        out_dir=run,
        progress=False,
        save_every=2,
    )
    root = run / "checkpoints"
    straight = load_file(str(root / "000004" / "agent" / "model.safetensors"))
    start = load_file(str(root / "000002" / "agent" / "model.safetensors"))
    # the EMA moved with training and is not a copy of the raw weights
    ema_keys = [k for k in straight if k.startswith("ema.") and straight[k].is_floating_point()]
    assert any(not torch.equal(straight[k], start[k]) for k in ema_keys)
    # interrupt after step 2, resume, and land on the same weights bit for bit
    shutil.rmtree(root / "000004")
    os.remove(root / "last")
    os.symlink("000002", root / "last")
    train_agent(
        "dp3",
        pointcloud_dataset,
        preset="smoke",
        steps=4,
        out_dir=run,
        progress=False,
        save_every=2,
        resume=True,
    )
    resumed = load_file(str(root / "000004" / "agent" / "model.safetensors"))
    assert straight.keys() == resumed.keys()
    assert all(torch.equal(straight[k], resumed[k]) for k in straight)
    agent = agents.load(root / "000004" / "agent")
    assert agent.name == "dp3"


def test_cpu_training_preset_uses_the_small_dp3_network(pointcloud_dataset, tmp_path):
    # DESIGN: the cpu-scale DP3 is the "small" U-Net (128/256/384), not the unit-test size
    result = train_agent("dp3", pointcloud_dataset, preset="cpu", steps=1, out_dir=tmp_path,
                         progress=False, batch_size=2)  # fmt: skip
    config = result["agent"].config
    assert config.preset == "cpu" and tuple(config.down_dims) == (128, 256, 384)
    assert config.num_points == 512
