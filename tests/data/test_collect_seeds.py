"""Demonstration seeds stay below the evaluation seeds; a bad seed creates nothing."""

from __future__ import annotations

import pytest

from fdvla_gym.data.collect import collect
from fdvla_gym.rollout import DEMO_SEED_LIMIT


@pytest.mark.parametrize("seed_start", [-1, DEMO_SEED_LIMIT, DEMO_SEED_LIMIT + 5, 1.5])
def test_collect_refuses_seeds_outside_the_demo_range(tmp_path, seed_start):
    out = tmp_path / "demos"
    with pytest.raises(ValueError, match="seed_start"):
        collect("PressButton", 1, out, seed_start=seed_start, obs_mode="state", progress=False)
    assert not out.exists()


def test_collect_never_tries_an_evaluation_seed(tmp_path):
    report = collect("PressButton", 3, tmp_path / "demos", seed_start=DEMO_SEED_LIMIT - 1,
                     image_size=32, progress=False)  # fmt: skip
    assert report["attempts"] == 1  # only the one seed below the limit was tried
    assert all(s < DEMO_SEED_LIMIT for s in report["saved_seeds"] + report["rejected_seeds"])
