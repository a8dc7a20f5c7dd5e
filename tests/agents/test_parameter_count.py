"""``parameter_count``: total / trainable for every agent, the FDM's own count for FDM agents."""

import pytest
import torch

from fdvla_gym.agents import make
from fdvla_gym.agents.base import parameter_count


def _numel(module: torch.nn.Module, trainable: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable)


@pytest.mark.parametrize("name", ["smolvla", "pi0_force"])
def test_vla_counts_match_the_network(name):
    agent = make(name, preset="tiny")
    counts = parameter_count(agent)
    assert set(counts) == {"total", "trainable"}
    assert counts["total"] == _numel(agent.core) > 0
    agent.core.backbone.requires_grad_(False)
    assert parameter_count(agent)["trainable"] == _numel(agent.core, trainable=True)
    assert parameter_count(agent)["trainable"] < counts["total"]


@pytest.mark.parametrize("name", ["fdvla", "fdvla_force_token"])
def test_fdm_agents_report_what_the_fdm_adds(name):
    base = parameter_count(make("smolvla", preset="tiny"))
    counts = parameter_count(make(name, preset="tiny"))
    assert counts["fdm"] == counts["total"] - base["total"] > 0
    assert 0 < counts["fdm_inference"] < counts["fdm"]  # the decoder is training-only


def test_dp3_counts_its_network_once_not_the_ema_copy():
    agent = make("dp3")
    assert agent.ema is not None
    counts = parameter_count(agent)
    assert counts["total"] == _numel(agent.model) > 0
    assert counts["trainable"] == counts["total"]


def test_agents_without_a_network_have_zero():
    import gymnasium as gym

    import fdvla_gym  # noqa: F401  (registers the envs)

    env = gym.make("fdvla_gym/PressButton-v1")
    try:
        assert parameter_count(make("scripted", env=env)) == {"total": 0, "trainable": 0}
    finally:
        env.close()
    assert parameter_count(make("random")) == {"total": 0, "trainable": 0}
