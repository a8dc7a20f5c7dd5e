"""Spatial-softmax keypoints: a keypoint lies where its map peaks, and the token reaches the policy."""

import numpy as np
import pytest
import torch

from fdvla_gym import agents
from fdvla_gym.agents.vla.config import VLAConfig
from fdvla_gym.agents.vla.keypoints import KeypointEncoder, SpatialSoftmax
from tests.agents.test_vla_perception import STATS, _batch


def test_a_keypoint_lies_at_its_maps_peak_and_follows_it():
    softmax = SpatialSoftmax(2)
    with torch.no_grad():
        softmax.log_temperature.fill_(-3.0)  # sharp: the expectation sits on the peak
    features = torch.zeros(1, 2, 9, 17)
    features[0, 0, 0, 16] = 5.0  # top right corner
    features[0, 1, 4, 4] = 5.0  # middle row, a quarter from the left
    points = softmax(features)[0]
    torch.testing.assert_close(points[0], torch.tensor([1.0, -1.0]), atol=1e-3, rtol=0)
    torch.testing.assert_close(points[1], torch.tensor([-0.5, 0.0]), atol=1e-3, rtol=0)
    # a flat map has no preferred place: its keypoint is the image centre
    torch.testing.assert_close(softmax(torch.zeros(1, 2, 9, 17))[0], torch.zeros(2, 2))


def test_the_encoders_keypoint_moves_with_a_dark_mark():
    """With its 1x1 read-out set to "darkness", the keypoint tracks a dark mark on a white board."""
    encoder = KeypointEncoder(1, hidden=8)
    with torch.no_grad():
        for conv in encoder.convs[:-1]:
            if isinstance(conv, torch.nn.Conv2d):
                conv.weight.zero_()
                conv.bias.zero_()
                c = min(conv.in_channels, conv.out_channels)
                conv.weight[range(c), range(c), 1, 1] = 1.0  # identity (stride 2 subsamples)
        encoder.convs[-1].weight.zero_()
        encoder.convs[-1].bias.zero_()
        encoder.convs[-1].weight[0, 0] = -20.0  # dark in channel 0 -> high
        encoder.softmax.log_temperature.fill_(0.0)
    for row, col in ((10, 50), (40, 20)):
        board = torch.ones(1, 3, 64, 64)
        board[..., row : row + 2, col : col + 2] = -1.0
        x, y = encoder.keypoints(board)[0, 0]
        assert (
            abs(x - (2 * (col + 0.5) / 63 - 1)) < 0.05
            and abs(y - (2 * (row + 0.5) / 63 - 1)) < 0.05
        )


def test_keypoint_tokens_train_and_round_trip(tmp_path):
    torch.manual_seed(0)
    agent = agents.make("smolvla_force", preset="tiny", stats=STATS, chunk_size=8, image_size=32,
                        keypoints=4)  # fmt: skip
    plain = agents.make("smolvla_force", preset="tiny", stats=STATS, chunk_size=8, image_size=32)
    batch = _batch()
    tokens = agent.core.backbone.embed_images(agent.prepare_batch(batch)["images"])
    ref = plain.core.backbone.embed_images(plain.prepare_batch(batch)["images"])
    assert agent.config.tokens_per_image == plain.config.tokens_per_image + 1
    assert tokens.shape[1] == ref.shape[1] + 2  # one keypoint token per camera
    agent.compute_loss(batch)["loss"].backward()
    encoder = agent.core.backbone.keypoints
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder.parameters())
    agent.save(tmp_path / "ckpt")
    loaded = agents.load(tmp_path / "ckpt")
    assert loaded.config.keypoints == 4
    obs = {"images": {c: np.full((32, 32, 3), 90, np.uint8) for c in ("main", "wrist")},
           "state": np.zeros(26, np.float32), "force": np.zeros((24, 6), np.float32),
           "instruction": "press the emergency button"}  # fmt: skip
    obs["images"]["main"][4:8, 20:24] = 0
    for a in (agent, loaded):
        a.reset(seed=5)
    np.testing.assert_array_equal(agent.act(obs), loaded.act(obs))


def test_bad_keypoint_settings():
    with pytest.raises(ValueError, match="keypoints must be"):
        VLAConfig(agent="smolvla", keypoints=-2)
    with pytest.raises(ValueError, match="freeze_vlm"):
        VLAConfig(agent="smolvla", keypoints=4, freeze_vlm=True)
    with pytest.raises(ValueError, match="n_keypoints"):
        KeypointEncoder(0, hidden=8)
