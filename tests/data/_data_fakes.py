"""Test helpers for the data layer: a tiny fake env with the fdvla_gym env contract (the real
env registry resolves task names; only the env itself is faked, through ``env_factory``)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from fdvla_gym import spec

FAKE_INSTRUCTION = "press the fake button"


class FakeExpert:
    """Deterministic for a seed; reads the env's privileged 'target' like the real experts."""

    def __init__(self, env: FakeContactEnv, seed: int) -> None:
        self.env = env
        self.seed = seed
        self.rng = np.random.default_rng(seed + 1000)

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed + 1000)

    def act(self, obs: dict) -> np.ndarray:
        a = np.tanh(self.env.target - obs["state"][: spec.ACTION_DIM])
        a = a + 0.01 * self.rng.standard_normal(spec.ACTION_DIM)
        return np.clip(a, -1, 1).astype(np.float32)


class FakeContactEnv(gym.Env):
    """Episode length ``5 + seed % 4`` steps; seeds with ``seed % 3 == 2`` fail.

    ``pause`` = ``(seed, step, marker_path, seconds)``: on reaching that step of that seed's
    episode the env touches ``marker_path`` and sleeps (used to kill a collection mid-episode).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        obs_mode: str = "rgb",
        image_size: int = 16,
        appearance: str = "default",
        force_sensor: str = "ur5e",
        force_window: int = 4,
        pause: tuple[int, int, str, float] | None = None,
        n_points: int = 8,
    ) -> None:
        self.obs_mode = obs_mode
        self.image_size = image_size
        self.force_window = force_window
        self.has_force = force_sensor != "none"
        self.pause = pause
        self.n_points = n_points
        hw = (image_size, image_size, 3)
        obs = {
            "images": spaces.Dict({c: spaces.Box(0, 255, hw, np.uint8) for c in spec.CAMERA_NAMES}),
            "state": spaces.Box(-np.inf, np.inf, (spec.STATE_DIM,), np.float32),
            "instruction": spaces.Text(64),
        }
        if self.has_force:
            obs["force"] = spaces.Box(-np.inf, np.inf, (force_window, 6), np.float32)
        if obs_mode == "pointcloud":
            obs["point_cloud"] = spaces.Box(-np.inf, np.inf, (n_points, 3), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1, 1, (spec.ACTION_DIM,), np.float32)
        self._seed = 0
        self.t = 0

    def _obs(self) -> tuple[dict, dict]:
        r = self._rng
        s = self.image_size
        obs: dict[str, Any] = {
            "images": {c: r.integers(0, 256, (s, s, 3), dtype=np.uint8) for c in spec.CAMERA_NAMES},
            "state": r.standard_normal(spec.STATE_DIM).astype(np.float32),
            "instruction": FAKE_INSTRUCTION,
        }
        ft = r.standard_normal((self.force_window, 6)).astype(np.float32)
        if self.has_force:
            obs["force"] = (ft + 0.1 * r.standard_normal(ft.shape)).astype(np.float32)
        if self.obs_mode == "pointcloud":
            obs["point_cloud"] = r.standard_normal((self.n_points, 3)).astype(np.float32)
        info = {"is_success": False, "force_true": ft}
        return obs, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._seed = int(seed or 0)
        self._rng = np.random.default_rng(self._seed)
        self.length = 5 + self._seed % 4
        self.target = self._rng.standard_normal(spec.ACTION_DIM)
        self.t = 0
        return self._obs()

    def step(self, action):
        action = np.asarray(action)
        if action.shape != (spec.ACTION_DIM,) or not np.isfinite(action).all():
            raise ValueError(f"bad action {action!r}")
        self.t += 1
        if self.pause is not None and self._seed == self.pause[0] and self.t == self.pause[1]:
            Path(self.pause[2]).touch()
            time.sleep(self.pause[3])
        obs, info = self._obs()
        done = self.t >= self.length
        info["is_success"] = bool(done and self._seed % 3 != 2)
        return obs, 0.0, done, False, info

    def make_expert(self, seed: int | None = None, strategy: str = "force") -> FakeExpert:
        return FakeExpert(self, int(seed or 0))


def fake_env_factory(pause: tuple[int, int, str, float] | None = None, max_episode_steps: int = 50):
    """An ``env_factory`` for :func:`fdvla_gym.data.collect` building TimeLimit(FakeContactEnv)."""

    def make(env_id: str, **kwargs: Any) -> gym.Env:
        assert env_id.startswith("fdvla_gym/")
        kwargs.setdefault("force_window", 4)
        env = FakeContactEnv(pause=pause, **kwargs)
        return gym.wrappers.TimeLimit(env, max_episode_steps=max_episode_steps)

    return make


def rollout(env: gym.Env, seed: int) -> tuple[list[dict], bool]:
    """What collect should record for ``seed``: [(obs before action t, info, action t)]."""
    obs, info = env.reset(seed=seed)
    expert = env.unwrapped.make_expert(seed=seed)
    expert.reset()
    frames = []
    while True:
        a = np.asarray(expert.act(obs), dtype=np.float32)
        frames.append({"obs": obs, "info": info, "action": a})
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            return frames, bool(info["is_success"])


def synthetic_frames(n: int, seed: int, image_size: int = 16, window: int = 4) -> list[dict]:
    """``n`` writer frames (feature-keyed) with random content."""
    r = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(
            {
                "observation.images.main": r.integers(
                    0, 256, (image_size, image_size, 3), np.uint8
                ),
                "observation.images.wrist": r.integers(
                    0, 256, (image_size, image_size, 3), np.uint8
                ),
                "observation.state": r.standard_normal(spec.STATE_DIM).astype(np.float32),
                "observation.force": r.standard_normal((window, 6)).astype(np.float32) * 5,
                "observation.force_true": r.standard_normal((window, 6)).astype(np.float32),
                "action": r.uniform(-1, 1, spec.ACTION_DIM).astype(np.float32),
                "task": "insert the plug into the socket",
            }
        )
    return out
