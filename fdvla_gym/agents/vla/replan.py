"""How a chunked policy turns predicted action chunks into one action per control step.

Two schemes (chosen by :class:`~fdvla_gym.agents.vla.config.VLAConfig`):

* **receding horizon** (``n_action_steps = k``, LeRobot's name): predict a chunk of T actions,
  execute its first k, then query the policy again (k = T: the whole chunk open loop);
* **temporal ensembling** (``temporal_ensemble_coeff = m``, ACT; LeRobot's
  ``ACTTemporalEnsembler``): query the policy at every step; the action executed at step t is the
  weighted mean of every chunk's prediction for step t, with weights ``w_i = exp(-m * i)`` where
  i = 0 is the *oldest* chunk still predicting step t (at most T chunks). m = 0 weights all
  equally, m > 0 favours older predictions (ACT uses 0.01), m < 0 newer ones.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


class TemporalEnsembler:
    """ACT-style temporal ensemble over overlapping action chunks (one env, no batch axis).

    ``update(chunk)`` with the chunk (T, A) predicted at the current step returns the action (A,)
    to execute now: ``sum_i w_i c_i[t - s_i] / sum_i w_i`` over the chunks c_i (predicted at step
    s_i, oldest first, i = 0, 1, ...) that still cover step t, ``w_i = exp(-coeff * i)``. The
    average is taken in float64 over raw (unclipped) actions. ``reset()`` forgets every chunk.
    """

    def __init__(self, coeff: float, chunk_size: int) -> None:
        if not math.isfinite(coeff):
            raise ValueError(f"temporal_ensemble_coeff must be a finite number, got {coeff!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        self.coeff = float(coeff)
        self.chunk_size = int(chunk_size)
        self._pending: deque[np.ndarray] = deque()  # each: the not yet executed part of a chunk

    def reset(self) -> None:
        """Forget every chunk (call at the start of an episode)."""
        self._pending.clear()

    def __len__(self) -> int:
        """How many chunks currently predict the next step."""
        return len(self._pending)

    def weights(self, n: int) -> np.ndarray:
        """The n ensemble weights (n,), oldest chunk first: ``exp(-coeff * arange(n))``."""
        return np.exp(-self.coeff * np.arange(n, dtype=np.float64))

    def update(self, chunk: np.ndarray) -> np.ndarray:
        """Add the chunk (T, A) predicted now; return the ensembled action (A,) for this step."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[0] != self.chunk_size:
            raise ValueError(
                f"expected an action chunk of shape ({self.chunk_size}, A), got {chunk.shape}"
            )
        self._pending.append(chunk)
        w = self.weights(len(self._pending))
        current = np.stack([c[0] for c in self._pending])  # (n, A), oldest first
        action = (w[:, None] * current).sum(0) / w.sum()
        self._pending = deque(c[1:] for c in self._pending if len(c) > 1)
        return action
