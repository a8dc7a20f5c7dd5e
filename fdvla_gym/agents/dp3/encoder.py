"""DP3's observation encoder: a light PointNet for xyz clouds plus a state MLP."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


class PointNetEncoderXYZ(nn.Module):
    """Per-point MLP (3 -> 64 -> 128 -> 256, each Linear + LayerNorm + ReLU), max-pool over the
    points, then Linear(256 -> out_dim) + LayerNorm, as in DP3's ``PointNetEncoderXYZ``.

    Input (B, N, 3) -> output (B, out_dim).
    """

    def __init__(self, in_dim: int = 3, dims: Sequence[int] = (64, 128, 256), out_dim: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for d in dims:
            layers += [nn.Linear(prev, d), nn.LayerNorm(d), nn.ReLU()]
            prev = d
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(prev, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, N, 3) -> (B, out_dim)."""
        x = self.mlp(points)  # (B, N, 256)
        x = x.max(dim=1).values  # (B, 256)
        return self.final_projection(x)


def make_mlp(in_dim: int, dims: Sequence[int]) -> nn.Sequential:
    """Linear layers ``in_dim -> dims[0] -> ... -> dims[-1]`` with ReLU between (not after the last)."""
    layers: list[nn.Module] = []
    prev = in_dim
    for i, d in enumerate(dims):
        layers.append(nn.Linear(prev, d))
        if i < len(dims) - 1:
            layers.append(nn.ReLU())
        prev = d
    return nn.Sequential(*layers)


class DP3Encoder(nn.Module):
    """Point-cloud feature (64) concatenated with a state feature (64): 128 per observation step.

    forward(points (B, N, 3), state (B, D)) -> (B, out_dim)
    """

    def __init__(
        self,
        state_dim: int,
        pointnet_dims: Sequence[int] = (64, 128, 256),
        pointnet_out_dim: int = 64,
        state_mlp_dims: Sequence[int] = (64, 64),
    ):
        super().__init__()
        self.pointnet = PointNetEncoderXYZ(3, pointnet_dims, pointnet_out_dim)
        self.state_mlp = make_mlp(state_dim, state_mlp_dims)
        self.out_dim = pointnet_out_dim + state_mlp_dims[-1]

    def forward(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.pointnet(points[..., :3]), self.state_mlp(state)], dim=-1)
