"""``SimRobot``: a registered fdvla_gym env behind the :class:`Robot` interface, with injected
deployment effects so their cost can be measured in simulation.

Injected effects (all in simulated time, rounded to whole control periods of 1/20 s, and
seeded by :meth:`SimRobot.reset` so a run is reproducible):

- ``observation_latency_s``: ``get_observation`` returns the observation of that long ago;
- ``action_delay_s``: a sent action is executed that much later (hold-still until then);
- ``frame_drop_prob``: each camera frame is, with this probability, the previous frame again.

With all three at zero, ``reset`` / ``get_observation`` / ``send_action`` replay exactly
``env.reset`` / the observation / ``env.step``, so a deployed episode equals an evaluated one.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from fdvla_gym import spec
from fdvla_gym.agent_env import make_env
from fdvla_gym.deploy.robots.base import ActionScale, Robot, validate_action


def _env_action_scale() -> ActionScale:
    from fdvla_gym.envs import env as env_module

    return ActionScale(env_module.MAX_TRANSLATION_M, env_module.MAX_ROTATION_RAD)


class SimRobot(Robot):
    """Args: ``task`` (``PressButton`` …), env options (``obs_mode``, ``image_size``,
    ``force_sensor``, ``appearance``, ``max_episode_steps``, ``env_kwargs``) and the injected
    effects described in the module docstring."""

    def __init__(
        self,
        task: str = "PressButton",
        obs_mode: str = "rgb",
        image_size: int = spec.DEFAULT_IMAGE_SIZE,
        force_sensor: str = "ur5e",
        appearance: str = "default",
        max_episode_steps: int | None = None,
        observation_latency_s: float = 0.0,
        action_delay_s: float = 0.0,
        frame_drop_prob: float = 0.0,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        from fdvla_gym.envs.registration import env_id_for

        for name, value in (
            ("observation_latency_s", observation_latency_s),
            ("action_delay_s", action_delay_s),
        ):
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not 0.0 <= frame_drop_prob <= 1.0:
            raise ValueError(f"frame_drop_prob must be in [0, 1], got {frame_drop_prob!r}")
        self.task = task
        self.name = f"sim:{task}"
        self.env_id = env_id_for(task)
        self.env = make_env(
            self.env_id, max_episode_steps, obs_mode=obs_mode, image_size=image_size,
            force_sensor=force_sensor, appearance=appearance, **(env_kwargs or {}),
        )  # fmt: skip
        self.observation_space = self.env.observation_space
        self.action_scale = _env_action_scale()
        period = 1.0 / self.control_hz
        self.latency_steps = int(round(observation_latency_s / period))
        self.delay_steps = int(round(action_delay_s / period))
        self.frame_drop_prob = float(frame_drop_prob)
        self._history: deque[dict[str, Any]] = deque(maxlen=self.latency_steps + 1)
        self._pending: deque[np.ndarray] = deque()
        self._rng = np.random.default_rng(0)
        self._last_images: dict[str, np.ndarray] | None = None
        self._status: dict[str, Any] = {}
        self.frames_dropped = 0
        self.stops = 0

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        obs, info = self.env.reset(seed=seed)
        self._history.clear()
        self._history.append(obs)
        self._pending.clear()
        self._rng = np.random.default_rng([0xD3, 0 if seed is None else int(seed)])
        self._last_images = None
        self.frames_dropped = 0
        self._status = {
            "terminated": False, "truncated": False, "reward": 0.0, "return": 0.0, "steps": 0,
            "info": info, "stopped": False,
        }  # fmt: skip

    def get_observation(self) -> dict[str, Any]:
        if not self._history:
            raise RuntimeError("SimRobot.get_observation() before reset()")
        obs = dict(
            self._history[0]
            if len(self._history) <= self.latency_steps
            else self._history[-1 - self.latency_steps]
        )
        if "images" in obs and self.frame_drop_prob > 0:
            obs["images"] = self._maybe_drop(obs["images"])
        return obs

    def _maybe_drop(self, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = dict(images)
        if self._last_images is not None:
            for cam in out:
                if cam in self._last_images and self._rng.random() < self.frame_drop_prob:
                    out[cam] = self._last_images[cam]
                    self.frames_dropped += 1
        self._last_images = out
        return out

    def send_action(self, action: np.ndarray) -> np.ndarray:
        sent = validate_action(action)
        if self._status.get("terminated") or self._status.get("truncated"):
            return sent  # the episode is over: nothing moves
        self._pending.append(sent)
        executed = (
            self._pending.popleft() if len(self._pending) > self.delay_steps else self.hold_action()
        )
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self._history.append(obs)
        st = self._status
        st.update(
            terminated=bool(terminated), truncated=bool(truncated), reward=float(reward), info=info
        )
        st["return"] += float(reward)
        st["steps"] += 1
        st["stopped"] = False
        return sent

    def stop(self) -> None:
        """Halt: drop the actions still in flight; the impedance target stays where it is."""
        self._pending.clear()
        self._status["stopped"] = True
        self.stops += 1

    def status(self) -> dict[str, Any]:
        st = self._status
        info = st.get("info", {})
        return {
            "connected": True,
            "done": bool(st.get("terminated") or st.get("truncated")),
            "is_success": bool(info.get("is_success", False)),
            "protective_stop": bool(info.get("protective_stop", False)),
            "emergency_stop": False,
            "stopped": bool(st.get("stopped", False)),
            "gripper": float(self.env.unwrapped.robot.gripper),
            "observation_age_s": self.latency_steps / self.control_hz,
            **{
                k: st[k]
                for k in ("terminated", "truncated", "reward", "return", "steps")
                if k in st
            },
            "info": info,
        }

    # ------------------------------------------------------------------ geometry
    def reference_pose(self) -> tuple[np.ndarray, np.ndarray]:
        arm = self.env.unwrapped.robot
        return np.asarray(arm.target_pos - arm.base_position, float), np.asarray(
            arm.target_quat, float
        )

    def wrench(self) -> np.ndarray | None:
        latest = self._history[-1] if self._history else {}
        if "force" in latest:
            return np.asarray(latest["force"][-1], dtype=float)
        info = self._status.get("info", {})
        # no sensor in the observation: the robot controller's own estimate (the true wrench)
        return np.asarray(info["force_true"][-1], dtype=float) if "force_true" in info else None

    def disconnect(self) -> None:
        self.env.close()
