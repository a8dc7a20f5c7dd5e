"""Force Distillation Module (paper, section "Force Distillation Module") and the force encoders.

Prediction branch (used at inference, no sensor): a learnable query p (1 x D), context
C = [p, f_V, f_S], single-query multi-head attention with p as the only query, and
f_pF = FFN(LN(concat_heads(Z) W_O + p)).

Actual-force branch (training only for ``fdvla``): f_aF = MLP(force window). The distillation
target is ``stop_gradient(f_aF)``; the force encoder is kept informative by a small decoder that
reconstructs the force window from f_aF (reconstruction loss), so the target cannot collapse to a
constant (its batch variance is reported as ``target_var``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class ForceEncoder(nn.Module):
    """force: (B, W, 6) normalised wrench window -> one token (B, 1, D)."""

    def __init__(self, window: int, force_dim: int, hidden: int, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Flatten(1), nn.Linear(window * force_dim, hidden), nn.SiLU(), nn.Linear(hidden, dim)
        )

    def forward(self, force: torch.Tensor) -> torch.Tensor:
        return self.net(force)[:, None]


class ForceDecoder(nn.Module):
    """token: (B, 1, D) -> reconstructed force window (B, W, 6) (training-only auxiliary head)."""

    def __init__(self, window: int, force_dim: int, hidden: int, dim: int) -> None:
        super().__init__()
        self.window, self.force_dim = window, force_dim
        self.net = nn.Sequential(
            nn.Linear(dim, hidden), nn.SiLU(), nn.Linear(hidden, window * force_dim)
        )

    def forward(self, token: torch.Tensor) -> torch.Tensor:
        return self.net(token[:, 0]).view(-1, self.window, self.force_dim)


class ForceDistillationModule(nn.Module):
    """Single-query multi-head attention over C = [p, f_V, f_S] -> predicted force token.

    ``forward(f_v (B, N_v, D), f_s (B, N_s, D), query=None) -> f_pF (B, 1, D)``. With ``query``
    (B, 1, D) given (ablation "FDM w/ force token") it replaces the learnable p.

    ``inner_dim`` (default D, the paper's module) is the width of the attention (W_Q, W_K, W_V:
    D -> inner, W_O: inner -> D, ``n_heads`` heads of inner / n_heads) and of the FFN's hidden
    layer (``ffn_mult * inner``); a small model uses inner < D so that the module's share of
    the parameters stays near the paper's (see ``VLAConfig.fdm_dim``).
    """

    def __init__(
        self, dim: int, n_heads: int, ffn_mult: int = 2, inner_dim: int | None = None
    ) -> None:
        super().__init__()
        inner = dim if inner_dim is None else inner_dim
        if inner <= 0 or inner % n_heads:
            raise ValueError(f"FDM width {inner} must be a positive multiple of n_heads {n_heads}")
        self.dim, self.inner_dim, self.n_heads = dim, inner, n_heads
        self.head_dim = inner // n_heads
        self.query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)  # p
        # The prefix tokens are scaled by sqrt(D) for the VLM; normalise the context before W_K/W_V.
        self.ctx_norm = nn.LayerNorm(dim)
        self.w_q = nn.Linear(dim, inner)
        self.w_k = nn.Linear(dim, inner)
        self.w_v = nn.Linear(dim, inner)
        self.w_o = nn.Linear(inner, dim)
        self.norm = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_mult * inner), nn.GELU(), nn.Linear(ffn_mult * inner, dim)
        )

    def forward(
        self, f_v: torch.Tensor, f_s: torch.Tensor, query: torch.Tensor | None = None
    ) -> torch.Tensor:
        b = f_v.shape[0]
        p = self.query.expand(b, 1, self.dim) if query is None else query
        ctx = self.ctx_norm(torch.cat([p, f_v, f_s], dim=1))  # C: (B, N_c, D)
        q = self.w_q(p).view(b, 1, self.n_heads, self.head_dim).transpose(1, 2)
        k = self.w_k(ctx).view(b, -1, self.n_heads, self.head_dim).transpose(1, 2)
        v = self.w_v(ctx).view(b, -1, self.n_heads, self.head_dim).transpose(1, 2)
        alpha = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.head_dim), dim=-1)
        z = (alpha @ v).transpose(1, 2).reshape(b, 1, self.inner_dim)  # concat heads
        return self.ffn(self.norm(self.w_o(z) + p))


def distillation_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """||f_pF - f_aF||^2 averaged over batch and feature dims; pred, target: (B, 1, D)."""
    return F.mse_loss(pred, target)
