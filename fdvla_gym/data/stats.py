"""Normalisation statistics in LeRobot's ``meta/stats.json`` format.

Every feature gets ``min, max, mean, std, count, q01, q10, q50, q90, q99``:

- images ``(H, W, 3)`` uint8: per channel, on pixel values scaled to ``[0, 1]``; every stat
  except ``count`` has shape ``(3, 1, 1)`` (LeRobot's convention, broadcastable against CHW);
- vectors ``(N,)``: per element, shape ``(N,)``;
- arrays with two or more dimensions, e.g. the force window ``(window, 6)``, a point cloud
  ``(N_points, 3)``: reduced over the frames and every axis but the last, shape ``(last,)``
  (per wrench component / per coordinate), as LeRobot's ``RunningQuantileStats`` does;
- ``count`` (shape ``(1,)``) is the number of frames the stats were computed over.

``std`` is the population standard deviation (ddof 0). Per-episode stats are exact (numpy
quantiles with linear interpolation; for uint8 images computed exactly from a histogram).
Aggregation across episodes is exact for min / max / mean / std / count (parallel variance
formula) and approximate for the quantiles: the count-weighted mean of the per-episode
quantiles, as LeRobot 0.4 does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

QUANTILES: tuple[float, ...] = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS: tuple[str, ...] = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)
STAT_KEYS: tuple[str, ...] = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)

Stats = dict[str, dict[str, np.ndarray]]


def stat_shape(feature: Mapping[str, Any]) -> tuple[int, ...]:
    """Shape of every stat except ``count`` for a feature entry of ``meta/info.json``."""
    shape = tuple(int(s) for s in feature["shape"])
    if feature["dtype"] in ("image", "video"):
        return (shape[-1], 1, 1)
    return (shape[-1],)


def _uint8_quantiles(hist: np.ndarray, quantiles: Sequence[float]) -> np.ndarray:
    """Exact ``np.quantile(values, q)`` (linear method) of integer values given as a histogram."""
    n = int(hist.sum())
    cum = np.cumsum(hist)
    out = []
    for q in quantiles:
        h = (n - 1) * q
        lo = math.floor(h)
        hi = min(lo + 1, n - 1)
        v_lo = int(np.searchsorted(cum, lo, side="right"))
        v_hi = int(np.searchsorted(cum, hi, side="right"))
        out.append(v_lo + (h - lo) * (v_hi - v_lo))
    return np.asarray(out, dtype=np.float64)


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of uint8 images ``(T, H, W, C)``, per channel, scaled to [0, 1]: shapes ``(C, 1, 1)``."""
    if frames.dtype != np.uint8 or frames.ndim != 4:
        raise ValueError(f"image stats need uint8 (T, H, W, C), got {frames.dtype} {frames.shape}")
    c = frames.shape[-1]
    flat = frames.reshape(-1, c)
    levels = np.arange(256, dtype=np.float64)
    out: dict[str, list[np.ndarray]] = {k: [] for k in STAT_KEYS if k != "count"}
    for ch in range(c):
        hist = np.bincount(flat[:, ch], minlength=256).astype(np.int64)
        n = hist.sum()
        nz = np.nonzero(hist)[0]
        mean = float((hist * levels).sum() / n)
        var = float((hist * (levels - mean) ** 2).sum() / n)
        out["min"].append(np.float64(nz[0]))
        out["max"].append(np.float64(nz[-1]))
        out["mean"].append(np.float64(mean))
        out["std"].append(np.float64(math.sqrt(var)))
        qs = _uint8_quantiles(hist, QUANTILES)
        for key, val in zip(QUANTILE_KEYS, qs, strict=True):
            out[key].append(val)
    stats = {k: (np.asarray(v, dtype=np.float64) / 255.0).reshape(c, 1, 1) for k, v in out.items()}
    stats["count"] = np.array([frames.shape[0]], dtype=np.int64)
    return stats


