"""The one episode loop. Evaluation, dataset recording, videos and force tracking subscribe to it.

Modelled on openpi-client's ``runtime`` (one loop, everything else a subscriber)::

    result = run_episode(env, agent, seed=0, subscribers=[recorder, video])

``run_episode`` resets the env with ``seed``, then ``agent.reset(seed)`` (so a privileged agent
can bind to the freshly reset env), then steps ``agent.act(obs)`` until the episode terminates,
is truncated or ``max_steps`` is reached. Subscribers see every transition in order:

    on_episode_start(EpisodeStart)   after the reset
    on_step(Transition)              after each env.step
    on_episode_end(EpisodeResult)    once, after the last step

A subscriber implements any of the three (the others default to doing nothing); the deploy
runtime (:mod:`fdvla_gym.deploy.runtime`) calls the same three hooks through :func:`notify`.

Seeds: demonstrations use seeds from 0, evaluation seeds start at :data:`EVAL_SEED_START`, so
the two never overlap; :func:`seed_episode` seeds the global RNGs per evaluation episode.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

EVAL_SEED_START = 100_000
DEMO_SEED_LIMIT = EVAL_SEED_START  # demonstration seeds stay below this (collect enforces it)


class Policy(Protocol):
    """What the loop drives: ``reset(seed)`` then ``act(obs) -> (7,) action``."""

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: Mapping[str, Any]) -> np.ndarray: ...


@dataclass(frozen=True)
class EpisodeStart:
    """The reset: ``obs`` and ``info`` as ``env.reset(seed=seed)`` returned them."""

    seed: int
    obs: Mapping[str, Any]
    info: Mapping[str, Any]


@dataclass(frozen=True)
class Transition:
    """Step ``t``: ``obs`` / ``info`` before the action, the action, and what the env returned."""

    t: int
    obs: Mapping[str, Any]
    info: Mapping[str, Any]
    action: np.ndarray
    reward: float
    next_obs: Mapping[str, Any]
    next_info: Mapping[str, Any]
    terminated: bool
    truncated: bool


@dataclass(frozen=True)
class EpisodeResult:
    """The outcome: steps taken, summed reward, success (``info["is_success"]`` at the end)."""

    seed: int
    steps: int
    total_reward: float
    success: bool
    terminated: bool
    truncated: bool
    final_info: Mapping[str, Any]
    wall_time_s: float


class Subscriber:
    """Base class with no-op hooks; override the ones you need."""

    def on_episode_start(self, start: EpisodeStart) -> None:
        """Called after the reset."""

    def on_step(self, transition: Transition) -> None:
        """Called after every env step."""

    def on_episode_end(self, result: EpisodeResult) -> None:
        """Called once after the last step."""


def run_episode(
    env: Any,
    policy: Policy,
    seed: int,
    subscribers: Sequence[Any] = (),
    max_steps: int | None = None,
) -> EpisodeResult:
    """Run one episode of ``policy`` on ``env`` from ``env.reset(seed=seed)``.

    ``max_steps`` ends the episode as truncated after that many steps (default: only the env's
    own termination / truncation, e.g. gymnasium's ``TimeLimit``).
    """
    started = time.perf_counter()
    obs, info = env.reset(seed=int(seed))
    policy.reset(seed=int(seed))
    notify(subscribers, "on_episode_start", EpisodeStart(int(seed), obs, info))
    t, total, terminated, truncated = 0, 0.0, False, False
    while not (terminated or truncated):
        action = np.asarray(policy.act(obs))
        next_obs, reward, terminated, truncated, next_info = env.step(action)
        terminated, truncated = bool(terminated), bool(truncated)
        if max_steps is not None and t + 1 >= max_steps:
            truncated = truncated or not terminated
        step = Transition(t, obs, info, action, float(reward), next_obs, next_info,
                          terminated, truncated)  # fmt: skip
        notify(subscribers, "on_step", step)
        total += float(reward)
        obs, info, t = next_obs, next_info, t + 1
    result = EpisodeResult(
        seed=int(seed),
        steps=t,
        total_reward=total,
        success=bool(info.get("is_success", False)),
        terminated=terminated,
        truncated=truncated,
        final_info=info,
        wall_time_s=time.perf_counter() - started,
    )
    notify(subscribers, "on_episode_end", result)
    return result


def notify(subscribers: Sequence[Any], hook: str, event: Any) -> None:
    """Call ``subscriber.<hook>(event)`` on every subscriber that has the hook, in order."""
    for subscriber in subscribers:
        method = getattr(subscriber, hook, None)
        if method is not None:
            method(event)


def seed_episode(seed: int) -> None:
    """Seed the global RNGs (torch, numpy, random) for one episode, so that results depend on
    the episode's seed, not on which worker ran it or what ran before."""
    import random

    import torch

    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


class ExpertPolicy:
    """The env's scripted expert as a :class:`Policy` (built at ``reset``, after the env reset)."""

    def __init__(
        self, env: Any, strategy: str = "force", shadow: bool = False, exact: bool = False
    ) -> None:
        self.env = env
        self.strategy = strategy
        self.shadow = shadow  # label states others brought the arm to (Expert.sync)
        self.exact = exact  # the part's true pose instead of the camera-grade estimate
        self._expert = None

    def reset(self, seed: int | None = None) -> None:
        # custom envs need not know the engine's options
        kwargs = {k: True for k in ("shadow", "exact") if getattr(self, k)}
        self._expert = self.env.unwrapped.make_expert(seed=seed, strategy=self.strategy, **kwargs)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        if self._expert is None:
            raise RuntimeError("ExpertPolicy.act before reset")
        return np.asarray(self._expert.act(obs), dtype=np.float32)

    def expert_phase(self) -> str | None:
        """The scripted expert's current phase (``"approach"``, ...), None before reset."""
        return getattr(self._expert, "phase", None)

    def sliding_phases(self) -> tuple[str, ...]:
        """The expert's phases that slide along a pressed surface (``Expert.SLIDING_PHASES``)."""
        return tuple(getattr(self._expert, "SLIDING_PHASES", ()))
