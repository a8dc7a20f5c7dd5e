"""The seeded, resumable order in which the trainer reads the dataset, and batch collation."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from fdvla_gym.spec import SAMPLE_SEED_KEY

# keyframes (Wen et al. 2021, "Keyframe-focused visual imitation learning"): the frames where the
# demo's action changes by more than this (max over the action's entries, action units: a
# fraction of the largest step) from the frame before, and the next KEYFRAME_SPAN - 1 frames of
# the same episode. PressButton's lift once the latch gives is 2 frames of ~75 per demo
KEYFRAME_ACTION_CHANGE = 0.3
KEYFRAME_SPAN = 2


def keyframes(
    actions: np.ndarray,
    episodes: np.ndarray,
    threshold: float = KEYFRAME_ACTION_CHANGE,
    span: int = KEYFRAME_SPAN,
) -> np.ndarray:
    """(N,) bool: the keyframes among N frames. actions: (N, A) each frame's own action;
    episodes: (N,) each frame's episode, frames of one episode consecutive and in order."""
    actions, episodes = np.asarray(actions, dtype=np.float64), np.asarray(episodes)
    key = np.zeros(len(actions), dtype=bool)
    if len(actions) < 2:
        return key
    same = episodes[1:] == episodes[:-1]  # frame i + 1 follows frame i in its episode
    key[1:] = same & (np.abs(np.diff(actions, axis=0)).max(axis=1) > threshold)
    out = key.copy()
    for lag in range(1, min(span, len(key))):  # the next frames of the same episode
        out[lag:] |= key[:-lag] & (episodes[lag:] == episodes[:-lag])
    return out


def oversampled_indices(is_key: np.ndarray, repeat: int) -> np.ndarray:
    """The dataset indices one epoch reads: every frame once, each keyframe ``repeat`` times."""
    if not isinstance(repeat, int) or repeat < 1:
        raise ValueError(f"keyframe_repeat must be an integer >= 1, got {repeat!r}")
    is_key = np.asarray(is_key, dtype=bool)
    counts = np.where(is_key, repeat, 1)
    return np.repeat(np.arange(len(is_key), dtype=np.int64), counts)


class StreamSampler(Sampler[int]):
    """Infinite, seeded index stream (a fresh permutation per epoch) starting at ``start``.

    Global position k of the stream is element ``k % n`` of epoch ``k // n``'s permutation, so
    resuming at position ``step * global_batch`` reproduces the uninterrupted order exactly. With
    several processes, process ``rank`` takes its slice of every global batch (``batch_size`` is
    the per-process batch), so ``world`` processes of batch B read the same samples per step as
    one process of batch ``world * B``. ``positions``: yield ``(index, position)`` pairs (for
    :class:`PositionedDataset`). ``indices``: an epoch reads these dataset indices (repeats
    allowed, :func:`oversampled_indices`) instead of ``range(n)``.
    """

    def __init__(
        self, n: int, seed: int, start: int, batch_size: int, rank: int = 0, world: int = 1,
        positions: bool = False, indices: np.ndarray | None = None,
    ) -> None:  # fmt: skip
        if n <= 0:
            raise ValueError("the dataset is empty")
        self.indices = None if indices is None else np.asarray(indices, dtype=np.int64)
        if self.indices is not None:
            n = len(self.indices)
        self.n, self.seed, self.start = n, seed, start
        self.batch_size, self.rank, self.world = batch_size, rank, world
        self.positions = positions

    def _perm(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.n, generator=g)

    def __iter__(self) -> Iterator[int]:
        k = self.start
        perm_epoch, perm = -1, None
        gb = self.batch_size * self.world
        while True:
            # positions of this process inside the current global batch
            for j in range(self.batch_size):
                pos = k + self.rank * self.batch_size + j
                epoch = pos // self.n
                if epoch != perm_epoch:
                    perm_epoch, perm = epoch, self._perm(epoch)
                index = int(perm[pos % self.n])
                if self.indices is not None:
                    index = int(self.indices[index])
                yield (index, pos) if self.positions else index
            k += gb


class PositionedDataset(Dataset):
    """``dataset`` read by ``(index, stream position)`` pairs: each sample gains
    :data:`SAMPLE_SEED_KEY`, a seed that depends only on the run's seed and the sample's position
    in the stream. An agent draws that sample's training noise from it, so the noise does not
    depend on how the global batch is split over processes, nor on a resume."""

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset, self.seed = dataset, int(seed)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, item: tuple[int, int]) -> dict[str, Any]:
        index, position = item
        return {**self.dataset[index], SAMPLE_SEED_KEY: sample_seed(self.seed, position)}


def sample_seed(seed: int, position: int) -> int:
    """The training-noise seed of the sample at ``position`` of a run seeded ``seed``."""
    return (int(seed) * 1_000_003 + int(position) * 7_919 + 12_345) % 2**62


def collate(samples: list[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack samples into a batch: tensors and arrays along a new axis 0, numbers into a
    tensor, anything else (e.g. the task string) into a list."""
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if isinstance(values[0], torch.Tensor):
            out[key] = torch.stack(values)
        elif isinstance(values[0], np.ndarray):
            out[key] = torch.as_tensor(np.stack(values))
        elif isinstance(values[0], (bool, int, float, np.number)):
            out[key] = torch.as_tensor(values)
        else:
            out[key] = values
    return out
