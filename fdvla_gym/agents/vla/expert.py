"""The action expert: a small transformer over the action chunk that reads the VLM per layer.

Expert layer i is paired with VLM layer i and is one of:

``"joint"``  self-attention of pi0 / SmolVLA: the suffix queries attend, in one softmax, the VLM
             layer's prefix keys/values and the suffix's own keys/values (expert weights for the
             suffix tokens). pi0-style uses it in every layer.
``"cross"``  cross-attention of SmolVLA: the suffix queries attend only the VLM layer's prefix
             keys/values, re-projected by the expert's own k/v projections.

SmolVLA family: layer i is "joint" when ``i % self_attn_every_n_layers == 0``, else "cross".
The same head count and head size as the VLM keep the joint attention shapes compatible.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fdvla_gym.agents.vla.backbone import attention, rope
from fdvla_gym.agents.vla.config import VLAConfig


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.gate = nn.Linear(dim, hidden, bias=False)
        self.up = nn.Linear(dim, hidden, bias=False)
        self.down = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down(F.silu(self.gate(x)) * self.up(x))


class ExpertLayer(nn.Module):
    def __init__(self, cfg: VLAConfig, kind: str) -> None:
        super().__init__()
        if kind not in ("joint", "cross"):
            raise ValueError(f"expert layer kind must be 'joint' or 'cross', got {kind!r}")
        self.kind = kind
        w, h, hkv, hd = cfg.expert_width, cfg.vlm_heads, cfg.vlm_kv_heads, cfg.vlm_head_dim
        self.head_dim = hd
        self.norm1 = RMSNorm(w)
        self.q_proj = nn.Linear(w, h * hd, bias=False)
        kv_in = w if kind == "joint" else hkv * hd  # cross: re-project the VLM's keys/values
        self.k_proj = nn.Linear(kv_in, hkv * hd, bias=False)
        self.v_proj = nn.Linear(kv_in, hkv * hd, bias=False)
        self.o_proj = nn.Linear(h * hd, w, bias=False)
        self.norm2 = RMSNorm(w)
        self.mlp = SwiGLU(w, cfg.expert_intermediate)

    def forward(
        self,
        x: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        prefix_kv: tuple[torch.Tensor, torch.Tensor],
        mask: torch.Tensor,
    ) -> torch.Tensor:
        """x: (B, Ls, W); prefix_kv: VLM layer's (k, v) (B, Hkv, Lp, hd); mask: (B, Ls, Lp + Ls) bool."""
        b, ls = x.shape[:2]
        y = self.norm1(x)
        q = self.q_proj(y).view(b, ls, -1, self.head_dim).transpose(1, 2)
        pk, pv = prefix_kv
        lp = pk.shape[2]
        if self.kind == "joint":
            q = rope(q, cos, sin)
            k = self.k_proj(y).view(b, ls, -1, self.head_dim).transpose(1, 2)
            v = self.v_proj(y).view(b, ls, -1, self.head_dim).transpose(1, 2)
            k = torch.cat([pk, rope(k, cos, sin)], dim=2)
            v = torch.cat([pv, v], dim=2)
            out = attention(q, k, v, mask)
        else:
            flat_k = pk.transpose(1, 2).reshape(b, lp, -1)
            flat_v = pv.transpose(1, 2).reshape(b, lp, -1)
            k = self.k_proj(flat_k).view(b, lp, -1, self.head_dim).transpose(1, 2)
            v = self.v_proj(flat_v).view(b, lp, -1, self.head_dim).transpose(1, 2)
            out = attention(q, k, v, mask[:, :, :lp])
        x = x + self.o_proj(out)
        return x + self.mlp(self.norm2(x))


class ActionExpert(nn.Module):
    """Stack of expert layers; ``forward(x (B, Ls, W), positions (B, Ls), prefix_kvs, mask)``."""

    def __init__(self, cfg: VLAConfig) -> None:
        super().__init__()
        n = cfg.expert_layers
        every = cfg.self_attn_every_n_layers
        if cfg.family == "pi0":
            kinds = ["joint"] * n
        else:
            kinds = ["joint" if every > 0 and i % every == 0 else "cross" for i in range(n)]
        self.kinds = kinds
        self.layers = nn.ModuleList(ExpertLayer(cfg, k) for k in kinds)
        self.norm = RMSNorm(cfg.expert_width)
        hd = cfg.vlm_head_dim
        inv = 1.0 / (cfg.rope_theta ** (torch.arange(0, hd, 2, dtype=torch.float32) / hd))
        self.register_buffer("inv_freq", inv, persistent=False)

    def rotary(
        self, position_ids: torch.Tensor, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        freqs = position_ids[..., None].float() * self.inv_freq
        emb = torch.cat([freqs, freqs], dim=-1)
        return emb.cos().to(dtype), emb.sin().to(dtype)

    def forward(
        self,
        x: torch.Tensor,
        position_ids: torch.Tensor,
        prefix_kvs: list[tuple[torch.Tensor, torch.Tensor]],
        mask: torch.Tensor,
    ) -> torch.Tensor:
        cos, sin = self.rotary(position_ids, x.dtype)
        for layer, kv in zip(self.layers, prefix_kvs, strict=True):
            x = layer(x, cos, sin, kv, mask)
        return self.norm(x)
