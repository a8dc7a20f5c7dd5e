"""Agents behind one ``act(obs)`` interface: the VLA family, DP3, RL, scripted and random.

The registry records what each agent is (:class:`AgentInfo`: kind, required observation
keys, privileged, sensor-free, force-distilling); callers ask :func:`info` instead of
matching names.
"""

from fdvla_gym.agents.base import (
    AGENT_KINDS,
    Agent,
    AgentInfo,
    CheckpointError,
    MissingObservationKeyError,
    available,
    describe,
    info,
    load,
    make,
    register_agent,
)

__all__ = [
    "AGENT_KINDS",
    "Agent",
    "AgentInfo",
    "CheckpointError",
    "MissingObservationKeyError",
    "available",
    "describe",
    "info",
    "load",
    "make",
    "register_agent",
]
