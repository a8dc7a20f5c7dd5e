"""Bootstrap statistics of benchmark cells: seed-aggregated success rates and paired differences.

A cell is an ``(S, E)`` array of 0/1 outcomes: ``S`` training seeds of one agent, each evaluated
on the same ``E`` fixed evaluation seeds (column ``e`` is the same initial state for every seed
and every agent, which is what makes comparisons paired).

- :func:`cell_replicates`: hierarchical bootstrap of the mean over training seeds of the
  per-seed success rates (resample the seeds, then the episodes within each resampled seed).
- :func:`paired_replicates`: bootstrap of the difference of two agents' cell means on the same
  episodes: each agent's seeds are resampled on their own, the episode pairs once per
  replicate and shared by both agents (and all their seeds), so the episode-to-episode
  difficulty that both face cancels out of the difference.
- :func:`interval`: the 95% percentile interval of replicates. Replicates of several tasks are
  averaged element-wise (tasks are resampled independently) for a mean over tasks.

Every function takes an explicit ``numpy.random.Generator``: the same generator state gives the
same interval.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

N_BOOT = 4000


def _as_outcomes(x: np.ndarray | Sequence) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"outcomes must be a non-empty (seeds, episodes) array, got {arr.shape}")
    return arr


def cell_mean(x: np.ndarray | Sequence) -> float:
    """Mean over training seeds of the per-seed success rates of an ``(S, E)`` cell."""
    return float(_as_outcomes(x).mean(axis=1).mean())


def cell_replicates(
    x: np.ndarray | Sequence, rng: np.random.Generator, n_boot: int = N_BOOT
) -> np.ndarray:
    """``(n_boot,)`` bootstrap replicates of :func:`cell_mean`: resample the ``S`` seeds with
    replacement, then the ``E`` episodes of each resampled seed with replacement."""
    x = _as_outcomes(x)
    n_seeds, n_eps = x.shape
    seeds = rng.integers(0, n_seeds, size=(n_boot, n_seeds))
    episodes = rng.integers(0, n_eps, size=(n_boot, n_seeds, n_eps))
    return x[seeds[:, :, None], episodes].mean(axis=(1, 2))


def paired_replicates(
    a: np.ndarray | Sequence,
    b: np.ndarray | Sequence,
    rng: np.random.Generator,
    n_boot: int = N_BOOT,
) -> np.ndarray:
    """``(n_boot,)`` bootstrap replicates of ``cell_mean(a) - cell_mean(b)`` for two agents
    evaluated on the same ``E`` episodes (``ValueError`` when the episode counts differ)."""
    a, b = _as_outcomes(a), _as_outcomes(b)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"paired cells need the same episodes, got {a.shape[1]} and {b.shape[1]}")
    n_eps = a.shape[1]
    episodes = rng.integers(0, n_eps, size=(n_boot, 1, n_eps))  # shared: the pairing
    seeds_a = rng.integers(0, a.shape[0], size=(n_boot, a.shape[0], 1))
    seeds_b = rng.integers(0, b.shape[0], size=(n_boot, b.shape[0], 1))
    return a[seeds_a, episodes].mean(axis=(1, 2)) - b[seeds_b, episodes].mean(axis=(1, 2))


def interval(replicates: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The central ``level`` percentile interval of bootstrap replicates."""
    tail = (1.0 - level) / 2.0 * 100.0
    low, high = np.percentile(np.asarray(replicates, dtype=float), [tail, 100.0 - tail])
    return float(low), float(high)


def excludes_zero(low: float, high: float) -> bool:
    """True when an interval lies entirely above or entirely below zero."""
    return low > 0.0 or high < 0.0
