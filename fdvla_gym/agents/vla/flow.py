"""Conditional flow matching (pi0 / SmolVLA convention) and its Euler sampler.

x_t = t * noise + (1 - t) * actions, target velocity u = noise - actions, t ~ Beta(1.5, 1) * 0.999
+ 0.001; sampling integrates dx/dt = v from t = 1 (noise) to t = 0 (actions) with ``num_steps``
Euler steps of dt = -1 / num_steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def sample_time(
    batch: int, device: torch.device | str = "cpu", generator: torch.Generator | None = None
) -> torch.Tensor:
    """t: (B,) = Beta(1.5, 1) * 0.999 + 0.001 (Beta(a, 1) sampled exactly as U ** (1 / a))."""
    u = torch.rand(batch, generator=generator, device=device)
    return u.pow(1.0 / 1.5) * 0.999 + 0.001


def noisy_actions(
    actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """actions, noise: (B, T, A); t: (B,) -> (x_t, u_t) both (B, T, A)."""
    tt = t[:, None, None]
    return tt * noise + (1 - tt) * actions, noise - actions


def flow_loss(v: torch.Tensor, u: torch.Tensor, action_is_pad: torch.Tensor | None) -> torch.Tensor:
    """MSE between predicted v and target u (B, T, A), averaged over non-padded steps."""
    err = (v - u).pow(2)
    if action_is_pad is None:
        return err.mean()
    keep = (~action_is_pad.to(torch.bool)).to(err.dtype)[..., None]
    return (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp_min(1.0)


def euler_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    noise: torch.Tensor,
    num_steps: int,
) -> torch.Tensor:
    """Integrate from x_1 = noise (B, T, A) to x_0 with ``velocity(x_t, t (B,))``; returns (B, T, A)."""
    dt = -1.0 / num_steps
    x = noise
    b = noise.shape[0]
    for step in range(num_steps):
        t = torch.full((b,), 1.0 + step * dt, dtype=noise.dtype, device=noise.device)
        x = x + dt * velocity(x, t)
    return x


def sinusoidal_time_embedding(
    t: torch.Tensor, dim: int, min_period: float, max_period: float
) -> torch.Tensor:
    """t: (B,) -> (B, dim) sine/cosine embedding with periods in [min_period, max_period]."""
    if dim % 2:
        raise ValueError(f"time embedding dimension must be even, got {dim}")
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** frac
    arg = t.to(torch.float64)[:, None] * (2 * math.pi / period)[None]
    return torch.cat([arg.sin(), arg.cos()], dim=-1).to(t.dtype)
