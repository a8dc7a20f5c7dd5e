"""An agent from a spec (checkpoint directory or registered name) and the env it acts in.

Shared by evaluation, force-token tracking and the deploy side, so that each builds the same
agent and derives the same observation settings from it. Only the registry
(:func:`fdvla_gym.agents.info`) says what an agent is; no name is special-cased here.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from fdvla_gym import spec

DEFAULT_ENV_IMAGE_SIZE = spec.DEFAULT_IMAGE_SIZE
MIN_AGENT_IMAGE_SIZE = 16  # a config's ``image_size`` below this is not a camera size


def is_privileged(agent_spec: str) -> bool:
    """True for a registered agent that reads simulator state (built with its env).

    A checkpoint directory or an unknown name is not privileged (:func:`build_agent` says what
    is wrong with an unknown name).
    """
    from fdvla_gym import agents

    if Path(agent_spec).exists() or agent_spec not in agents.available():
        return False
    return agents.info(agent_spec).privileged


def checkpoint_dir(path: str | Path) -> Path:
    """``path``, or its latest checkpoint when it is a training run's directory (what
    ``fdvla-gym train --out`` wrote: ``checkpoints/last/agent``)."""
    from fdvla_gym.agents.base import CONFIG_FILE
    from fdvla_gym.train.layout import AGENT_DIR, latest_checkpoint

    path = Path(path)
    last = None if (path / CONFIG_FILE).exists() else latest_checkpoint(path)
    return last / AGENT_DIR if last is not None and (last / AGENT_DIR).is_dir() else path


def build_agent(agent_spec: str, env: Any = None, **overrides: Any) -> Any:
    """An agent from a checkpoint directory (or a training run's, :func:`checkpoint_dir`) or a
    registered name.

    Privileged agents (``agents.info(name).privileged``, the scripted experts) get ``env``;
    ``overrides`` go to a registered agent's config, or over a checkpoint's acting settings
    (:func:`fdvla_gym.agents.load`'s ``acting``). ``ValueError`` for an unknown name.
    """
    from fdvla_gym import agents

    path = Path(agent_spec)
    if path.exists():
        return agents.load(checkpoint_dir(path), acting=overrides or None)
    if agent_spec not in agents.available():
        raise ValueError(
            f"--agent {agent_spec!r} is neither a checkpoint directory nor a registered agent; "
            f"agents: {', '.join(agents.available())}"
        )
    if agents.info(agent_spec).privileged:
        return agents.make(agent_spec, env=env, **overrides)
    return agents.make(agent_spec, **overrides)


def obs_mode_for(agent: Any) -> str:
    """The cheapest observation mode that has every key the agent requires."""
    requires = getattr(agent, "requires", frozenset())
    if "point_cloud" in requires:
        return "pointcloud"
    if "images" in requires:
        return "rgb"
    return "state"


def agent_image_size(agent: Any, default: int = DEFAULT_ENV_IMAGE_SIZE) -> int:
    """The camera size an agent was configured for (its ``config.image_size``), else ``default``."""
    size = getattr(getattr(agent, "config", None), "image_size", None)
    if isinstance(size, int) and size >= MIN_AGENT_IMAGE_SIZE:
        return size
    return default


def joint_torque_for(agent: Any) -> str:
    """The joint-torque profile an agent's trained state layout implies (``"ur5e"`` default)."""
    names = getattr(getattr(agent, "config", None), "state_names", None)
    if names is not None and not any(str(n).endswith(".torque") for n in names):
        return "none"
    return "ur5e"


def make_env(task: str, max_episode_steps: int | None = None, **kwargs: Any) -> Any:
    """``gym.make`` of ``task``'s env id with ``kwargs`` (``obs_mode``, ``image_size``, ...);
    ``max_episode_steps`` replaces the registered limit when given."""
    import gymnasium as gym

    import fdvla_gym  # noqa: F401  (registers the envs, also in spawned workers)
    from fdvla_gym.envs.registration import env_id_for

    limit = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}
    return gym.make(env_id_for(task), **kwargs, **limit)


def import_pybullet_quietly() -> None:
    """Import pybullet with its build-time banner (printed to stderr) silenced."""
    if "pybullet" in sys.modules:
        return
    sys.stderr.flush()
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        import pybullet  # noqa: F401
    except ImportError:  # pragma: no cover - the env layer reports it when it is needed
        pass
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
