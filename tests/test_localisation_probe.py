"""The localisation probe replays recorded demos exactly and labels each frame with the part's offset."""

import argparse
import json

import numpy as np
import pytest

from fdvla_gym.agent_env import make_env
from fdvla_gym.data.collect import collect
from tests._scripts import load_script

lp = load_script("benchmarks/localisation_probe.py")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("loc") / "ip"
    collect("InsertPlug", 2, root, image_size=32, progress=False, noise=0.1)
    return root


def test_replay_re_renders_every_frame_at_another_size_with_the_true_offset(demos):
    frames = lp.load_frames(str(demos), 40)
    from fdvla_gym.data.reader import LeRobotV3Dataset

    ds = LeRobotV3Dataset(demos)
    assert frames["images"].shape == (ds.total_frames, 2, 40, 40, 3)
    assert frames["offsets"].shape == (ds.total_frames, 2)
    env = make_env("InsertPlug", obs_mode="state")
    env.reset(seed=0)  # episode 0's seed
    task, robot = env.unwrapped.task, env.unwrapped.robot
    start = (
        np.array([task.params["socket_x"], task.params["socket_y"]]) - robot.tcp_pose()[0][:2]
    ) * 1000
    env.close()
    np.testing.assert_allclose(frames["offsets"][0], start, atol=1e-3)
    # the episode ends over the socket (the expert seats the plug): mm, not cm
    last0 = np.flatnonzero(frames["episode"] == 0)[-1]
    assert np.linalg.norm(frames["offsets"][last0]) < 5.0 < np.linalg.norm(start)


def test_a_replay_that_leaves_the_recording_is_refused(demos):
    from fdvla_gym.data.reader import LeRobotV3Dataset

    ds = LeRobotV3Dataset(demos)
    lo, hi = ds.episode_range(0)
    actions = ds.column("complementary_info.executed_action")[lo:hi].copy()
    actions[:, 0] = -actions[:, 0]  # another trajectory than the recorded states
    env = make_env("InsertPlug", obs_mode="rgb", image_size=32)
    with pytest.raises(ValueError, match="left the recording"):
        lp.replay_episode(
            env,
            0,
            actions,
            ds.column("observation.state")[lo:hi],
            lp.target_for("InsertPlug", "part"),
        )
    env.close()


def test_probe_trains_and_reports_held_out_errors(demos, tmp_path):
    frames = lp.load_frames(str(demos), 32)
    args = argparse.Namespace(seed=0, agent="smolvla", image_size=32, test_episodes=1, steps=3,
                              batch_size=4, lr=1e-3)  # fmt: skip
    out = lp.train_probe(frames, args, {"random_shift_px": 2})
    assert out["test_frames"] == int((frames["episode"] == 1).sum())
    assert out["near_frames"] <= out["test_frames"]
    assert np.isfinite([out["rmse_mm"], out["floor_rmse_mm"], out["far_rmse_mm"]]).all()
    (tmp_path / "r.json").write_text(
        json.dumps(
            {
                "name": "r",
                "task": "InsertPlug",
                "data": "data/ip",
                "image_size": 32,
                "overrides": {},
                "steps": 3,
                **out,
            }
        )
    )
    assert "| r | InsertPlug | ip | part | 32 | – | 3 |" in lp.table(tmp_path)


def test_more_held_out_episodes_than_the_dataset_has_is_a_clear_error(demos):
    frames = lp.load_frames(str(demos), 32)
    args = argparse.Namespace(seed=0, agent="smolvla", image_size=32, test_episodes=2, steps=1,
                              batch_size=2, lr=1e-3)  # fmt: skip
    with pytest.raises(ValueError, match="--test-episodes must be 1..1 for a dataset of 2"):
        lp.train_probe(frames, args, {})


def test_nearest_mark_follows_the_ink_left_and_is_undefined_on_a_clean_board(tmp_path):
    cw = tmp_path / "cw"
    collect("CleanWhiteboard", 1, cw, image_size=32, progress=False)
    frames = lp.load_frames(str(cw), 32, "nearest_mark")
    from fdvla_gym.data.reader import LeRobotV3Dataset

    ds = LeRobotV3Dataset(cw)
    assert len(frames["offsets"]) == ds.total_frames  # the episode ends on the last mark
    env = make_env("CleanWhiteboard", obs_mode="state")
    env.reset(seed=0)
    task = env.unwrapped.task
    tcp = task.robot.tcp_pose()[0][:2]
    marks = task.mark_pos[:, :2]
    nearest = marks[np.argmin(np.linalg.norm(marks - tcp, axis=1))]
    centroid = lp.ink_centroid(task)
    np.testing.assert_allclose(centroid, marks.mean(axis=0))
    task.erased[: len(marks) // 2] = True  # half wiped: the centroid of the other half
    np.testing.assert_allclose(lp.ink_centroid(task), marks[len(marks) // 2 :].mean(axis=0))
    task.erased[:] = True
    assert (
        lp.nearest_mark(task) is None and lp.ink_centroid(task) is None
    )  # a clean board: no target, the frame is dropped
    env.close()
    np.testing.assert_allclose(frames["offsets"][0], (nearest - tcp) * 1000, atol=1e-3)
    # the expert wipes over the marks: the nearest one left is near the felt at the end
    assert np.linalg.norm(frames["offsets"][-1]) < 60.0 < np.linalg.norm(frames["offsets"][0])
    with pytest.raises(ValueError, match="CleanWhiteboard's"):
        lp.target_for("InsertPlug", "nearest_mark")


def test_a_trained_towers_probe_learns_only_the_read_out(demos, tmp_path):
    import torch

    from fdvla_gym.agent_env import build_agent
    from fdvla_gym.train import train_agent

    run = tmp_path / "run"
    train_agent("smolvla", demos, preset="smoke", out_dir=run, progress=False)
    model, _ = lp.build_probe("smolvla", 32, {}, str(run))
    trained = build_agent(str(run)).model.backbone.state_dict()
    for k, v in model.backbone.state_dict().items():  # the policy's tower, as trained
        torch.testing.assert_close(v, trained[k])
    assert not any(p.requires_grad for p in model.backbone.parameters())
    head = [model.query, *model.pool.parameters(), *model.head.parameters()]
    assert all(p.requires_grad for p in head)
    frames = lp.load_frames(str(demos), 32)
    args = argparse.Namespace(seed=0, agent="smolvla", image_size=32, test_episodes=1, steps=3,
                              batch_size=4, lr=1e-2, tower_from=str(run))  # fmt: skip
    out = lp.train_probe(frames, args, {})
    assert out["trainable_parameters"] == sum(p.numel() for p in head) < out["parameters"]
    with pytest.raises(ValueError, match="image-size 40"):
        lp.build_probe("smolvla", 40, {}, str(run))
