"""meta/stats.json: shapes, per-episode exactness and cross-episode aggregation."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from _data_fakes import synthetic_frames

from fdvla_gym.data import LeRobotV3Dataset, LeRobotV3Writer, default_features, load_stats
from fdvla_gym.data.stats import (
    QUANTILE_KEYS,
    QUANTILES,
    STAT_KEYS,
    _uint8_quantiles,
    aggregate_stats,
    array_stats,
    image_stats,
)

FEATURES = default_features(16, 4)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("stats") / "ds"
    episodes = []
    with LeRobotV3Writer(root, 20, "ur5e", FEATURES) as w:
        for ep, n in enumerate((7, 12, 3, 9)):
            frames = synthetic_frames(n, seed=ep)
            for f in frames:  # give episodes different distributions
                f["observation.state"] = f["observation.state"] * (ep + 1) + ep
                f["observation.images.main"] = (f["observation.images.main"] // (ep + 1)).astype(
                    np.uint8
                )
                w.add_frame(f)
            w.save_episode()
            episodes.append(frames)
    return root, episodes


def _all(episodes, key):
    return np.stack([f[key] for ep in episodes for f in ep])


def test_stats_json_shapes(dataset):
    root, _ = dataset
    raw = json.loads((root / "meta/stats.json").read_text())
    feats = json.loads((root / "meta/info.json").read_text())["features"]
    assert set(raw) == set(feats)
    for key, st in raw.items():
        assert list(st) == list(STAT_KEYS), key
    shape = {
        "observation.images.main": (3, 1, 1),
        "observation.images.wrist": (3, 1, 1),
        "observation.state": (26,),
        "observation.force": (6,),
        "observation.force_true": (6,),
        "action": (7,),
        "timestamp": (1,),
        "index": (1,),
    }
    for key, shp in shape.items():
        for stat in STAT_KEYS:
            want = (1,) if stat == "count" else shp
            assert np.asarray(raw[key][stat]).shape == want, (key, stat)
        assert raw[key]["count"] == [31]


def test_stats_equal_recomputed_from_data(dataset):
    root, episodes = dataset
    stats = load_stats(root)
    ds = LeRobotV3Dataset(root)
    for key in ("observation.state", "action"):
        x = ds.column(key).astype(np.float64)
        np.testing.assert_array_equal(ds.column(key), _all(episodes, key))
        np.testing.assert_allclose(stats[key]["min"], x.min(0), rtol=0, atol=0)
        np.testing.assert_allclose(stats[key]["max"], x.max(0), rtol=0, atol=0)
        np.testing.assert_allclose(stats[key]["mean"], x.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(stats[key]["std"], x.std(0), rtol=1e-10, atol=1e-12)
    # force window: per wrench component, over frames and window
    f = ds.column("observation.force").astype(np.float64).reshape(-1, 6)
    st = stats["observation.force"]
    np.testing.assert_array_equal(st["min"], f.min(0))
    np.testing.assert_array_equal(st["max"], f.max(0))
    np.testing.assert_allclose(st["mean"], f.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(st["std"], f.std(0), rtol=1e-10)
    # images: per channel on [0, 1]
    for key in ("observation.images.main", "observation.images.wrist"):
        px = _all(episodes, key).reshape(-1, 3).astype(np.float64) / 255.0
        st = stats[key]
        np.testing.assert_allclose(st["min"].reshape(3), px.min(0), atol=1e-15)
        np.testing.assert_allclose(st["max"].reshape(3), px.max(0), atol=1e-15)
        np.testing.assert_allclose(st["mean"].reshape(3), px.mean(0), rtol=1e-12)
        np.testing.assert_allclose(st["std"].reshape(3), px.std(0), rtol=1e-10)
        assert 0.0 <= st["min"].min() and st["max"].max() <= 1.0
    # index columns get stats too (LeRobot does the same)
    np.testing.assert_allclose(stats["index"]["mean"], [(31 - 1) / 2])
    np.testing.assert_allclose(stats["timestamp"]["max"], [11 / 20], rtol=1e-6)


def test_quantiles_per_episode_exact_and_aggregated_weighted(dataset):
    root, episodes = dataset
    stats = load_stats(root)
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    weighted = {q: 0.0 for q in QUANTILE_KEYS}
    for row, ep in zip(rows, episodes, strict=True):
        x = np.stack([f["observation.state"] for f in ep]).astype(np.float64)
        for q, qk in zip(QUANTILES, QUANTILE_KEYS, strict=True):
            np.testing.assert_allclose(row[f"stats/observation.state/{qk}"], np.quantile(x, q, 0))
            weighted[qk] = weighted[qk] + np.quantile(x, q, 0) * len(ep)
        px = np.stack([f["observation.images.main"] for f in ep]).reshape(-1, 3)
        got = np.asarray(row["stats/observation.images.main/q50"]).reshape(3)
        np.testing.assert_allclose(got, np.quantile(px, 0.5, axis=0) / 255.0)
    for qk in QUANTILE_KEYS:
        np.testing.assert_allclose(stats["observation.state"][qk], weighted[qk] / 31)
    x = _all(episodes, "observation.state")
    assert np.all(stats["observation.state"]["q01"] <= stats["observation.state"]["q99"])
    assert np.all(stats["observation.state"]["q50"] >= x.min(0))


def test_uint8_histogram_quantiles_match_numpy():
    r = np.random.default_rng(3)
    for n in (1, 2, 5, 1000):
        v = r.integers(0, 256, n)
        hist = np.bincount(v, minlength=256)
        np.testing.assert_allclose(_uint8_quantiles(hist, QUANTILES), np.quantile(v, QUANTILES))


def test_aggregate_matches_concatenation():
    r = np.random.default_rng(0)
    parts = [r.standard_normal((n, 4, 6)) * (i + 1) + i for i, n in enumerate((3, 10, 1, 7))]
    agg = aggregate_stats([{"f": array_stats(p)} for p in parts])["f"]
    full = array_stats(np.concatenate(parts))
    for k in ("min", "max", "mean", "std", "count"):
        np.testing.assert_allclose(agg[k], full[k], rtol=1e-12, atol=1e-12)
    imgs = [r.integers(0, 256, (n, 5, 5, 3), dtype=np.uint8) for n in (2, 6)]
    agg = aggregate_stats([{"i": image_stats(x)} for x in imgs])["i"]
    full = image_stats(np.concatenate(imgs))
    for k in ("min", "max", "mean", "std", "count"):
        np.testing.assert_allclose(agg[k], full[k], rtol=1e-12)
