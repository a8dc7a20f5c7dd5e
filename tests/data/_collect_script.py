"""Run by test_data_collect: a collection with the fake env that pauses mid-episode.

usage: python _collect_script.py OUT EPISODES PAUSE_SEED PAUSE_STEP MARKER
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from _data_fakes import fake_env_factory  # noqa: E402

from fdvla_gym.data import collect  # noqa: E402

if __name__ == "__main__":
    # Ctrl-C as a terminal gives it: a child inherits an ignored SIGINT from its parent (a test
    # process that some earlier test left ignoring it), and Python then never raises
    # KeyboardInterrupt
    signal.signal(signal.SIGINT, signal.default_int_handler)
    out, episodes, seed, step, marker = sys.argv[1:6]
    factory = fake_env_factory(pause=(int(seed), int(step), marker, 60.0))
    collect("PressButton", int(episodes), out, image_size=16, progress=False, env_factory=factory)
