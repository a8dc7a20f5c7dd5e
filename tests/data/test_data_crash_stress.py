"""kill -9 at random moments of a writer that saves episodes back to back: every time, the
committed episodes are intact and the writer resumes without duplicates."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _data_fakes import synthetic_frames

from fdvla_gym.data import LeRobotV3Dataset, load_stats

HERE = Path(__file__).parent


def _episodes_committed(root: Path) -> int:
    try:
        return json.loads((root / "meta/info.json").read_text())["total_episodes"]
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.slow
def test_random_kill_9_during_saves(tmp_path):
    root = tmp_path / "ds"
    rng = random.Random(0)
    seen = 0
    for _round in range(4):
        proc = subprocess.Popen(
            [sys.executable, str(HERE / "_writer_loop_script.py"), str(root)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            deadline = time.monotonic() + 120
            while _episodes_committed(root) < seen + 2:
                if proc.poll() is not None:
                    pytest.fail(proc.stderr.read().decode())
                assert time.monotonic() < deadline
                time.sleep(0.01)
            time.sleep(rng.uniform(0, 0.2))  # somewhere inside a later save
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        ds = LeRobotV3Dataset(root)
        assert ds.total_episodes >= seen + 2
        seen = ds.total_episodes
        assert list(ds.episodes["seed"]) == list(range(seen))
        assert ds.column("index").tolist() == list(range(len(ds)))
        for ep in range(seen):
            want = synthetic_frames(3 + ep % 5, seed=ep)
            got = ds.get_episode(ep)
            np.testing.assert_array_equal(got["action"], np.stack([f["action"] for f in want]))
            np.testing.assert_array_equal(
                got["observation.images.main"],
                np.stack([f["observation.images.main"] for f in want]),
            )
        assert load_stats(root)["action"]["count"][0] == len(ds)
