"""What the deploy side needs from an agent: one chunk rule, metadata and a factory.

The chunk rule (:func:`agent_chunk`) is shared by the policy server and the local executor, so an
agent gives the same actions locally and remotely:

a :class:`~fdvla_gym.agents.base.ChunkedAgent` (the VLA family, a remote agent) gives its
``act_chunk(obs)`` (the VLA family: its first ``n_action_steps`` actions, exactly those ``act``
would pop from its own queue; with temporal ensembling the ensembled action, a chunk of one);
any other agent ``act(obs)`` as a chunk of one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym import spec
from fdvla_gym.agent_env import agent_image_size, checkpoint_dir, joint_torque_for, obs_mode_for
from fdvla_gym.agents.base import ChunkedAgent

SCHEMA_VERSION = 1
PRIVILEGED_ENV = "privileged:env"


def agent_chunk(agent: Any, obs: Mapping[str, Any]) -> np.ndarray:
    """The agent's next actions for ``obs`` as a ``(T, ACTION_DIM)`` float32 array, T >= 1:
    ``act_chunk(obs)`` for a :class:`~fdvla_gym.agents.base.ChunkedAgent`, else ``act(obs)``
    as a chunk of one."""
    if isinstance(agent, ChunkedAgent):
        chunk = np.asarray(agent.act_chunk(obs), dtype=np.float32)
    else:
        chunk = np.asarray(agent.act(obs), dtype=np.float32)[None]
    if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != spec.ACTION_DIM:
        raise ValueError(
            f"agent {getattr(agent, 'name', agent)!r} returned actions of shape {chunk.shape}; "
            f"expected (T, {spec.ACTION_DIM})"
        )
    return chunk


def chunk_length(agent: Any) -> int:
    """How many actions :func:`agent_chunk` returns per call (1 for one-step agents and for
    temporal ensembling)."""
    return int(agent.actions_per_call) if isinstance(agent, ChunkedAgent) else 1


def observation_spec(agent: Any) -> dict[str, Any]:
    """The observation an agent needs: obs_mode, image size, cameras, and the spec's names."""
    requires = set(getattr(agent, "requires", frozenset()))
    mode = obs_mode_for(agent)  # the same rules as evaluation
    size = agent_image_size(agent, spec.DEFAULT_IMAGE_SIZE)
    config = getattr(agent, "config", None)
    cameras = list(getattr(config, "cameras", spec.CAMERA_NAMES) or spec.CAMERA_NAMES)
    joint_torque = joint_torque_for(agent)  # from its trained state names, as in evaluation
    return {
        "obs_mode": mode,
        "image_size": int(size),
        "cameras": cameras,
        "joint_torque": joint_torque,
        "state_names": list(spec.state_names(joint_torque)),
        "force": "force" in requires,
    }


def agent_metadata(agent: Any, agent_spec: str = "") -> dict[str, Any]:
    """The metadata frame a policy server sends on connect (all plain msgpack types)."""
    config = getattr(agent, "config", None)
    return {
        "type": "metadata",
        "schema_version": SCHEMA_VERSION,
        "agent": str(getattr(agent, "name", type(agent).__name__)),
        "agent_spec": str(agent_spec),
        "requires": sorted(getattr(agent, "requires", frozenset())),
        "observation": observation_spec(agent),
        "action_dim": spec.ACTION_DIM,
        "action_names": list(spec.ACTION_NAMES),
        "chunk_size": chunk_length(agent),
        "model_chunk_size": int(getattr(config, "chunk_size", None) or chunk_length(agent)),
        "control_hz": spec.CONTROL_HZ,
    }


def agent_factory(agent_spec: str, seed: int = 0, **overrides: Any) -> Callable[[], Any]:
    """``agent_spec`` (a checkpoint directory or a registered name) -> a zero-arg builder.

    A registered name is built under ``torch.manual_seed(seed)``, so every agent the factory
    builds (one per server connection) has the same initial weights. Raises ``ValueError`` for
    an unknown name and for agents that read privileged simulator state
    (``agents.info(name).privileged``, the scripted experts): those cannot act on a robot
    through a server.
    """
    from fdvla_gym import agents

    path = Path(agent_spec)
    if path.exists():
        path = checkpoint_dir(path)  # a training run: its latest checkpoint
        agents.load(path)  # fail now, not on the first connection
        return lambda: agents.load(path)
    if agent_spec not in agents.available():
        raise ValueError(
            f"--agent {agent_spec!r} is neither a checkpoint directory nor a registered agent; "
            f"agents: {', '.join(agents.available())}"
        )
    if agents.info(agent_spec).privileged:
        raise ValueError(
            f"the {agent_spec!r} agent reads privileged simulator state and cannot be served; "
            "serve a trained checkpoint or a learned agent name"
        )

    def build() -> Any:
        import torch

        with torch.random.fork_rng():
            torch.manual_seed(seed)
            return agents.make(agent_spec, **overrides)

    return build
