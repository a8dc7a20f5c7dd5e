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
    """A scripted expert of the task. It reads privileged state (object poses, the sensor) from
    the env it is given, so ``requires`` names ``privileged:env`` and it must be built with
    ``agents.make("scripted", env=env)``; call :meth:`reset` after every ``env.reset``.

    Registered three times, the benchmark's reference ladder: ``scripted`` is the force expert
    (``strategy="force"``), ``scripted_proprioceptive`` senses contact from the encoders and its
    own commands (``strategy="proprioceptive"``), ``scripted_blind`` the vision-only expert
    (``strategy="blind"``: visible geometry and a look-and-retry, no contact sensing).

    Args:
        env: the (possibly wrapped) fdvla_gym env to act in.
        strategy: one of ``env.unwrapped.task.expert_strategies`` (``"force"``, ``"blind"``,
            then the task's simple blind strategies); ``ValueError`` for another.
        use_force: the older switch: ``True`` = ``"force"``, ``False`` = ``"blind"``; when given
            it overrides ``strategy``.
    """

    name = "scripted"
    requires = frozenset({PRIVILEGED_ENV})

    def __init__(
        self, env: gym.Env | None = None, strategy: str = "force", use_force: bool | None = None
    ) -> None:
        if env is None:
            raise ValueError(
                f"the {self.name!r} agent reads privileged state from its env: "
                f"build it with agents.make({self.name!r}, env=env)"
            )
        if not hasattr(env.unwrapped, "make_expert"):
            raise ValueError(f"env {env!r} is not an fdvla_gym env (no make_expert)")
        if use_force is not None:
            strategy = "force" if use_force else "blind"
        valid = tuple(getattr(env.unwrapped.task, "expert_strategies", ("force", "blind")))
        if strategy not in valid:
            raise ValueError(
                f"unknown expert strategy {strategy!r} for {type(env.unwrapped.task).__name__}; "
                f"valid: {', '.join(valid)}"
            )
        self.env = env
        self.strategy = strategy
        self.use_force = strategy == "force"
        self._expert = None

    def reset(self, seed: int | None = None) -> None:
        self._expert = self.env.unwrapped.make_expert(seed=seed, strategy=self.strategy)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        if self._expert is None:
            self.reset()
        return np.asarray(self._expert.act(obs), dtype=np.float32)


class BlindScriptedAgent(ScriptedAgent):
    """:class:`ScriptedAgent` with ``strategy="blind"`` by default: the vision-only expert (true
    visible geometry and encoder positions, no force, torque, deformation or deflection)."""

    name = "scripted_blind"

    def __init__(
        self, env: gym.Env | None = None, strategy: str = "blind", use_force: bool | None = None
    ) -> None:
        super().__init__(env, strategy=strategy, use_force=use_force)


class ProprioceptiveScriptedAgent(ScriptedAgent):
    """:class:`ScriptedAgent` with ``strategy="proprioceptive"``: contact sensed from the encoders
    and the own commands (the impedance controller's deflection, stalls), what the vision-only
    expert sees, no F/T sensor, no joint torques, no hidden parameter (each task's expert
    docstring says what it reads)."""

    name = "scripted_proprioceptive"

    def __init__(
        self,
        env: gym.Env | None = None,
        strategy: str = "proprioceptive",
        use_force: bool | None = None,
    ) -> None:
        super().__init__(env, strategy=strategy, use_force=use_force)


# the registered agents that must be built with the env they act in
PRIVILEGED_AGENTS: tuple[str, ...] = ("scripted", "scripted_proprioceptive", "scripted_blind")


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
    "scripted",
    ScriptedAgent,
    description="the task's scripted force expert (privileged state)",
    kind="scripted",
    requires=ScriptedAgent.requires,
    privileged=True,
    sensor_free=False,  # it reads the F/T sensor through the env
)
register_agent(
    "scripted_proprioceptive",
    ProprioceptiveScriptedAgent,
    description="the task's proprioceptive scripted expert: contact from encoders and commands",
    kind="scripted",
    requires=ProprioceptiveScriptedAgent.requires,
    privileged=True,
    sensor_free=True,
)
register_agent(
    "scripted_blind",
    BlindScriptedAgent,
    description="the task's vision-only scripted expert (geometry, look-and-retry, no contact sensing)",
    kind="scripted",
    requires=BlindScriptedAgent.requires,
    privileged=True,
    sensor_free=True,
)
register_agent("random", RandomAgent, description="uniform random actions", kind="random")
