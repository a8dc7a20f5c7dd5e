"""DemoDataset: samples, action chunks and padding at episode ends, history, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _data_fakes import synthetic_frames

from fdvla_gym.data import DatasetError, DemoDataset, LeRobotV3Writer, default_features

LENGTHS = (5, 8, 3)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("loader") / "ds"
    episodes = []
    with LeRobotV3Writer(root, 20, "ur5e", default_features(16, 4)) as w:
        for ep, n in enumerate(LENGTHS):
            frames = synthetic_frames(n, seed=10 + ep)
            for f in frames:
                w.add_frame(f)
            w.save_episode()
            episodes.append(frames)
    return root, episodes


def test_sample_shapes_and_values(dataset):
    root, episodes = dataset
    ds = DemoDataset(root, chunk_size=4)
    assert len(ds) == sum(LENGTHS)
    s = ds[6]  # episode 1, frame 1
    f = episodes[1][1]
    assert s["observation.images.main"].shape == (3, 16, 16)
    assert s["observation.images.main"].dtype == torch.float32
    np.testing.assert_allclose(
        s["observation.images.main"].numpy(),
        f["observation.images.main"].transpose(2, 0, 1) / 255.0,
        rtol=0,
        atol=1e-7,
    )
    np.testing.assert_array_equal(s["observation.state"].numpy(), f["observation.state"])
    np.testing.assert_array_equal(s["observation.force"].numpy(), f["observation.force"])
    assert "observation.force_true" not in s
    assert s["action"].shape == (4, 7) and s["action_is_pad"].dtype == torch.bool
    assert s["task"] == f["task"]
    assert (int(s["episode_index"]), int(s["frame_index"]), int(s["index"])) == (1, 1, 6)
    assert set(ds.stats) >= {"observation.state", "action", "observation.images.main"}
    assert isinstance(ds.stats["action"]["mean"], np.ndarray)


def test_a_start_view_is_its_episodes_first_image(dataset):
    root, episodes = dataset
    ds = DemoDataset(root, chunk_size=2, start_frame_cameras=("main",), episodes=[2, 1])
    for i in range(len(ds)):
        s = ds[i]
        first = episodes[int(s["episode_index"])][0]["observation.images.main"]
        np.testing.assert_allclose(s["observation.images.main@start"].numpy(),
                                   first.transpose(2, 0, 1) / 255.0, rtol=0, atol=1e-7)  # fmt: skip
    assert "observation.images.wrist@start" not in ds[0]
    with pytest.raises(ValueError, match="start_frame_cameras \\['top'\\]"):
        DemoDataset(root, start_frame_cameras=("top",))


@pytest.mark.parametrize("chunk", [1, 3, 8, 12])
def test_action_chunks_and_padding_at_episode_ends(dataset, chunk):
    root, episodes = dataset
    ds = DemoDataset(root, chunk_size=chunk)
    i = 0
    for ep, frames in enumerate(episodes):
        acts = np.stack([f["action"] for f in frames])
        n = len(frames)
        for t in range(n):
            s = ds[i]
            assert int(s["episode_index"]) == ep and int(s["frame_index"]) == t
            want_pad = np.arange(t, t + chunk) >= n
            np.testing.assert_array_equal(s["action_is_pad"].numpy(), want_pad)
            idx = np.minimum(np.arange(t, t + chunk), n - 1)  # never crosses into the next episode
            np.testing.assert_array_equal(s["action"].numpy(), acts[idx])
            i += 1
    last = ds[LENGTHS[0] - 1]
    assert not last["action_is_pad"][0] and bool(last["action_is_pad"][1:].all())


def test_observation_history(dataset):
    root, episodes = dataset
    ds = DemoDataset(root, chunk_size=2, n_obs_steps=3)
    s = ds[LENGTHS[0] + 1]  # episode 1, frame 1: history frames (0, 0, 1)
    assert s["observation.images.wrist"].shape == (3, 3, 16, 16)
    assert s["observation.state"].shape == (3, 26)
    assert s["observation.force"].shape == (3, 4, 6)
    want = np.stack([episodes[1][j]["observation.state"] for j in (0, 0, 1)])
    np.testing.assert_array_equal(s["observation.state"].numpy(), want)
    np.testing.assert_array_equal(s["observation_is_pad"].numpy(), [True, False, False])
    img = np.stack([episodes[1][j]["observation.images.wrist"] for j in (0, 0, 1)])
    np.testing.assert_allclose(
        s["observation.images.wrist"].numpy(), img.transpose(0, 3, 1, 2) / 255.0, atol=1e-7
    )
    s = ds[LENGTHS[0] + 4]
    want = np.stack([episodes[1][j]["observation.state"] for j in (2, 3, 4)])
    np.testing.assert_array_equal(s["observation.state"].numpy(), want)
    assert not s["observation_is_pad"].any()


def test_episode_subset_resize_and_lazy_equals_preloaded(dataset):
    root, episodes = dataset
    sub = DemoDataset(root, chunk_size=3, episodes=[2, 0])
    assert len(sub) == LENGTHS[2] + LENGTHS[0]
    assert int(sub[0]["episode_index"]) == 2 and int(sub[LENGTHS[2]]["episode_index"]) == 0
    assert sub[LENGTHS[2] - 1]["action_is_pad"].tolist() == [False, True, True]
    with pytest.raises(ValueError, match=r"episodes \[7\]"):
        DemoDataset(root, episodes=[7])
    with pytest.raises(ValueError, match="episodes is empty"):
        DemoDataset(root, episodes=[])
    small = DemoDataset(root, image_size=8, camera_names=("main",))
    s = small[0]
    assert s["observation.images.main"].shape == (3, 8, 8) and "observation.images.wrist" not in s
    lazy = DemoDataset(root, chunk_size=3, n_obs_steps=2, preload_images=False, cache_size=4)
    eager = DemoDataset(root, chunk_size=3, n_obs_steps=2, preload_images=True)
    for i in range(len(lazy)):
        a, b = lazy[i], eager[i]
        for k in a:
            if isinstance(a[k], torch.Tensor):
                assert torch.equal(a[k], b[k]), k


def _batches(ds, seed):
    g = torch.Generator().manual_seed(seed)
    dl = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, num_workers=2, generator=g)
    return list(dl)


def test_same_seed_same_batches_with_workers(dataset):
    root, _ = dataset
    ds = DemoDataset(root, chunk_size=5, preload_images=False)
    a, b, c = _batches(ds, 1), _batches(ds, 1), _batches(ds, 2)
    assert len(a) == 4 and a[0]["action"].shape == (4, 5, 7)
    assert isinstance(a[0]["task"], list)
    for x, y in zip(a, b, strict=True):
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert torch.equal(x[k], y[k])
            else:
                assert x[k] == y[k]
    order = lambda bs: torch.cat([x["index"] for x in bs]).tolist()  # noqa: E731
    assert sorted(order(a)) == list(range(sum(LENGTHS)))
    assert order(a) != order(c)


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="meta/info.json is missing"):
        DemoDataset(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        DemoDataset(tmp_path / "missing")


def test_missing_features_named(dataset):
    root, _ = dataset
    with pytest.raises(DatasetError, match="observation.point_cloud"):
        DemoDataset(root, include_point_cloud=True)
    with pytest.raises(DatasetError, match="observation.images.side"):
        DemoDataset(root, camera_names=("main", "side"))
    ds = DemoDataset(root, include_force_true=True)
    assert ds[0]["observation.force_true"].shape == (4, 6)
