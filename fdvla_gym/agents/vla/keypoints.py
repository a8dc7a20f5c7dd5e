"""Spatial-softmax keypoints: where in the image a learned feature is, as coordinates.

A small convolutional net maps an image to ``K`` feature maps at half resolution; a spatial
softmax turns each map into a distribution over pixels, and its expectation is that keypoint's
(x, y) in [-1, 1] (Levine et al. 2016, "End-to-end training of deep visuomotor policies";
robomimic's and Diffusion Policy's image encoders). The 2K coordinates become one token of the
VLM's width, so a position (the ink left on a board, a socket) reaches the policy as numbers
rather than as which patch token it falls in.
"""

from __future__ import annotations

import torch
from torch import nn


class SpatialSoftmax(nn.Module):
    """features: (N, K, H, W) -> keypoints (N, K, 2): the expected (x, y) in [-1, 1] of each map's
    softmax over its H*W pixels (x to the right, y down), with a learned temperature per map."""

    def __init__(self, n_keypoints: int) -> None:
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(n_keypoints))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        n, k, h, w = features.shape
        ys = torch.linspace(-1.0, 1.0, h, device=features.device, dtype=features.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=features.device, dtype=features.dtype)
        logits = features.reshape(n, k, h * w) / self.log_temperature.exp()[:, None]
        p = torch.softmax(logits, dim=-1).reshape(n, k, h, w)
        x = (p.sum(dim=2) * xs).sum(dim=-1)
        y = (p.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([x, y], dim=-1)


class KeypointEncoder(nn.Module):
    """images: (N, 3, H, W) in [-1, 1] -> one token (N, 1, hidden) of ``n_keypoints`` keypoints.

    Three 3x3 convolutions (16, 32, 32 channels; the second of stride 2, so the maps keep half
    the image's resolution: a 1-2 pixel mark stays a peak) with GELU, a 1x1 convolution to
    ``n_keypoints`` maps, :class:`SpatialSoftmax`, and a linear map of the 2K coordinates to
    ``hidden``."""

    def __init__(self, n_keypoints: int, hidden: int) -> None:
        super().__init__()
        if n_keypoints < 1:
            raise ValueError(f"n_keypoints must be >= 1, got {n_keypoints}")
        self.convs = nn.Sequential(
            nn.Conv2d(3, 16, 3, padding=1), nn.GELU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(32, 32, 3, padding=1), nn.GELU(),
            nn.Conv2d(32, n_keypoints, 1),
        )  # fmt: skip
        self.softmax = SpatialSoftmax(n_keypoints)
        self.proj = nn.Linear(2 * n_keypoints, hidden)

    def keypoints(self, images: torch.Tensor) -> torch.Tensor:
        """images: (N, 3, H, W) -> (N, K, 2) expected (x, y) in [-1, 1]."""
        return self.softmax(self.convs(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        points = self.keypoints(images)
        return self.proj(points.flatten(1))[:, None]
