"""Normalisation of features from dataset statistics (LeRobot ``meta/stats.json`` format).

Stats are a mapping ``{feature: {"mean": [...], "std": [...], "min": [...], "max": [...]}}``;
each list has the feature's last-dimension size (e.g. 6 for ``observation.force`` of shape
(window, 6)) and broadcasts over leading dimensions. Modes per feature:

``"mean_std"``  x -> (x - mean) / std
``"min_max"``   x -> 2 (x - min) / (max - min) - 1, i.e. [min, max] -> [-1, 1]
``"identity"``  unchanged

A feature without stats is left unchanged, so an agent made without stats works with identity
statistics until :meth:`Normalizer` is replaced (``agent.set_stats``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

MODES = ("mean_std", "min_max", "identity")
EPS = 1e-8


class Normalizer:
    """Normalises / un-normalises named features with per-feature modes."""

    def __init__(
        self,
        stats: Mapping[str, Mapping[str, Any]] | None = None,
        modes: Mapping[str, str] | None = None,
    ) -> None:
        self.modes: dict[str, str] = dict(modes or {})
        for key, mode in self.modes.items():
            if mode not in MODES:
                raise ValueError(
                    f"normalisation mode for {key!r} must be one of {MODES}, got {mode!r}"
                )
        self.stats: dict[str, dict[str, torch.Tensor]] = {}
        for key, entry in (stats or {}).items():
            if not isinstance(entry, Mapping):
                raise ValueError(
                    f"stats for {key!r} must be a mapping of mean/std/min/max, got {type(entry)}"
                )
            clean: dict[str, torch.Tensor] = {}
            for stat in ("mean", "std", "min", "max"):
                if stat in entry and entry[stat] is not None:
                    t = torch.as_tensor(entry[stat], dtype=torch.float32).reshape(-1)
                    if not torch.isfinite(t).all():
                        raise ValueError(f"stats[{key!r}][{stat!r}] contains non-finite values")
                    clean[stat] = t
            self.stats[key] = clean
        for key, mode in self.modes.items():
            if key not in self.stats or mode == "identity":
                continue
            need = ("mean", "std") if mode == "mean_std" else ("min", "max")
            missing = [s for s in need if s not in self.stats[key]]
            if missing:
                raise ValueError(f"stats for {key!r} lack {missing}, needed by mode {mode!r}")

    # ------------------------------------------------------------------ core
    def _params(self, key: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(shift, scale) such that normalised = (x - shift) / scale; None for identity."""
        mode = self.modes.get(key, "identity")
        if mode == "identity" or key not in self.stats:
            return None
        s = self.stats[key]
        if mode == "mean_std":
            shift, scale = s["mean"], s["std"].clamp_min(EPS)
        else:
            lo, hi = s["min"], s["max"]
            shift, scale = (hi + lo) / 2, ((hi - lo) / 2).clamp_min(EPS)
        n = shift.numel()
        for k in range(1, x.dim() + 1):  # match the trailing dims: (6,) or (window, 6) stats
            if math.prod(x.shape[-k:]) == n:
                shape = tuple(x.shape[-k:])
                break
            if math.prod(x.shape[-k:]) > n:
                k = 0
                break
        else:
            k = 0
        if k == 0:
            raise ValueError(
                f"stats for {key!r} have {n} values, which match no trailing dimensions of the "
                f"feature's shape {tuple(x.shape)}"
            )
        return (
            shift.reshape(shape).to(x.device, x.dtype),
            scale.reshape(shape).to(x.device, x.dtype),
        )

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """x: (..., D) raw units -> normalised (..., D)."""
        p = self._params(key, x)
        return x if p is None else (x - p[0]) / p[1]

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """x: (..., D) normalised -> raw units (..., D)."""
        p = self._params(key, x)
        return x if p is None else x * p[1] + p[0]

    # ------------------------------------------------------------------ io
    def to_dict(self) -> dict[str, Any]:
        return {
            "modes": dict(self.modes),
            "stats": {k: {s: v.tolist() for s, v in e.items()} for k, e in self.stats.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Normalizer:
        if not isinstance(d, Mapping) or "stats" not in d:
            raise ValueError("normaliser JSON must be an object with 'stats' (and 'modes')")
        return cls(d["stats"], d.get("modes", {}))

    def save(self, path: str | Path) -> None:
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True))
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def __repr__(self) -> str:
        return f"Normalizer(modes={self.modes}, features={sorted(self.stats)})"


def stats_to_plain(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, list[float]]]:
    """Convert arrays/tensors in a stats mapping to plain lists (JSON-ready)."""
    out: dict[str, dict[str, list[float]]] = {}
    for key, entry in stats.items():
        out[key] = {}
        for stat, value in entry.items():
            if stat in ("mean", "std", "min", "max"):
                t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
                out[key][stat] = [float(v) if math.isfinite(float(v)) else 0.0 for v in t]
    return out
