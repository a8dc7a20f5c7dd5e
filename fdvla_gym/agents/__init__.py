"""Agents behind one ``act(obs)`` interface: the VLA family, DP3, RL, scripted and random."""

from fdvla_gym.agents.base import (
    Agent,
    CheckpointError,
    MissingObservationKeyError,
    available,
    describe,
    load,
    make,
    register_agent,
)

__all__ = [
    "Agent",
    "CheckpointError",
    "MissingObservationKeyError",
    "available",
    "describe",
    "load",
    "make",
    "register_agent",
]
