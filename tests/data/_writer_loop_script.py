"""Run by test_data_crash_stress: appends synthetic episodes forever (episode k = seed k).

usage: python _writer_loop_script.py ROOT
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from _data_fakes import synthetic_frames  # noqa: E402

from fdvla_gym.data import LeRobotV3Writer, default_features  # noqa: E402

if __name__ == "__main__":
    feats = default_features(16, 4)
    w = LeRobotV3Writer.open_or_create(sys.argv[1], 20, "ur5e", feats, data_files_size_in_mb=0.01)
    while True:
        k = w.num_episodes
        for f in synthetic_frames(3 + k % 5, seed=k):
            w.add_frame(f)
        w.save_episode(extra={"seed": k})
