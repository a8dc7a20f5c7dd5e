"""The frozen VLM backbone: transformers' SmolVLM (SmolVLA family) or PaliGemma (pi0 family).

The text decoder is run here layer by layer (not through ``model.forward``) so that a custom 4-D
attention mask can be applied and each layer's keys/values can be handed to the action expert,
as LeRobot's SmolVLA does. Only the first ``vlm_layers`` text layers are kept.

Weights: ``pretrained_path`` loads a real local checkpoint with ``from_pretrained``; otherwise
the architecture is built from a config with random weights (no download ever happens).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from fdvla_gym.agents.vla.config import VLAConfig
from fdvla_gym.agents.vla.keypoints import KeypointEncoder


def hf_config(cfg: VLAConfig, n_text_layers: int | None = None) -> Any:
    """The transformers config (SmolVLMConfig / PaliGemmaConfig) for ``cfg``'s architecture."""
    n_text_layers = n_text_layers or cfg.vlm_layers
    text = dict(
        hidden_size=cfg.vlm_hidden,
        intermediate_size=cfg.vlm_intermediate,
        num_hidden_layers=n_text_layers,
        num_attention_heads=cfg.vlm_heads,
        num_key_value_heads=cfg.vlm_kv_heads,
        head_dim=cfg.vlm_head_dim,
        vocab_size=cfg.vocab_size,
        rope_theta=cfg.rope_theta,
        max_position_embeddings=8192,
    )
    vision = dict(
        hidden_size=cfg.vision_hidden,
        intermediate_size=cfg.vision_intermediate,
        num_hidden_layers=cfg.vision_layers,
        num_attention_heads=cfg.vision_heads,
        image_size=cfg.image_size,
        patch_size=cfg.patch_size,
    )
    if cfg.family == "smolvla":
        from transformers import SmolVLMConfig

        return SmolVLMConfig(
            text_config=dict(
                model_type="llama", rms_norm_eps=1e-5, tie_word_embeddings=False, **text
            ),
            vision_config=vision,
            scale_factor=cfg.scale_factor,
        )
    from transformers import PaliGemmaConfig

    return PaliGemmaConfig(
        text_config=dict(model_type="gemma", rms_norm_eps=1e-6, **text),
        vision_config=dict(model_type="siglip_vision_model", vision_use_head=False, **vision),
        projection_dim=cfg.vlm_hidden,
        hidden_size=cfg.vlm_hidden,
        vocab_size=cfg.vocab_size,
    )


class ConvStem(nn.Sequential):
    """A convolutional patch embedding: (N, 3, H, W) -> (N, hidden, H/p, W/p), as SigLIP's
    stride-``p`` conv. log2(p) 3x3 stride-2 convs (widths doubling up to hidden, at least 8)
    with GELU, then a 1x1 projection (Xiao et al. 2021's stem for ViTs on small data)."""

    def __init__(self, hidden: int, patch_size: int) -> None:
        layers: list[nn.Module] = []
        n = int(math.log2(patch_size))
        c_in = 3
        for i in range(n):
            c_out = max(8, hidden // 2 ** (n - 1 - i))
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GELU()]
            c_in = c_out
        layers.append(nn.Conv2d(c_in, hidden, 1))
        super().__init__(*layers)

    @property
    def weight(self) -> torch.Tensor:
        """The projection's weight: SigLIP's embeddings read ``patch_embedding.weight.dtype``."""
        return self[-1].weight


def rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x: (B, H, L, hd); cos/sin: (B, L, hd)."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    x1, x2 = x[..., : x.shape[-1] // 2], x[..., x.shape[-1] // 2 :]
    return x * cos + torch.cat((-x2, x1), dim=-1) * sin


def attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None
) -> torch.Tensor:
    """Grouped-query attention. q: (B, H, Lq, hd); k, v: (B, Hkv, Lk, hd); mask: (B, Lq, Lk) bool.

    Returns (B, Lq, H*hd).
    """
    rep = q.shape[1] // k.shape[1]
    if rep > 1:
        k = k.repeat_interleave(rep, dim=1)
        v = v.repeat_interleave(rep, dim=1)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=None if mask is None else mask[:, None])
    return out.transpose(1, 2).reshape(q.shape[0], q.shape[2], -1)


