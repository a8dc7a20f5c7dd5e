"""Evaluation: Wilson intervals against known values; reports, workers and videos."""

import json

import imageio.v2 as imageio
import numpy as np
import pytest

from fdvla_gym.evaluate import EVAL_SEED_START, evaluate, wilson_interval
from fdvla_gym.video import compose_frames


@pytest.mark.parametrize(
    "k, n, low, high",
    [
        (0, 30, 0.0, 0.1135),  # known values of the Wilson score interval, z = 1.96
        (15, 30, 0.3315, 0.6685),
        (30, 30, 0.8865, 1.0),
        (8, 10, 0.4902, 0.9433),
    ],
)
def test_wilson_interval_known_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-3) and hi == pytest.approx(high, abs=1e-3)


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    with pytest.raises(ValueError):
        wilson_interval(0, 0)


def test_eval_report_and_workers_agree(tmp_path):
    one = evaluate("random", "PressButton", episodes=2, out=tmp_path / "one")
    two = evaluate("random", "PressButton", episodes=2, workers=2, out=tmp_path / "two")
    saved = json.loads((tmp_path / "one" / "eval.json").read_text())
    assert saved["episodes"] == 2 and saved["seed_start"] == EVAL_SEED_START
    assert [r["seed"] for r in saved["per_episode"]] == [EVAL_SEED_START, EVAL_SEED_START + 1]
    for key in ("seed", "success", "steps", "wall_time_s", "metrics"):
        assert key in saved["per_episode"][0]
    assert [r["steps"] for r in one["per_episode"]] == [r["steps"] for r in two["per_episode"]]
    assert [r["return"] for r in one["per_episode"]] == [r["return"] for r in two["per_episode"]]


def test_eval_videos_decode_with_expected_frames(tmp_path):
    report = evaluate("scripted", "PressButton", episodes=1, seed_start=0, videos=1, out=tmp_path)
    record = report["per_episode"][0]
    reader = imageio.get_reader(record["video"])
    frames = [f for f in reader]
    assert len(frames) == record["steps"]
    assert frames[0].shape[1] == 3 * frames[0].shape[0]  # main | wrist | F/T trace


def test_compose_frames_layout():
    frames = [(np.zeros((32, 32, 3), np.uint8), np.ones((32, 32, 3), np.uint8))] * 4
    out = compose_frames(frames, np.linspace(-5, 5, 24).reshape(4, 6))
    assert len(out) == 4 and out[0].shape == (32, 96, 3)


def test_unknown_task_and_agent_errors():
    with pytest.raises(ValueError, match="unknown task"):
        evaluate("random", "FoldLaundry", episodes=1)
    with pytest.raises(ValueError, match="neither a checkpoint directory nor a registered agent"):
        evaluate("nonexistent_agent", "PressButton", episodes=1)


def test_max_episode_steps_shortens_episodes():
    report = evaluate("random", "PressButton", episodes=1, max_episode_steps=7)
    assert report["per_episode"][0]["steps"] == 7


def test_ridge_readout_r2():
    from fdvla_gym.force_tracking import _ridge_r2

    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 8))
    y = np.stack(
        [x @ rng.normal(size=8) * 3.0, rng.normal(size=200) * 5.0, np.full(200, 2.0)], axis=1
    )
    r2, pred = _ridge_r2(x, y)
    assert r2[0] > 0.95  # linear in the token: explained
    assert r2[1] < 0.1  # independent noise: not explained
    assert np.isnan(r2[2])  # constant: nothing to explain
    assert pred.shape == y.shape


def test_tracker_reads_the_force_out_of_each_token_separately():
    from fdvla_gym.force_tracking import ForceTokenTracker

    rng = np.random.default_rng(1)
    tracker = ForceTokenTracker(agent=None)
    for _ in range(200):
        wrench = np.array([rng.normal() * 2.0, rng.normal() * 2.0, rng.normal() * 10.0, 0, 0, 0])
        tracker.wrench.append(wrench)
        tracker.actual.append(np.concatenate([wrench[:3] * 0.1, rng.normal(size=5)]))
        tracker.predicted.append(rng.normal(size=8))  # carries none of it
        tracker.state.append(np.array([wrench[2] * 0.5 + rng.normal(), rng.normal()]))  # some fz
        tracker.measured_fz.append(float(wrench[2]))
    report = tracker.summary()
    assert report["readout_r2_actual_force_mean"] > 0.95
    assert report["readout_r2_force_mean"] < 0.1
    assert report["readout_r2_actual"]["tx"] is None  # no torque to explain
    # the state's fz read-out on the same steps: fz / 2 plus unit noise, R^2 ~ 25 / 26
    assert 0.9 < report["readout_r2_state"]["fz"] < 0.99 and report["readout_r2_state"]["fx"] < 0.1


def test_image_size_is_checked_and_recorded(tmp_path):
    with pytest.raises(ValueError, match="image_size must be >= 1"):
        evaluate("random", "PressButton", episodes=1, image_size=0)
    report = evaluate("random", "PressButton", episodes=1, max_episode_steps=2, out=tmp_path)
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert report["image_size"] == saved["image_size"] == 128  # the default, resolved
    small = evaluate("random", "PressButton", episodes=1, max_episode_steps=2, image_size=32)
    assert small["image_size"] == small["protocol"]["image_size"] == 32
    assert small["protocol"]["episodes"] == 1 and small["protocol"]["max_episode_steps"] == 2
