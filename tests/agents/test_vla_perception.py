"""Perception levers of the VLA family: the convolutional stem and the random-shift augmentation."""

import numpy as np
import pytest
import torch

from fdvla_gym import agents
from fdvla_gym.agents.vla.backbone import ConvStem
from fdvla_gym.agents.vla.config import VLAConfig
from fdvla_gym.agents.vla.policy import random_shift

STATS = {
    "observation.state": {"mean": [0.5] * 26, "std": [2.0] * 26, "min": [-3.0] * 26, "max": [3.0] * 26},
    "action": {"mean": [0.05] * 7, "std": [0.3] * 7, "min": [-1.0] * 7, "max": [1.0] * 7},
    "observation.force": {"mean": [0.0] * 6, "std": [4.0] * 6, "min": [-9.0] * 6, "max": [9.0] * 6},
}  # fmt: skip


def _batch(b=3, size=32, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "observation.images.main": torch.as_tensor(rng.random((b, 3, size, size)), dtype=torch.float32),
        "observation.images.wrist": torch.as_tensor(rng.random((b, 3, size, size)), dtype=torch.float32),
        "observation.state": torch.as_tensor(rng.standard_normal((b, 26)), dtype=torch.float32),
        "observation.force": torch.as_tensor(rng.standard_normal((b, 24, 6)), dtype=torch.float32),
        "action": torch.as_tensor(rng.standard_normal((b, 8, 7)), dtype=torch.float32),
        "task": "press the emergency button",
    }  # fmt: skip


def test_random_shift_moves_each_image_by_at_most_pad_pixels():
    torch.manual_seed(0)
    images = torch.zeros(4, 2, 3, 16, 16)
    images[..., 8, 8] = 1.0  # one bright pixel in the middle of every image
    shifted = random_shift(images, pad=3)
    assert shifted.shape == images.shape
    offsets = set()
    for i in range(4):
        for cam in range(2):
            ys, xs = torch.nonzero(shifted[i, cam, 0], as_tuple=True)
            assert len(ys) == 1  # moved, not blurred or duplicated
            dy, dx = int(ys[0]) - 8, int(xs[0]) - 8
            assert abs(dy) <= 3 and abs(dx) <= 3
            offsets.add((dy, dx))
    assert len(offsets) > 1  # every image draws its own offset
    torch.testing.assert_close(random_shift(images, pad=0), images)


def test_random_shift_moves_only_the_named_cameras():
    torch.manual_seed(0)
    images = torch.rand(5, 2, 3, 16, 16)
    out = random_shift(images, pad=3, cameras=[0])
    torch.testing.assert_close(out[:, 1], images[:, 1])  # the wrist camera is left as it is
    assert not torch.equal(out[:, 0], images[:, 0])
    torch.manual_seed(1)
    every = random_shift(images, pad=3, cameras=[0, 1])
    torch.manual_seed(1)
    torch.testing.assert_close(every, random_shift(images, pad=3))  # all named: the same draws
    torch.testing.assert_close(random_shift(images, pad=3, cameras=[]), images)


def test_shift_cameras_setting_reaches_training_and_round_trips(tmp_path):
    torch.manual_seed(0)
    agent = agents.make("smolvla", preset="tiny", stats=STATS, chunk_size=8, image_size=32,
                        random_shift_px=4, random_shift_cameras=["main"])  # fmt: skip
    batch = _batch()
    acting = agent.prepare_batch(batch, training=False)["images"]
    training = agent.prepare_batch(batch, training=True)["images"]
    torch.testing.assert_close(training[:, 1], acting[:, 1])
    assert not torch.equal(training[:, 0], acting[:, 0])
    agent.save(tmp_path / "ckpt")
    assert agents.load(tmp_path / "ckpt").config.random_shift_cameras == ("main",)
    with pytest.raises(ValueError, match="random_shift_cameras names \\['top'\\]"):
        VLAConfig(agent="smolvla", random_shift_cameras=("top",))


def test_random_shift_pads_by_replicating_the_border():
    torch.manual_seed(3)
    images = torch.arange(16.0).reshape(1, 1, 1, 4, 4).expand(1, 1, 3, 4, 4).contiguous()
    out = random_shift(images, pad=2)
    assert set(out.unique().tolist()) <= set(images.unique().tolist())  # no zeros padded in


def test_shift_only_in_training_inputs():
    torch.manual_seed(0)
    agent = agents.make("smolvla", preset="tiny", stats=STATS, chunk_size=8, image_size=32,
                        random_shift_px=4)  # fmt: skip
    batch = _batch()
    acting = [agent.prepare_batch(batch, training=False)["images"] for _ in range(2)]
    torch.testing.assert_close(acting[0], acting[1])
    training = agent.prepare_batch(batch, training=True)["images"]
    assert training.shape == acting[0].shape and not torch.equal(training, acting[0])


