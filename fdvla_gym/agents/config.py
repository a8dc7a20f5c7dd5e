"""The typed vocabulary shared by agent configs and the trainer (bottom of the import graph).

Imports nothing from the package, so every agent config module and the trainer can use it:

- :data:`PRESET_NAMES`: the one preset vocabulary (``smoke / cpu / paper``). A training preset
  and an agent's size share the name: ``agents.make("dp3", preset="cpu")`` is DP3 at the size
  the ``cpu`` training preset trains. ``"tiny"`` is the older name of ``"smoke"``
  (:func:`canonical_preset`).
- :class:`TrainPreset`: the trainer's fields of a training preset (steps, batch, image size,
  chunk, save / log cadence, checkpoint retention). What an agent family does differently at a
  preset (its size, its learning rate, replanning) is its config's business
  (``<Config>.for_train_preset(preset)``).
- :class:`OptimizerPreset` / :class:`SchedulerPreset`: AdamW and cosine-with-warm-up settings an
  agent's config owns (LeRobot's ``get_optimizer_preset()`` / ``get_scheduler_preset()``).
- :class:`DataRequest`: what an agent's training samples must hold (chunk, observation steps,
  point cloud, force window).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

PRESET_NAMES: tuple[str, ...] = ("smoke", "cpu", "paper")
# older names still accepted where users and saved configs pass them
PRESET_ALIASES: dict[str, str] = {"tiny": "smoke"}


def canonical_preset(name: str) -> str:
    """``name`` in :data:`PRESET_NAMES` (``"tiny"`` -> ``"smoke"``); ValueError otherwise."""
    name = PRESET_ALIASES.get(name, name)
    if name not in PRESET_NAMES:
        raise ValueError(
            f"preset must be one of {PRESET_NAMES} (or {sorted(PRESET_ALIASES)}), got {name!r}"
        )
    return name


@dataclass(frozen=True)
class TrainPreset:
    """Trainer settings of a named training preset.

    ``image_size`` / ``chunk_size``: what agents that take them from the preset use (the VLA
    family; ``None`` image size: the agent's own). ``keep_last`` / ``keep_every``: checkpoint
    retention (the last N, and every M-th step; 0: none extra).
    """

    name: str
    steps: int
    batch_size: int
    image_size: int | None
    chunk_size: int
    save_every: int
    log_every: int
    keep_last: int
    keep_every: int

    def __post_init__(self) -> None:
        canonical_preset(self.name)
        for field in ("steps", "batch_size", "chunk_size", "save_every", "log_every", "keep_last"):
            if getattr(self, field) <= 0:
                raise ValueError(f"TrainPreset.{field} must be > 0, got {getattr(self, field)!r}")
        if self.keep_every < 0:
            raise ValueError(f"TrainPreset.keep_every must be >= 0, got {self.keep_every!r}")


@dataclass(frozen=True)
class OptimizerPreset:
    """AdamW settings and the gradient-norm clip an agent trains with."""

    lr: float
    betas: tuple[float, float]
    weight_decay: float
    grad_clip_norm: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        if not self.lr > 0 or not self.grad_clip_norm > 0 or self.weight_decay < 0:
            raise ValueError(f"invalid optimiser preset {self}")


@dataclass(frozen=True)
class SchedulerPreset:
    """Cosine decay with linear warm-up: ``warmup_steps``, decay to ``decay_lr`` at
    ``decay_steps`` (shrunk proportionally by the trainer for a shorter run)."""

    warmup_steps: int
    decay_steps: int
    decay_lr: float

    def __post_init__(self) -> None:
        if self.warmup_steps < 0 or self.decay_steps <= 0 or not self.decay_lr > 0:
            raise ValueError(f"invalid scheduler preset {self}")


@dataclass(frozen=True)
class DataRequest:
    """What an imitation agent's training samples must hold: ``chunk_size`` actions,
    ``n_obs_steps`` observation steps, the point cloud, the force window; and how often an
    epoch reads each keyframe (:func:`fdvla_gym.train.data_order.keyframes`, 1: as often as
    any frame); the cameras whose first image of the episode each sample carries too
    (``observation.images.<cam>@start``)."""

    chunk_size: int
    n_obs_steps: int = 1
    point_cloud: bool = False
    force: bool = False
    keyframe_repeat: int = 1
    start_frame_cameras: tuple[str, ...] = ()


def check_config_fields(config_class: type, values: dict[str, Any], what: str) -> None:
    """ValueError naming the keys of ``values`` that are not fields of the dataclass
    ``config_class`` (``what``: the config's name in the message, e.g. ``"DP3"``)."""
    names = {f.name for f in dataclasses.fields(config_class)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown {what} config field(s) {unknown}; valid fields: {sorted(names)}")