class VLMBackbone(nn.Module):
    """SmolVLM / PaliGemma pieces the policy needs, with a layer-by-layer text decoder.

    Attributes: ``hidden`` (D), ``n_heads``, ``n_kv_heads``, ``head_dim``, ``layers`` (kept
    decoder layers), ``vlm`` (the transformers base model, for ``save_pretrained``).
    """

    def __init__(self, cfg: VLAConfig, load_pretrained: bool = True) -> None:
        super().__init__()
        self.family = cfg.family
        if cfg.pretrained_path and load_pretrained:
            if cfg.family == "smolvla":
                from transformers import SmolVLMForConditionalGeneration as Cls
            else:
                from transformers import PaliGemmaForConditionalGeneration as Cls
            full = Cls.from_pretrained(
                cfg.pretrained_path, dtype=torch.float32, local_files_only=True
            )
            vlm = full.model
            del full
        else:
            if cfg.family == "smolvla":
                from transformers import SmolVLMModel as Cls
            else:
                from transformers import PaliGemmaModel as Cls
            vlm = Cls(hf_config(cfg))
        if cfg.family == "smolvla":
            text = vlm.text_model
        else:
            text = vlm.language_model
        if cfg.vision_stem == "conv":
            tower = vlm.vision_model if cfg.family == "smolvla" else vlm.vision_tower
            vision = getattr(tower, "vision_model", tower)  # older transformers nest it
            vision.embeddings.patch_embedding = ConvStem(cfg.vision_hidden, cfg.patch_size)
        # the keypoint token per image (cfg.keypoints), beside the tower's tokens
        self.keypoints = KeypointEncoder(cfg.keypoints, cfg.vlm_hidden) if cfg.keypoints else None
        text.layers = text.layers[: cfg.vlm_layers]
        text.config.num_hidden_layers = cfg.vlm_layers
        self.vlm = vlm
        self.hidden = cfg.vlm_hidden
        self.n_heads = cfg.vlm_heads
        self.n_kv_heads = cfg.vlm_kv_heads
        self.head_dim = cfg.vlm_head_dim
        self.embed_scale = math.sqrt(cfg.vlm_hidden)

    # ----------------------------------------------------------------- parts
    @property
    def text(self) -> nn.Module:
        return self.vlm.text_model if self.family == "smolvla" else self.vlm.language_model

    @property
    def layers(self) -> nn.ModuleList:
        return self.text.layers

    def embed_images(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, N_cam, 3, H, W) in [-1, 1] -> image tokens (B, N_cam*T_img, D), scaled by
        sqrt(D); with ``keypoints`` each image's T_img ends with its keypoint token."""
        b, n = images.shape[:2]
        flat = images.reshape(b * n, *images.shape[2:]).to(self.vlm.dtype)
        if self.family == "smolvla":
            hs = self.vlm.vision_model(pixel_values=flat).last_hidden_state
            feats = self.vlm.connector(hs)
        else:
            hs = self.vlm.vision_tower(pixel_values=flat).last_hidden_state
            feats = self.vlm.multi_modal_projector(hs)
        if self.keypoints is not None:  # each image's tokens, then its keypoint token
            feats = torch.cat([feats, self.keypoints(flat)], dim=1)
        return feats.reshape(b, -1, feats.shape[-1]) * self.embed_scale

    def embed_language(self, ids: torch.Tensor) -> torch.Tensor:
        """ids: (B, L) int64 -> (B, L, D), scaled by sqrt(D) (raw embedding table, no model-side scale)."""
        return F.embedding(ids, self.text.embed_tokens.weight) * self.embed_scale

    def rotary(
        self, x: torch.Tensor, position_ids: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """position_ids: (B, L) -> cos, sin: (B, L, head_dim)."""
        return self.text.rotary_emb(x, position_ids)

    def qkv(
        self, i: int, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Layer ``i``'s rotated q (B, H, L, hd), k, v (B, Hkv, L, hd) for hidden states h (B, L, D)."""
        layer = self.layers[i]
        x = layer.input_layernorm(h)
        b, n = x.shape[:2]
        att = layer.self_attn
        q = att.q_proj(x).view(b, n, -1, self.head_dim).transpose(1, 2)
        k = att.k_proj(x).view(b, n, -1, self.head_dim).transpose(1, 2)
        v = att.v_proj(x).view(b, n, -1, self.head_dim).transpose(1, 2)
        return rope(q, cos, sin), rope(k, cos, sin), v

    def finish(self, i: int, h: torch.Tensor, att_out: torch.Tensor) -> torch.Tensor:
        """Residual + MLP of layer ``i``: h (B, L, D), att_out (B, L, H*hd) -> (B, L, D)."""
        layer = self.layers[i]
        h = h + layer.self_attn.o_proj(att_out)
        return h + layer.mlp(layer.post_attention_layernorm(h))

    def forward_layers(
        self,
        h: torch.Tensor,
        position_ids: torch.Tensor,
        mask: torch.Tensor,
        return_hidden: bool = False,
    ) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], list[torch.Tensor]]:
        """Run the kept layers over the whole prefix with a 4-D mask.

        h: (B, L, D); position_ids: (B, L); mask: (B, L, L) bool (True = may attend).
        Returns per-layer (k, v) each (B, Hkv, L, hd), and per-layer input hidden states when
        ``return_hidden`` (the last layer's MLP is skipped unless hidden states are asked for:
        the expert only needs keys/values).
        """
        cos, sin = self.rotary(h, position_ids)
        kvs, hidden = [], []
        n = len(self.layers)
        for i in range(n):
            if return_hidden:
                hidden.append(h)
            q, k, v = self.qkv(i, h, cos, sin)
            kvs.append((k, v))
            if i < n - 1 or return_hidden:
                h = self.finish(i, h, attention(q, k, v, mask))
        if return_hidden:
            hidden.append(h)
        return kvs, hidden

    def forward_layers_with_cache(
        self,
        h: torch.Tensor,
        position_ids: torch.Tensor,
        mask: torch.Tensor,
        past: list[tuple[torch.Tensor, torch.Tensor]],
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Run new tokens h (B, Lc, D) attending to cached past (k, v) plus themselves.

        mask: (B, Lc, Lp + Lc) bool. Returns per-layer (k, v) over past + new tokens.
        """
        cos, sin = self.rotary(h, position_ids)
        kvs = []
        n = len(self.layers)
        for i in range(n):
            q, k, v = self.qkv(i, h, cos, sin)
            k = torch.cat([past[i][0], k], dim=2)
            v = torch.cat([past[i][1], v], dim=2)
            kvs.append((k, v))
            if i < n - 1:
                h = self.finish(i, h, attention(q, k, v, mask))
        return kvs
