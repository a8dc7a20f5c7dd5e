"""Paper-scale configs build offline (on the meta device: no memory, no download) with the right sizes."""

import pytest
import torch

from fdvla_gym.agents.vla import VLAModel, make_config


def build_meta(name):
    cfg = make_config(name, preset="paper")
    with torch.device("meta"):
        model = VLAModel(cfg)
    return cfg, model


def test_smolvla_paper_scale_facts():
    cfg, model = build_meta("smolvla")
    from transformers import SmolVLMModel

    assert isinstance(model.backbone.vlm, SmolVLMModel)
    assert cfg.vlm_hidden == 960 and cfg.vlm_total_layers == 32
    assert len(model.backbone.layers) == 16  # first 16 of 32 text layers kept
    assert cfg.image_size == 512 and cfg.tokens_per_image == 64  # (512/16)^2 / 4^2
    assert cfg.expert_width == 720 and len(model.expert.layers) == 16  # 0.75 x 960, as many layers
    assert model.expert.kinds[:4] == ["joint", "cross", "joint", "cross"]  # every 2nd self-attn
    assert cfg.chunk_size == 50 and cfg.num_steps == 10
    counts = model.parameter_counts()
    assert 3.5e8 < counts["total"] < 5.0e8  # SmolVLM2-500M truncated to 16 layers + expert
    assert counts["trainable"] < 0.3 * counts["total"]  # VLM + vision frozen
    # the connector maps 64 tokens per 512x512 image into the text hidden size
    patches = torch.empty(2, (512 // 16) ** 2, 768, device="meta")  # SigLIP output for 2 images
    assert model.backbone.vlm.connector(patches).shape == (2, 64, 960)


def test_fdvla_paper_fdm_overhead_under_3_percent():
    _, base = build_meta("smolvla")
    _, fd = build_meta("fdvla")
    c_base, c_fd = base.parameter_counts(), fd.parameter_counts()
    assert c_fd["fdm"] > 0
    assert c_fd["total"] - c_base["total"] == c_fd["fdm"]
    assert c_fd["fdm"] / c_base["total"] <= 0.03


@pytest.mark.parametrize("name", ["pi0", "pi0_force"])
def test_pi0_paper_scale_facts(name):
    cfg, model = build_meta(name)
    from transformers import PaliGemmaModel

    assert isinstance(model.backbone.vlm, PaliGemmaModel)
    assert cfg.vlm_hidden == 2048 and len(model.backbone.layers) == 18
    assert cfg.tokens_per_image == 256 and cfg.image_size == 224
    assert all(k == "joint" for k in model.expert.kinds) and len(model.expert.layers) == 18
    counts = model.parameter_counts()
    assert 2.9e9 < counts["total"] < 3.6e9  # PaliGemma-3B + ~300M expert
    assert 2.5e8 < counts["expert"] < 4.0e8
