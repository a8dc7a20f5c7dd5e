"""benchmarks/cw_coverage.py: left marks are split into reached and never reached."""

from tests._scripts import load_script

cov = load_script("benchmarks/cw_coverage.py")


class _Hover:
    """Stays above the board: it reaches no mark."""

    requires = ("state",)

    def reset(self, seed=None):
        pass

    def act(self, obs):
        import numpy as np

        return np.zeros(7, np.float32)


def test_a_policy_that_never_touches_the_board_reaches_no_mark():
    from fdvla_gym.agent_env import make_env

    env = make_env("CleanWhiteboard", obs_mode="state")
    row = cov.episode_coverage(env, _Hover(), seed=100000, max_steps=5)
    env.close()
    assert row["steps"] == 5 and not row["success"]
    assert row["left"] == row["marks"] == row["left_never_reached"] > 0 and row["left_reached"] == 0
    summary = cov.summarise(
        [row, {**row, "left_reached": 3, "left_never_reached": row["left"] - 3}]
    )
    assert summary["left_reached"] == 3 and summary["share_reached"] == 3 / (2 * row["left"])
