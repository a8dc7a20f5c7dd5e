"""The VLA agent family: SmolVLA, pi0-style and FD-VLA (force distillation), one model with switches.

Registered agents (``fdvla_gym.agents.make(name, preset="smoke" | "cpu" | "paper", **overrides)``):

==================== ======== =========== ===========================================
name                 backbone force_mode  force at inference
==================== ======== =========== ===========================================
smolvla              SmolVLM  none        no
smolvla_force        SmolVLM  raw         yes (MLP force token; paper's "w/o FDM")
fdvla                SmolVLM  distilled   no (FDM predicts the force token)
fdvla_force_token    SmolVLM  force_query yes (real force replaces the learnable query)
pi0                  PaliGemma none       no
pi0_force            PaliGemma raw        yes
==================== ======== =========== ===========================================
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any

from fdvla_gym.agents.base import register_agent
from fdvla_gym.agents.vla.config import (
    ACTING_FIELDS,
    AGENT_VARIANTS,
    DISTILLING_FORCE_MODES,
    VLAConfig,
    make_config,
    vla_requires,
)
from fdvla_gym.agents.vla.policy import VLAAgent, VLAModel

_DESCRIPTIONS = {
    "smolvla": "SmolVLA: SmolVLM backbone + flow-matching action expert, no force",
    "smolvla_force": "SmolVLA with a raw-force MLP token (paper's 'w/o FDM'); needs force at inference",
    "fdvla": "FD-VLA: SmolVLA + Force Distillation Module; sensor-free at inference",
    "fdvla_force_token": "FD-VLA ablation 'FDM w/ force token': encoded real force as the FDM query; needs force",
    "pi0": "pi0-style: PaliGemma backbone, expert with joint attention in every layer, no force",
    "pi0_force": "pi0-style with a raw-force MLP token; needs force at inference",
}


def make_vla_agent(name: str, stats: Any = None, device: str = "cpu", **overrides: Any) -> VLAAgent:
    """Build the registered VLA agent ``name`` with config overrides (e.g. ``preset="smoke"``)."""
    return VLAAgent(make_config(name, **overrides), stats=stats, device=device)


def load_vla_agent(directory: Path, payload: dict) -> VLAAgent:
    return VLAAgent.from_checkpoint(directory, payload)


for _name, (_family, _force_mode) in AGENT_VARIANTS.items():
    register_agent(
        _name,
        partial(make_vla_agent, _name),
        load_vla_agent,
        _DESCRIPTIONS[_name],
        kind="imitation",
        requires=vla_requires(_force_mode),
        distills_force=_force_mode in DISTILLING_FORCE_MODES,
        train_preset=partial(
            VLAConfig.for_train_preset, distills_force=_force_mode in DISTILLING_FORCE_MODES
        ),
        compiles=True,
        acting_keys=frozenset(ACTING_FIELDS),
    )

__all__ = ["AGENT_VARIANTS", "VLAAgent", "VLAConfig", "VLAModel", "make_config", "make_vla_agent"]
