"""The force-sensitivity probe tells an agent that acts on the force from one that ignores it."""

import numpy as np
import pytest

from fdvla_gym import force_sensitivity as fs
from tests._scripts import load_script

script = load_script("benchmarks/force_sensitivity.py")
T, W = 12, 6


def _episode():
    """A press: fz pushes harder until the latch at frame 6 (the force drops), then lets go."""
    fz = np.array([0, -2, -4, -6, -8, -10, -2, -1, 0, 0, 0, 0], dtype=np.float32)
    force = np.zeros((T, W, 6), np.float32)
    force[..., 2] = fz[:, None]
    action = np.zeros((T, 7), np.float32)
    action[:6, 2] = -0.05  # press down
    action[6:, 2] = 0.5  # release
    return {
        "observation.images.main": np.zeros((T, 8, 8, 3), np.uint8),
        "observation.state": np.zeros((T, 26), np.float32),
        "observation.force": force,
        "observation.force_true": force,
        "action": action,
        "task": ["press the emergency button"] * T,
    }


class _Agent:
    name = "fake"

    def __init__(self, reads_force):
        self.requires = ("images", "state", "force") if reads_force else ("images", "state")

    def reset(self, seed=None):
        pass

    def act_chunk(self, obs):
        a = np.zeros((1, 7), np.float32)
        if "force" in self.requires:  # lets go when the push force drops
            a[0, 2] = 0.5 if obs["force"][-1, 2] > -5 else -0.05
        return a


def test_contact_event_is_the_latch():
    ep = _episode()
    assert fs.contact_event(ep["observation.force_true"], lag=1) == 5
    with pytest.raises(ValueError, match="too short"):
        fs.contact_event(ep["observation.force_true"][:2], lag=3)


def test_an_agent_acting_on_the_force_responds_like_the_expert():
    ep = _episode()
    row = fs.probe_episode(_Agent(reads_force=True), ep, lag=1, seed=0)
    assert row["expert"] == pytest.approx(0.55)
    assert row["force_only"] == pytest.approx(0.55)
    summary = fs.summarise([row])
    assert summary["force_only_ratio"] == pytest.approx(1.0)


def test_an_agent_ignoring_the_force_gets_ratio_zero():
    ep = _episode()
    rows = [fs.probe_episode(_Agent(reads_force=False), ep, lag=1, seed=0)]
    summary = fs.summarise(rows)
    assert "force_only" not in rows[0] and summary["full_ratio"] == 0.0
    assert "fake" in script.table([{"run": "r", "agent": "fake", **summary}])
