"""Point-cloud utilities: workspace crop and farthest point sampling (FPS).

``farthest_point_sample`` is the single-cloud API (NumPy or torch in, same type out);
``farthest_point_sample_batch`` is the vectorised torch version used in training and in
``act`` (the agent uses the batched one in both places so train and test match exactly).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from fdvla_gym.agents.base import owned_array

Bounds = tuple[Sequence[float], Sequence[float]]


def crop_points(points: np.ndarray | torch.Tensor, bounds: Bounds) -> np.ndarray | torch.Tensor:
    """Keep the points inside the axis-aligned box ``bounds = (lo (3,), hi (3,))`` (inclusive).

    Args:
        points: (N, 3) (extra trailing channels such as colour are allowed: (N, C>=3)).
        bounds: lower and upper corner, each (3,).
    Returns:
        (M, C) with M <= N, same type and order as ``points``.
    """
    mask = crop_mask(points, bounds)
    return points[mask]


def crop_mask(points: np.ndarray | torch.Tensor, bounds: Bounds) -> np.ndarray | torch.Tensor:
    """Boolean (..., N) mask of the points (..., N, C>=3) inside ``bounds`` (inclusive)."""
    lo, hi = bounds
    if isinstance(points, torch.Tensor):
        lo_t = torch.as_tensor(lo, dtype=points.dtype, device=points.device)
        hi_t = torch.as_tensor(hi, dtype=points.dtype, device=points.device)
        xyz = points[..., :3]
        return ((xyz >= lo_t) & (xyz <= hi_t)).all(dim=-1)
    points = np.asarray(points)
    if points.ndim < 2 or points.shape[-1] < 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    xyz = points[..., :3]
    lo_a, hi_a = np.asarray(lo, dtype=xyz.dtype), np.asarray(hi, dtype=xyz.dtype)
    if lo_a.shape != (3,) or hi_a.shape != (3,):
        raise ValueError(f"bounds must be two 3-vectors, got {bounds!r}")
    return np.all((xyz >= lo_a) & (xyz <= hi_a), axis=-1)


def farthest_point_sample_indices(
    points: torch.Tensor,
    n: int,
    mask: torch.Tensor | None = None,
    start_index: int = 0,
) -> torch.Tensor:
    """Indices of ``n`` farthest-point samples per cloud.

    Greedy FPS: start at ``start_index`` (or, with a mask, at the first valid point at or after
    it), then repeatedly take the point whose distance to the chosen set is largest (ties go to
    the lowest index, so the result is deterministic). When a cloud has fewer than ``n`` (valid)
    points, every point is taken once and the selection is padded by cycling through it again.

    Args:
        points: (B, N, C>=3); only xyz is used for distances.
        n: number of samples.
        mask: optional (B, N) bool, False for points that must not be chosen.
        start_index: first point (per cloud).
    Returns:
        (B, n) int64 indices into N.
    """
    if points.ndim != 3 or points.shape[-1] < 3:
        raise ValueError(f"points must have shape (B, N, 3), got {tuple(points.shape)}")
    if n <= 0:
        raise ValueError(f"number of samples must be positive, got {n}")
    b, num, _ = points.shape
    if num == 0:
        raise ValueError("cannot sample from an empty point cloud")
    if not 0 <= start_index < num:
        raise ValueError(f"start_index {start_index} out of range for {num} points")
    # coordinate planes (B, N): elementwise ops on them are far faster than on (B, N, 3)
    xt = points[..., :3].float().transpose(1, 2).contiguous()  # (B, 3, N)
    px, py, pz = xt[:, 0], xt[:, 1], xt[:, 2]
    device = points.device
    if mask is None:
        valid = torch.ones(b, num, dtype=torch.bool, device=device)
    else:
        valid = mask.to(device=device, dtype=torch.bool)
    count = valid.sum(dim=1)  # (B,)
    if bool((count == 0).any()):
        raise ValueError("a point cloud has no valid points left (empty after cropping?)")

    # first valid point at or after start_index (wrapping around)
    order = (torch.arange(num, device=device) - start_index) % num  # rank of each index
    rank = torch.where(valid, order, torch.full_like(order, num))
    current = rank.argmin(dim=1)  # (B,)

    idx = torch.empty(b, n, dtype=torch.long, device=device)
    neg = torch.tensor(-1.0, device=device)
    min_dist = torch.where(valid, torch.full((b, num), float("inf"), device=device), neg)
    rows = torch.arange(b, device=device)
    for i in range(n):
        idx[:, i] = current
        c = xt[rows, :, current]  # (B, 3)
        dist = (px - c[:, 0:1]).square_() + (py - c[:, 1:2]).square_() + (pz - c[:, 2:3]).square_()
        min_dist = torch.where(valid, torch.minimum(min_dist, dist), neg)
        current = min_dist.argmax(dim=1)

    # past the number of valid points FPS would repeat a chosen point; cycle through instead
    steps = torch.arange(n, device=device)[None, :].expand(b, n)
    src = torch.where(steps < count[:, None], steps, steps % count[:, None])
    return torch.gather(idx, 1, src)


def farthest_point_sample_batch(
    points: torch.Tensor,
    n: int,
    mask: torch.Tensor | None = None,
    start_index: int = 0,
) -> torch.Tensor:
    """FPS-downsample a batch of clouds: (B, N, C) -> (B, n, C). See :func:`farthest_point_sample_indices`."""
    idx = farthest_point_sample_indices(points, n, mask=mask, start_index=start_index)
    return torch.gather(points, 1, idx[..., None].expand(-1, -1, points.shape[-1]))


def farthest_point_sample(
    points: np.ndarray | torch.Tensor, n: int, start_index: int = 0
) -> np.ndarray | torch.Tensor:
    """FPS-downsample one cloud (N, C>=3) to (n, C); padded by repetition when N < n.

    Deterministic given ``start_index``. Returns the same type (and dtype) as ``points``.
    """
    is_numpy = not isinstance(points, torch.Tensor)
    tensor = torch.from_numpy(owned_array(points)) if is_numpy else points
    if tensor.ndim != 2 or tensor.shape[-1] < 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(tensor.shape)}")
    out = farthest_point_sample_batch(tensor[None], n, start_index=start_index)[0]
    return out.numpy() if is_numpy else out
