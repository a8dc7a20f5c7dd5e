"""collect(): scripted demos into the v3.0 layout, round trip, resume, kill -9, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _data_fakes import FAKE_INSTRUCTION, FakeContactEnv, fake_env_factory, rollout

from fdvla_gym import spec
from fdvla_gym.data import DatasetError, DemoDataset, LeRobotV3Dataset, collect, load_stats
from fdvla_gym.data.collect import resolve_task

HERE = Path(__file__).parent


def _collect(out, episodes, **kw):
    kw.setdefault("env_factory", fake_env_factory())
    return collect("PressButton", episodes, out, image_size=16, progress=False, **kw)


def test_two_episode_collection_layout_and_round_trip(tmp_path):
    out = tmp_path / "press"
    report = _collect(out, 2, seed_start=1)
    # seeds 1 (ok), 2 (the fake expert fails seeds % 3 == 2), 3 (ok)
    assert report["saved_seeds"] == [1, 3] and report["rejected_seeds"] == [2]
    assert report["episodes_saved"] == 2 and report["rejected"] == 1 and report["complete"]
    assert report["frames_saved"] == (5 + 1) + (5 + 3)
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
    ]
    info = json.loads((out / "meta/info.json").read_text())
    assert info["fps"] == spec.CONTROL_HZ and info["robot_type"] == "ur5e"
    assert info["total_episodes"] == 2 and info["total_frames"] == 14 and info["total_tasks"] == 1
    assert info["fdvla_gym"]["next_seed"] == 4
    assert info["fdvla_gym"]["env_id"] == "fdvla_gym/PressButton-v1"
    feats = info["features"]
    assert feats["observation.force"]["shape"] == [4, 6]
    assert feats["observation.force_true"]["shape"] == [4, 6]
    assert feats["observation.images.wrist"]["shape"] == [16, 16, 3]
    assert "observation.point_cloud" not in feats
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["seed"] for e in eps] == [1, 3]
    assert [e["tasks"] for e in eps] == [[FAKE_INSTRUCTION]] * 2

    # Round trip: what the env produced, frame for frame (obs before action t, action t).
    ds = LeRobotV3Dataset(out)
    env = FakeContactEnv(image_size=16)
    for ep, seed in enumerate((1, 3)):
        frames, ok = rollout(env, seed)
        assert ok
        got = ds.get_episode(ep)
        assert len(got["frame_index"]) == len(frames)
        for t, fr in enumerate(frames):
            for cam in spec.CAMERA_NAMES:
                np.testing.assert_array_equal(
                    got[f"observation.images.{cam}"][t], fr["obs"]["images"][cam]
                )
            np.testing.assert_array_equal(got["observation.state"][t], fr["obs"]["state"])
            np.testing.assert_array_equal(got["observation.force"][t], fr["obs"]["force"])
            np.testing.assert_array_equal(
                got["observation.force_true"][t], fr["info"]["force_true"]
            )
            np.testing.assert_array_equal(got["action"][t], fr["action"])
        assert got["task"] == [FAKE_INSTRUCTION] * len(frames)
    stats = load_stats(out)
    st = ds.column("observation.state").astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], st.mean(0), rtol=1e-12)
    np.testing.assert_array_equal(stats["action"]["max"], ds.column("action").max(0))
    assert DemoDataset(out, chunk_size=10)[0]["action"].shape == (10, 7)


def test_resume_continues_seeds_without_duplicates(tmp_path):
    out = tmp_path / "d"
    r1 = _collect(out, 2)
    assert r1["saved_seeds"] == [0, 1]
    r2 = _collect(out, 4)
    assert r2["episodes_before"] == 2 and r2["saved_seeds"] == [3, 4]  # seed 2 fails
    assert r2["rejected_seeds"] == [2] and r2["episodes_total"] == 4
    r3 = _collect(out, 3)  # already has more than asked: nothing to do
    assert r3["episodes_saved"] == 0 and r3["attempts"] == 0 and r3["complete"]
    ds = LeRobotV3Dataset(out)
    assert list(ds.episodes["seed"]) == [0, 1, 3, 4]
    assert ds.column("index").tolist() == list(range(len(ds)))
    with pytest.raises(DatasetError, match="appearance='default'"):
        _collect(out, 6, appearance="novel_background")


def test_max_attempts_stops_and_reports(tmp_path):
    report = _collect(tmp_path / "d", 5, seed_start=2, max_attempts=2)
    assert report["attempts"] == 2 and report["saved_seeds"] == [3]
    assert not report["complete"] and report["success_rate"] == 0.5


def test_point_cloud_mode(tmp_path):
    out = tmp_path / "pc"
    _collect(out, 1, obs_mode="pointcloud", force_sensor="none")
    ds = LeRobotV3Dataset(out)
    assert ds.features["observation.point_cloud"]["shape"] == [8, 3]
    assert "observation.force" not in ds.features
    s = DemoDataset(out, include_point_cloud=True)[0]
    assert s["observation.point_cloud"].shape == (8, 3) and "observation.force" not in s


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["kill-9", "ctrl-c"])
def test_interrupt_mid_episode_keeps_finished_episodes_and_resumes(tmp_path, sig):
    out, marker = tmp_path / "killed", tmp_path / "paused"
    # seeds 0, 1 saved, 2 rejected, then the env pauses in step 3 of seed 3's episode
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "_collect_script.py"), str(out), "6", "3", "3", str(marker)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            if proc.poll() is not None:
                pytest.fail(f"collection exited early: {proc.stdout.read().decode()}")
            if time.monotonic() > deadline:
                pytest.fail("collection never reached the pause")
            time.sleep(0.05)
        os.kill(proc.pid, sig)
        rc = proc.wait(timeout=30)
        log = proc.stdout.read().decode()
        assert rc == -sig, log
        if sig == signal.SIGINT:
            assert "KeyboardInterrupt" in log
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    ds = LeRobotV3Dataset(out)
    assert ds.total_episodes == 2 and list(ds.episodes["seed"]) == [0, 1]
    assert len(ds) == 5 + 6
    env = FakeContactEnv(image_size=16)
    frames, _ = rollout(env, 1)
    got = ds.get_episode(1)
    np.testing.assert_array_equal(got["action"], np.stack([f["action"] for f in frames]))
    assert ds.info["fdvla_gym"]["next_seed"] == 3  # seed 2 was tried and rejected
    # resume: continues at seed 3 and appends without duplicates
    report = _collect(out, 4)
    assert report["episodes_before"] == 2 and report["saved_seeds"] == [3, 4]
    ds = LeRobotV3Dataset(out)
    assert list(ds.episodes["seed"]) == [0, 1, 3, 4]
    assert list(ds.episodes["episode_index"]) == [0, 1, 2, 3]
    assert ds.column("index").tolist() == list(range(len(ds)))
    assert load_stats(out)["action"]["count"][0] == len(ds)


def test_task_names():
    assert resolve_task("InsertPlug") == ("InsertPlug", "fdvla_gym/InsertPlug-v1")
    assert resolve_task("insert_plug")[0] == "InsertPlug"
    assert resolve_task("clean_whiteboard")[0] == "CleanWhiteboard"
    assert resolve_task("fdvla_gym/PressButton-v1")[1] == "fdvla_gym/PressButton-v1"
    with pytest.raises(ValueError, match="InsertPlug, CleanWhiteboard, PressButton"):
        resolve_task("OpenDoor")


def test_bad_inputs_fail_before_any_work(tmp_path):
    def no_env(*a, **k):
        raise AssertionError("the env must not be built")

    with pytest.raises(ValueError, match="unknown task 'OpenDoor'"):
        collect("OpenDoor", 1, tmp_path / "x", env_factory=no_env)
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(PermissionError, match="not writable"):
        collect("PressButton", 1, blocker / "sub", env_factory=no_env)
    with pytest.raises(NotADirectoryError, match="not a directory"):
        collect("PressButton", 1, blocker, env_factory=no_env)
    if os.geteuid() != 0:  # root can write anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(PermissionError, match="not writable"):
            collect("PressButton", 1, ro, env_factory=no_env)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "a.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        collect("PressButton", 1, other, env_factory=no_env)
    assert (other / "a.txt").read_text() == "keep me"
    with pytest.raises(ValueError, match="episodes"):
        collect("PressButton", -1, tmp_path / "y", env_factory=no_env)


def test_real_env_collection(tmp_path):
    """Against the real env (skipped only while fdvla_gym.envs.env does not exist yet)."""
    pytest.importorskip("fdvla_gym.envs.env", exc_type=ImportError)
    out = tmp_path / "real"
    report = collect("PressButton", 1, out, seed_start=0, image_size=32, progress=False)
    assert report["episodes_total"] == 1, report
    ds = LeRobotV3Dataset(out)
    assert ds.total_episodes == 1 and len(ds) == report["frames_saved"] > 0
    feats = ds.features
    assert feats["observation.images.main"]["shape"] == [32, 32, 3]
    assert feats["observation.state"]["shape"] == [spec.STATE_DIM]
    assert feats["action"]["shape"] == [spec.ACTION_DIM]
    assert feats["observation.force"]["shape"][1] == 6
    sample = DemoDataset(out, chunk_size=8)[0]
    assert sample["action"].shape == (8, spec.ACTION_DIM)
    assert isinstance(sample["task"], str) and sample["task"]
    # the recorded frames are the env's own: replaying the seed reproduces them
    import gymnasium as gym

    env = gym.make("fdvla_gym/PressButton-v1", obs_mode="rgb", image_size=32)
    try:
        obs, _ = env.reset(seed=report["saved_seeds"][0])
        first = ds[0]
        np.testing.assert_array_equal(first["observation.images.main"], obs["images"]["main"])
        np.testing.assert_array_equal(first["observation.state"], obs["state"])
    finally:
        env.close()
