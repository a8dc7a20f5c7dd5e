"""The training presets (one vocabulary for every agent: ``smoke / cpu / paper``).

A :class:`~fdvla_gym.agents.config.TrainPreset` holds the trainer's fields only; each agent's
config resolves its own size and family settings for the preset's name (the registry's
:meth:`~fdvla_gym.agents.base.AgentInfo.preset_kwargs`, e.g. ``VLAConfig.for_train_preset``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

from fdvla_gym.agents.config import TrainPreset

PRESETS: dict[str, TrainPreset] = {
    "smoke": TrainPreset("smoke", steps=10, batch_size=4, image_size=32, chunk_size=10,
                         save_every=5, log_every=1, keep_last=2, keep_every=0),
    # VLA: see VLAConfig's cpu overrides (measured success rates); DP3 at its "cpu" size:
    # DESIGN's small U-Net (128/256/384) and 512 points; pi0 at its "cpu" size: 6.8x SmolVLA's
    # parameters (paper: 8.0x), 1.23 M vs 0.18 M. 12000 steps (was 6000): the lever table
    # (docs/results/levers, smolvla on PressButton with random shift and DART demos, training
    # seed 0) measured 38 / 51 / 55 % at 6000 / 12000 / 18000 steps; 18000 would put the full
    # cpu benchmark at ~17 h on this machine, 12000 at ~12 h. The VLA family overrides the chunk
    # (2 actions, VLAConfig's cpu overrides); DP3 keeps its own horizon of 16
    "cpu": TrainPreset("cpu", steps=12000, batch_size=16, image_size=64, chunk_size=16,
                       save_every=1000, log_every=10, keep_last=2, keep_every=2000),
    "paper": TrainPreset("paper", steps=30000, batch_size=64, image_size=None, chunk_size=50,
                         save_every=5000, log_every=100, keep_last=2, keep_every=10000),
}  # fmt: skip


def train_preset(name: str) -> TrainPreset:
    """The training preset ``name`` (ValueError naming the choices)."""
    if name not in PRESETS:
        raise ValueError(f"unknown training preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def agent_kwargs(
    agent_name: str, preset: TrainPreset, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Config overrides that build ``agent_name`` for training at ``preset``: the agent's own
    resolution of the preset, then ``overrides`` (``agent_preset``: another model size)."""
    from fdvla_gym import agents

    kw = agents.info(agent_name).preset_kwargs(preset)
    extra = dict(overrides or {})
    if "agent_preset" in extra:
        kw["preset"] = extra.pop("agent_preset")
    return {**kw, **extra}


def train_recipe(agent_name: str, preset_name: str) -> dict[str, Any]:
    """What training ``agent_name`` at the preset ``preset_name`` means today, as JSON types:
    {"trainer": the TrainPreset's fields, "agent": :func:`agent_kwargs` but the acting settings,
    "acting": those (the agent's ``acting_keys``: how the trained agent acts, not what it learns)}.
    The benchmark records it in every trained cell, so a cell of an earlier recipe is not passed
    off as this one's, and evaluates a checkpoint again when only the acting settings changed."""
    from fdvla_gym import agents

    preset = train_preset(preset_name)
    kwargs, acting_keys = agent_kwargs(agent_name, preset), agents.info(agent_name).acting_keys
    recipe = {
        "trainer": dataclasses.asdict(preset),
        "agent": {k: v for k, v in kwargs.items() if k not in acting_keys},
        "acting": {k: v for k, v in kwargs.items() if k in acting_keys},
    }
    return json.loads(json.dumps(recipe))
