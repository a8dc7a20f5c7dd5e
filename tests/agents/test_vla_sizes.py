"""Model sizes in proportion: pi0 / SmolVLA near the paper's 8x at the cpu preset; FDM ~2 %."""

import pytest
import torch

from fdvla_gym.agents.vla import VLAModel, make_config
from fdvla_gym.agents.vla.fdm import ForceDistillationModule
from fdvla_gym.train import PRESETS, agent_kwargs


def total(name, **kw):
    with torch.device("meta"):  # no memory, no init cost
        return VLAModel(make_config(name, **kw)).parameter_counts()


def cpu_kwargs(name):
    return agent_kwargs(name, PRESETS["cpu"])


def test_cpu_pi0_to_smolvla_ratio_is_the_papers():
    paper = total("pi0", preset="paper")["total"] / total("smolvla", preset="paper")["total"]
    cpu = (
        total("pi0", **cpu_kwargs("pi0"))["total"]
        / total("smolvla", **cpu_kwargs("smolvla"))["total"]
    )
    assert 7.5 < paper < 8.5  # PaliGemma-3B + expert vs SmolVLM2-500M (16 layers) + expert
    assert 0.8 * paper < cpu <= paper, (cpu, paper)  # as close as one core's budget allows
    assert cpu_kwargs("pi0_force")["preset"] == "cpu" and cpu_kwargs("smolvla")["preset"] == "cpu"
    # SmolVLA's cpu size is its smoke size
    assert total("smolvla", preset="cpu") == total("smolvla", preset="smoke")


@pytest.mark.parametrize("kw", [{"preset": "tiny"}, {"preset": "paper"}], ids=["tiny", "paper"])
def test_fdm_share_near_the_papers(kw):
    base = total("smolvla", **kw)["total"]
    for name in ("fdvla", "fdvla_force_token"):
        counts = total(name, **kw)
        assert counts["total"] - base == counts["fdm"]
        assert 0.015 < counts["fdm"] / base < 0.04, (name, counts["fdm"] / base)  # was 0.76 tiny
    acting = total("fdvla", **kw)["fdm_inference"] / base  # without the training-only parts
    assert 0.015 < acting < 0.025, acting


def test_cpu_fdm_is_as_wide_as_the_vlm_and_only_the_fdm_agents_change():
    for name in ("fdvla", "fdvla_force_token"):
        kw = cpu_kwargs(name)
        cfg = make_config(name, **kw)
        assert cfg.fdm_dim == cfg.vlm_hidden == 64, name  # the paper's D-wide FDM
        counts = total(name, **kw)
        base = total("smolvla", **cpu_kwargs("smolvla"))["total"]
        assert counts["total"] - base == counts["fdm"]  # nothing else grows
    for name in ("smolvla", "smolvla_force", "pi0", "pi0_force"):
        assert "fdm_dim" not in cpu_kwargs(name), name  # their recipes (and cells) stay


def test_paper_fdm_keeps_the_papers_width():
    cfg = make_config("fdvla", preset="paper")
    assert cfg.fdm_dim == cfg.vlm_hidden == 960 and cfg.force_hidden == 256


def test_fdm_inner_width_shapes():
    fdm = ForceDistillationModule(dim=64, n_heads=2, ffn_mult=2, inner_dim=6)
    assert fdm.w_q.weight.shape == (6, 64) and fdm.w_o.weight.shape == (64, 6)
    assert fdm.ffn[0].weight.shape == (12, 64)
    out = fdm(torch.randn(3, 5, 64), torch.randn(3, 1, 64))
    assert out.shape == (3, 1, 64)
    with pytest.raises(ValueError, match="multiple of n_heads"):
        ForceDistillationModule(dim=64, n_heads=4, inner_dim=6)
