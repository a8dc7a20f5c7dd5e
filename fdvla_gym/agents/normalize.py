"""Normalisation of features from dataset statistics (LeRobot ``meta/stats.json`` format); the
one normaliser of the package (the VLA family and DP3).

Stats are a mapping ``{feature: {"mean": [...], "std": [...], "min": [...], "max": [...]}}``;
each list has the feature's last-dimension size (e.g. 6 for ``observation.force`` of shape
(window, 6)) and broadcasts over leading dimensions. Modes per feature:

``"mean_std"``  x -> (x - mean) / std  (std clamped to 1e-8)
``"min_max"``   x -> x * scale + offset, the affine map of [min, max] onto [-1, 1]; a dimension
                whose range is below 1e-6 (constant in the data) is only shifted, so its value
                maps to 0 instead of dividing by ~0 (scale and offset computed in float64)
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

from fdvla_gym._fs import atomic_write_json

MODES = ("mean_std", "min_max", "identity")
EPS = 1e-8
RANGE_EPS = 1e-6  # min_max: a smaller range is a constant dimension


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
        self.stats: dict[str, dict[str, torch.Tensor]] = {
            key: _clean_entry(key, entry) for key, entry in (stats or {}).items()
        }
        for key, mode in self.modes.items():
            if key not in self.stats or mode == "identity":
                continue
            need = ("mean", "std") if mode == "mean_std" else ("min", "max")
            missing = [s for s in need if s not in self.stats[key]]
            if missing:
                raise ValueError(f"stats for {key!r} lack {missing}, needed by mode {mode!r}")
            if mode == "min_max" and bool((self.stats[key]["max"] < self.stats[key]["min"]).any()):
                raise ValueError(f"stats for {key!r}: max is below min in some dimension")
        self._affine: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        for key, mode in self.modes.items():
            if key in self.stats and mode != "identity":
                self._affine[key] = _affine(self.stats[key], mode)

    # ------------------------------------------------------------------ core
    def _params(self, key: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The feature's two float32 parameters shaped like ``x``'s trailing dims (mean_std:
        mean, std; min_max: scale, offset); None for identity."""
        if key not in self._affine:
            return None
        a, b = self._affine[key]
        return (
            a.reshape(_trailing_shape(key, a.numel(), x)).to(x.device, x.dtype),
            b.reshape(_trailing_shape(key, a.numel(), x)).to(x.device, x.dtype),
        )

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """x: (..., D) raw units -> normalised (..., D)."""
        p = self._params(key, x)
        if p is None:
            return x
        return (x - p[0]) / p[1] if self.modes[key] == "mean_std" else x * p[0] + p[1]

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """x: (..., D) normalised -> raw units (..., D)."""
        p = self._params(key, x)
        if p is None:
            return x
        return x * p[1] + p[0] if self.modes[key] == "mean_std" else (x - p[1]) / p[0]

    # ------------------------------------------------------------------ io
    def to_dict(self) -> dict[str, Any]:
        return {
            "modes": dict(self.modes),
            "stats": {k: {s: v.tolist() for s, v in e.items()} for k, e in self.stats.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], modes: Mapping[str, str] | None = None) -> Normalizer:
        """Inverse of :meth:`to_dict`. ``modes``: used when ``d`` has none (older DP3 stats
        files: ``{"stats": {...} | null}``)."""
        if not isinstance(d, Mapping) or "stats" not in d:
            raise ValueError("normaliser JSON must be an object with 'stats' (and 'modes')")
        return cls(d["stats"] or {}, d.get("modes", modes or {}))

    def save(self, path: str | Path) -> None:
        """Write :meth:`to_dict` as JSON, atomically."""
        atomic_write_json(path, self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def load(cls, path: str | Path, modes: Mapping[str, str] | None = None) -> Normalizer:
        return cls.from_dict(json.loads(Path(path).read_text()), modes)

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


def _clean_entry(key: str, entry: Any) -> dict[str, torch.Tensor]:
    """One feature's stats as flat float64 tensors (mean/std/min/max only), checked finite."""
    if not isinstance(entry, Mapping):
        raise ValueError(
            f"stats for {key!r} must be a mapping of mean/std/min/max, got {type(entry)}"
        )
    clean: dict[str, torch.Tensor] = {}
    for stat in ("mean", "std", "min", "max"):
        if stat in entry and entry[stat] is not None:
            value = entry[stat]
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu()
            t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
            if not torch.isfinite(t).all():
                raise ValueError(f"stats[{key!r}][{stat!r}] contains non-finite values")
            clean[stat] = t
    return clean


def _affine(entry: Mapping[str, torch.Tensor], mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """mean_std: (mean, std clamped), min_max: (scale, offset) of [min, max] -> [-1, 1]; float32."""
    if mode == "mean_std":
        return entry["mean"].float(), entry["std"].float().clamp_min(EPS)
    lo, hi = entry["min"], entry["max"]
    rng = hi - lo
    constant = rng < RANGE_EPS
    scale = torch.where(constant, 1.0, 2.0 / torch.where(constant, 1.0, rng))
    offset = torch.where(constant, -lo, -1.0 - lo * scale)
    return scale.float(), offset.float()


def _trailing_shape(key: str, n: int, x: torch.Tensor) -> tuple[int, ...]:
    """The trailing dims of ``x`` holding ``n`` values: (6,) or (window, 6) stats."""
    for k in range(1, x.dim() + 1):
        size = math.prod(x.shape[-k:])
        if size == n:
            return tuple(x.shape[-k:])
        if size > n:
            break
    raise ValueError(
        f"stats for {key!r} have {n} values, which match no trailing dimensions of the "
        f"feature's shape {tuple(x.shape)}"
    )
