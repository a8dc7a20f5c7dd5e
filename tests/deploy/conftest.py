"""Shared fixtures for the deploy tests: a saved tiny agent, servers on free loopback ports,
and a kinematic test robot that records everything it is sent."""

from __future__ import annotations

import pytest
from _deploy_helpers import KinematicRobot

from fdvla_gym import spec


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> str:
    """A tiny smolvla (random weights, seeded) saved once; its action stats keep actions small
    (std 0.1) so an episode stays well inside the default safety limits."""
    import torch

    from fdvla_gym import agents

    torch.manual_seed(0)
    agent = agents.make("smolvla", preset="tiny")
    stats = {
        spec.ACTION_FEATURE: {
            "mean": [0.0] * spec.ACTION_DIM,
            "std": [0.1] * spec.ACTION_DIM,
            "min": [-1.0] * spec.ACTION_DIM,
            "max": [1.0] * spec.ACTION_DIM,
        }
    }
    agent.set_stats(stats)
    out = tmp_path_factory.mktemp("ckpt") / "tiny_smolvla"
    agent.save(out)
    return str(out)


@pytest.fixture
def kinematic_robot() -> KinematicRobot:
    return KinematicRobot()