def array_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of a numeric array ``(T, *shape)``.

    ``(T, N)`` -> per element, shapes ``(N,)``; ``(T, ..., K)`` -> reduced over every axis but the
    last, shapes ``(K,)``; ``(T,)`` -> shapes ``(1,)``. ``count`` is ``[T]``.
    """
    arr = np.asarray(values)
    t = arr.shape[0]
    flat = arr.reshape(t, 1) if arr.ndim == 1 else arr.reshape(-1, arr.shape[-1])
    flat = flat.astype(np.float64)
    stats = {
        "min": flat.min(axis=0),
        "max": flat.max(axis=0),
        "mean": flat.mean(axis=0),
        "std": flat.std(axis=0),
    }
    qs = np.quantile(flat, QUANTILES, axis=0)
    for key, val in zip(QUANTILE_KEYS, qs, strict=True):
        stats[key] = val
    stats["count"] = np.array([t], dtype=np.int64)
    return stats


def compute_episode_stats(
    episode: Mapping[str, np.ndarray], features: Mapping[str, Mapping[str, Any]]
) -> Stats:
    """Stats of one episode. ``episode[key]`` is ``(T, *shape)`` (images uint8 ``(T, H, W, 3)``)."""
    out: Stats = {}
    for key, values in episode.items():
        ft = features[key]
        if ft["dtype"] in ("image", "video"):
            out[key] = image_stats(np.asarray(values))
        elif ft["dtype"] in ("string", "language"):
            continue
        else:
            out[key] = array_stats(np.asarray(values))
    return out


def aggregate_feature_stats(
    stats_list: Sequence[Mapping[str, np.ndarray]],
) -> dict[str, np.ndarray]:
    """Combine per-episode stats of one feature (exact min/max/mean/std; weighted-mean quantiles)."""
    if not stats_list:
        raise ValueError("nothing to aggregate")
    means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in stats_list])
    variances = np.stack([np.asarray(s["std"], dtype=np.float64) ** 2 for s in stats_list])
    counts = np.stack([np.asarray(s["count"], dtype=np.int64).reshape(1) for s in stats_list])
    total = counts.sum(axis=0)
    w = counts.astype(np.float64).reshape((-1,) + (1,) * (means.ndim - 1))
    total_f = float(total[0])
    mean = (means * w).sum(axis=0) / total_f
    var = ((variances + (means - mean) ** 2) * w).sum(axis=0) / total_f
    agg = {
        "min": np.min(np.stack([np.asarray(s["min"], dtype=np.float64) for s in stats_list]), 0),
        "max": np.max(np.stack([np.asarray(s["max"], dtype=np.float64) for s in stats_list]), 0),
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
        "count": total.astype(np.int64),
    }
    for key in QUANTILE_KEYS:
        qv = np.stack([np.asarray(s[key], dtype=np.float64) for s in stats_list])
        agg[key] = (qv * w).sum(axis=0) / total_f
    return agg


def aggregate_stats(stats_list: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> Stats:
    """Aggregate per-episode stats dicts into dataset stats (union of feature keys)."""
    keys: list[str] = []
    for s in stats_list:
        for k in s:
            if k not in keys:
                keys.append(k)
    return {k: aggregate_feature_stats([s[k] for s in stats_list if k in s]) for k in keys}


def stats_to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    """Nested-list form for ``meta/stats.json``."""
    return {
        ft: {k: np.asarray(v).tolist() for k, v in st.items() if k in STAT_KEYS}
        for ft, st in stats.items()
    }


def stats_from_json(data: Mapping[str, Mapping[str, Any]]) -> Stats:
    """numpy arrays from the ``meta/stats.json`` dict (``count`` as int64, the rest float64)."""
    out: Stats = {}
    for ft, st in data.items():
        out[ft] = {
            k: np.asarray(v, dtype=np.int64 if k == "count" else np.float64) for k, v in st.items()
        }
    return out
