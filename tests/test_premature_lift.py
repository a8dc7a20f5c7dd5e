"""benchmarks/premature_lift.py: a policy that lifts on press frames is told from one that waits."""

import numpy as np
import pytest

from tests._scripts import load_script

lift = load_script("benchmarks/premature_lift.py")
T, W = 14, 6


def _episode():
    """A press: the push force rises to 10 N, the latch gives at frame 8, the expert lets go."""
    fz = -np.array([0, 0, 2, 4, 5, 6, 7, 8, 10, 2, 1, 1, 0, 0], dtype=np.float32)
    force = np.zeros((T, W, 6), np.float32)
    force[..., 2] = fz[:, None]
    action = np.zeros((T, 7), np.float32)
    action[:9, 2], action[9:, 2] = -0.05, 0.5
    return {"observation.images.main": np.zeros((T, 8, 8, 3), np.uint8),
            "observation.state": np.zeros((T, 26), np.float32), "observation.force": force,
            "observation.force_true": force, "action": action,
            "task": ["press the emergency button"] * T}  # fmt: skip


class _Agent:
    """Lifts once the force has dropped; with ``eager``, also on every other noise seed when the
    push is above 5 N (a sampled lift before the latch)."""

    name, requires = "fake", ("images", "state", "force")

    def __init__(self, eager):
        self.eager, self.seed = eager, 0

    def reset(self, seed=None):
        self.seed = seed

    def act_chunk(self, obs):
        push = -obs["force"][-1, 2]
        up = push < 3 or (self.eager and push > 5 and self.seed % 2 == 1)
        return np.array([[0, 0, 0.5 if up else -0.05, 0, 0, 0, 0]], np.float32)


def test_a_sampled_early_lift_shows_on_the_press_frames_only_for_the_eager_policy():
    calm = lift.lift_rates(_Agent(eager=False), [_episode()], samples=4)
    eager = lift.lift_rates(_Agent(eager=True), [_episode()], samples=4)
    # the event is frame 8 (10 N, before the 3-frame drop to 1 N): press frames 3-8 (4-10 N),
    # release frames 9-13
    assert calm["press_frames"] == eager["press_frames"] == 6 and calm["release_frames"] == 5
    assert calm["press_lift_probability"] == 0.0 and calm["expert_press_lifts"] == 0.0
    # odd seeds lift above 5 N: frames 5-8 of the 6, half the samples each
    assert eager["press_lift_probability"] == pytest.approx(4 * 0.5 / 6)
    assert eager["press_frames_with_a_lift"] == pytest.approx(4 / 6)
    assert calm["release_lift_probability"] == eager["release_lift_probability"] == 1.0
    assert calm["expert_release_lifts"] == 1.0
    assert "| fake_run | – | 6 | 0.000 |" in lift.table(
        [{"run": "r/fake_run", "acting": {}, **calm}]
    )
