"""Wrappers: views of the envs that other libraries accept."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class StateForceObservation(gym.ObservationWrapper):
    """State + force only (no images, no text), for stable-baselines3's ``MultiInputPolicy``.

    Observation: ``Dict(state=Box((26,)), force=Box((window * 6,)))`` float32; ``force`` is
    dropped when the env has no F/T sensor. Make the env with ``obs_mode="state"`` so that no
    images are rendered (see :func:`make_sb3_env`).
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        inner = env.observation_space
        if not isinstance(inner, spaces.Dict) or "state" not in inner.spaces:
            raise ValueError(
                "StateForceObservation needs an fdvla_gym env with a 'state' observation"
            )
        view: dict[str, spaces.Box] = {"state": inner["state"]}
        if "force" in inner.spaces:
            window, axes = inner["force"].shape
            view["force"] = spaces.Box(-np.inf, np.inf, (window * axes,), dtype=np.float32)
        self.observation_space = spaces.Dict(view)

    def observation(self, observation: dict) -> dict:
        out = {"state": np.asarray(observation["state"], dtype=np.float32)}
        if "force" in self.observation_space.spaces:
            out["force"] = np.asarray(observation["force"], dtype=np.float32).reshape(-1)
        return out


def make_sb3_env(task: str, **kwargs) -> gym.Env:
    """``gym.make`` a task with ``obs_mode="state"`` wrapped in :class:`StateForceObservation`."""
    from fdvla_gym.envs.registration import env_id_for

    kwargs.setdefault("obs_mode", "state")
    return StateForceObservation(gym.make(env_id_for(task), **kwargs))
