"""benchmarks/cw_coverage.py: left marks are split into reached and never reached."""

import numpy as np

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
    assert row["contact_steps"] == 0 and row["in_band_share"] is None
    summary = cov.summarise(
        [row, {**row, "left_reached": 3, "left_never_reached": row["left"] - 3}]
    )
    assert summary["left_reached"] == 3 and summary["share_reached"] == 3 / (2 * row["left"])
    # it never touched the board: no pass, no gap measured for the marks it missed
    assert row["miss_across_mm"] == [None] * row["left"]
    assert summary["never_reached_median_gap_mm"] is None
    assert summary["never_reached_within_30mm"] == 0


def test_the_gaps_say_how_far_beside_the_felt_and_in_which_direction():
    from fdvla_gym.agent_env import make_env

    env = make_env("CleanWhiteboard", obs_mode="state")
    env.reset(seed=100000)
    task = env.unwrapped.task
    tcp = task.robot.tcp_pose()[0]
    task.mark_pos[0] = tcp + [0.0, 0.0, -0.05]  # under the felt
    task.mark_pos[1] = tcp + [0.0, 0.05, -0.05]  # 50 mm across the stroke: 10 mm beyond 40
    task.mark_pos[2] = tcp + [0.035, 0.0, -0.05]  # 35 mm along it: 10 mm beyond 25
    gaps = cov.footprint_gaps(task) * 1000
    env.close()
    np.testing.assert_allclose(gaps[0], [0, 0], atol=1e-6)
    np.testing.assert_allclose(gaps[1], [10, 0], atol=0.5)
    np.testing.assert_allclose(gaps[2], [0, 10], atol=0.5)
    rows = [{"left": 2, "left_reached": 0, "steps": 1, "success": False,
             "miss_across_mm": [10.0, None], "miss_along_mm": [0.0, None]}]  # fmt: skip
    summary = cov.summarise(rows)
    assert summary["never_reached_within_10mm"] == 1 and summary["never_reached_mostly_across"] == 1


def test_the_scripted_expert_wipes_in_the_band_and_clears_the_board():
    env, expert = cov._env_and_agent(cov.EXPERT, {})
    try:
        row = cov.episode_coverage(env, expert, seed=100000)
    finally:
        env.close()
    assert row["success"] and row["left"] == 0
    assert 0 < row["contact_steps"] < row["steps"]
    assert row["in_band_share"] > 0.4  # it regulates the push into the 8-13 N band
    assert 0.05 < row["median_slide_speed_mps"] < 0.5  # sliding, at the expert's stroke speed
    summary = cov.summarise([row])
    assert summary["median_contact_share"] == row["contact_steps"] / row["steps"]
    trace = row["trace"]
    assert trace["path"].shape == (row["steps"], 3) and trace["erased"].all()
    assert (trace["path"][:, 2] > cov.CONTACT_N).sum() == row["contact_steps"]


def test_a_missing_run_is_named_as_the_run(tmp_path, capsys):
    code = cov.main(["--run", str(tmp_path / "nope"), "--episodes", "1",
                     "--out", str(tmp_path / "out.json")])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: --run ") and "nope" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "out.json").exists()


def test_plot_draws_the_policy_beside_the_expert(tmp_path):
    from fdvla_gym.agent_env import make_env

    env = make_env("CleanWhiteboard", obs_mode="state")
    row = cov.episode_coverage(env, _Hover(), seed=100000, max_steps=3)
    env.close()
    cov.plot_paths([row], [row], tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