@pytest.mark.parametrize("name", ["smolvla", "pi0_force"])
def test_conv_stem_trains_and_round_trips(tmp_path, name):
    torch.manual_seed(0)
    agent = agents.make(name, preset="tiny", stats=STATS, chunk_size=8, image_size=32,
                        vision_stem="conv")  # fmt: skip
    patch = agents.make(name, preset="tiny", stats=STATS, chunk_size=8, image_size=32)
    batch = _batch()
    tokens = agent.core.backbone.embed_images(agent.prepare_batch(batch)["images"])
    ref = patch.core.backbone.embed_images(patch.prepare_batch(batch)["images"])
    assert tokens.shape == ref.shape  # the same token grid as the patch embedding
    stem = [m for m in agent.core.modules() if isinstance(m, torch.nn.Sequential)
            and isinstance(m[0], torch.nn.Conv2d)]  # fmt: skip
    assert len(stem) == 1
    agent.compute_loss(batch)["loss"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in stem[0].parameters())
    agent.save(tmp_path / "ckpt")
    loaded = agents.load(tmp_path / "ckpt")
    assert loaded.config.vision_stem == "conv"
    obs = {"images": {c: np.full((32, 32, 3), 90, np.uint8) for c in ("main", "wrist")},
           "state": np.zeros(26, np.float32), "force": np.zeros((24, 6), np.float32),
           "instruction": "press the emergency button"}  # fmt: skip
    for a in (agent, loaded):
        a.reset(seed=5)
    np.testing.assert_array_equal(agent.act(obs), loaded.act(obs))


def test_conv_stem_output_grid_and_bad_settings():
    assert ConvStem(32, 8)(torch.zeros(2, 3, 64, 64)).shape == (2, 32, 8, 8)
    with pytest.raises(ValueError, match="vision_stem"):
        VLAConfig(agent="smolvla", vision_stem="resnet")
    with pytest.raises(ValueError, match="power-of-two"):
        VLAConfig(agent="smolvla", vision_stem="conv", patch_size=6, image_size=36)
    with pytest.raises(ValueError, match="random_shift_px"):
        VLAConfig(agent="smolvla", random_shift_px=-1)


def test_the_start_view_is_the_first_observation_of_the_episode_until_reset(tmp_path):
    from fdvla_gym.spec import example_observation

    torch.manual_seed(0)
    agent = agents.make("smolvla", preset="tiny", stats=STATS, chunk_size=8, image_size=32,
                        start_frame_cameras=["main"])  # fmt: skip
    assert agent.config.image_views == ("main", "wrist", "main@start")
    first, later = example_observation(32, seed=1), example_observation(32, seed=2)
    images = agent.obs_inputs(first)["images"]  # (1, 3 views, 3, S, S)
    assert images.shape[1] == 3
    torch.testing.assert_close(images[:, 2], images[:, 0])  # at the start: the same picture
    images = agent.obs_inputs(later)["images"]
    torch.testing.assert_close(images[:, 2], agent.obs_inputs(first)["images"][:, 0])
    assert not torch.equal(images[:, 2], images[:, 0])  # the start stays, the main view moves
    agent.reset(seed=0)
    images = agent.obs_inputs(later)["images"]
    torch.testing.assert_close(images[:, 2], images[:, 0])  # a new episode, a new start
    agent.act(later)  # the model takes the extra view's tokens
    agent.save(tmp_path / "ckpt")
    assert agents.load(tmp_path / "ckpt").config.start_frame_cameras == ("main",)
    with pytest.raises(ValueError, match="start_frame_cameras names \\['top'\\]"):
        VLAConfig(agent="smolvla", start_frame_cameras=("top",))


def test_training_reads_the_start_view_from_the_batch():
    torch.manual_seed(0)
    agent = agents.make("smolvla", preset="tiny", stats=STATS, chunk_size=8, image_size=32,
                        start_frame_cameras=["main"])  # fmt: skip
    batch = _batch()
    with pytest.raises(KeyError, match="main@start"):
        agent.prepare_batch(batch)
    batch["observation.images.main@start"] = torch.zeros_like(batch["observation.images.main"])
    images = agent.prepare_batch(batch)["images"]
    torch.testing.assert_close(images[:, 2], torch.full_like(images[:, 2], -1.0))
    assert torch.isfinite(agent.compute_loss(batch)["loss"])
