"""Optimiser and learning-rate schedule: AdamW with the agent's presets and LeRobot's cosine
decay with linear warm-up (``CosineDecayWithWarmup``)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import torch

from fdvla_gym.agents.base import ImitationAgent

# the optimiser settings a caller of ``train`` may override (None: the agent's preset)
OPTIM_KEYS = ("lr", "betas", "weight_decay", "grad_clip_norm", "warmup_steps", "decay_steps",
              "decay_lr")  # fmt: skip


class CosineWithWarmup:
    """LR factor: linear warm-up to 1, cosine decay to ``decay_lr / lr`` at ``decay_steps``.

    A plain object (not a closure) so that ``LambdaLR.state_dict`` stores it as JSON-able data.
    """

    def __init__(
        self, warmup_steps: int, decay_steps: int, peak_lr: float, decay_lr: float
    ) -> None:
        self.warmup_steps = int(warmup_steps)
        self.decay_steps = int(max(decay_steps, warmup_steps + 1))
        self.final = float(decay_lr / peak_lr)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / (self.warmup_steps + 1)
        progress = min(
            1.0, (step - self.warmup_steps) / max(1, self.decay_steps - self.warmup_steps)
        )
        return self.final + (1 - self.final) * 0.5 * (1 + math.cos(math.pi * progress))


def scaled_schedule(steps: int, warmup_steps: int, decay_steps: int) -> tuple[int, int]:
    """Shrink warm-up/decay proportionally when training is shorter than ``decay_steps``."""
    if steps < decay_steps:
        factor = steps / decay_steps
        return int(warmup_steps * factor), max(1, steps)
    return warmup_steps, decay_steps


def optim_config(
    agent: ImitationAgent, steps: int, overrides: Mapping[str, Any]
) -> tuple[dict[str, Any], int, int]:
    """Optimiser settings (the agent's presets, then non-None ``overrides``), warm-up and decay
    steps. When neither ``warmup_steps`` nor ``decay_steps`` is overridden, the agent's schedule
    is fitted to a run shorter than its ``decay_steps`` (:func:`scaled_schedule`)."""
    cfg = {
        **dataclasses.asdict(agent.optimizer_preset()),
        **dataclasses.asdict(agent.scheduler_preset()),
    }
    unknown = sorted(set(overrides) - set(OPTIM_KEYS))
    if unknown:
        raise ValueError(f"unknown optimiser setting(s) {unknown}; known: {list(OPTIM_KEYS)}")
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    if overrides.get("warmup_steps") is None and overrides.get("decay_steps") is None:
        warm, decay = scaled_schedule(steps, int(cfg["warmup_steps"]), int(cfg["decay_steps"]))
    else:
        warm, decay = int(cfg["warmup_steps"]), int(cfg["decay_steps"])
    return cfg, warm, decay


def make_optimizer(
    agent: ImitationAgent, cfg: Mapping[str, Any], warm: int, decay: int
) -> tuple[list[torch.nn.Parameter], torch.optim.Optimizer, Any]:
    """AdamW over the agent's trainable parameters and its cosine-with-warm-up scheduler."""
    params = list(agent.trainable_parameters())
    if not params:
        raise ValueError("the agent has no trainable parameters")
    # foreach: the same numbers as the per-tensor loop (torch's cpu default), ~2x faster
    optimizer = torch.optim.AdamW(params, lr=float(cfg["lr"]), betas=tuple(cfg["betas"]),
                                  weight_decay=float(cfg["weight_decay"]), foreach=True)  # fmt: skip
    schedule = CosineWithWarmup(warm, decay, float(cfg["lr"]), float(cfg["decay_lr"]))
    return params, optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
