"""Small fake agents shared by the tests."""

from __future__ import annotations

import numpy as np


class StillLearner:
    """A learner that never moves: every action is zero. ``calls`` counts ``act`` since reset."""

    def __init__(self) -> None:
        self.calls = 0

    def reset(self, seed=None) -> None:
        self.calls = 0

    def act(self, obs) -> np.ndarray:
        self.calls += 1
        return np.zeros(7, dtype=np.float32)
