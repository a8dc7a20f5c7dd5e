"""The tasks' scripted experts and a random policy behind the agent interface."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from fdvla_gym.agents.base import check_required_keys, register_agent
from fdvla_gym.spec import ACTION_DIM

# Marker in ``requires``: the agent reads privileged simulator state from the env it was given.
PRIVILEGED_ENV = "privileged:env"


class ScriptedAgent:
    """The task's scripted expert. It reads privileged state (object poses, the sensor) from the
    env it is given, so ``requires`` names ``privileged:env`` and it must be built with
    ``agents.make("scripted", env=env)``; call :meth:`reset` after every ``env.reset``.

    Args:
        env: the (possibly wrapped) fdvla_gym env to act in.
        use_force: ``False`` gives the open-loop expert on nominal parameters.
    """

    name = "scripted"
    requires = frozenset({PRIVILEGED_ENV})

    def __init__(self, env: gym.Env | None = None, use_force: bool = True) -> None:
        if env is None:
            raise ValueError(
                "the 'scripted' agent reads privileged state from its env: "
                "build it with agents.make('scripted', env=env)"
            )
        if not hasattr(env.unwrapped, "make_expert"):
            raise ValueError(f"env {env!r} is not an fdvla_gym env (no make_expert)")
        self.env = env
        self.use_force = use_force
        self._expert = None

    def reset(self, seed: int | None = None) -> None:
        self._expert = self.env.unwrapped.make_expert(seed=seed, use_force=self.use_force)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        if self._expert is None:
            self.reset()
        return np.asarray(self._expert.act(obs), dtype=np.float32)


class RandomAgent:
    """Uniform random actions in ``Box(-1, 1, (7,))``, seeded by :meth:`reset`."""

    name = "random"
    requires = frozenset()

    def __init__(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        check_required_keys(self.name, self.requires, obs)
        return self._rng.uniform(-1.0, 1.0, ACTION_DIM).astype(np.float32)


register_agent(
    "scripted", ScriptedAgent, description="the task's scripted expert (privileged state)"
)
register_agent("random", RandomAgent, description="uniform random actions")
