"""The robot interface every deploy target implements (sim, UR5e over RTDE, the safety wrapper).

Contract::

    robot.connect()                       open the link (idempotent); clean error naming host/port
    robot.reset(seed)                     start an episode (the sim resets its env; a real robot
                                          re-zeros its F/T reading and captures its pose; never moves)
    obs = robot.get_observation()         exactly the env's observation dict (the keys and shapes
                                          of the env's observation_space), so every agent runs on it
    sent = robot.send_action(action)      (7,) action in [-1, 1] (TCP delta in the base frame,
                                          axis-angle delta, gripper); returns what was actually sent
    robot.stop()                          halt motion now (holds the current pose)
    robot.status()                        dict: at least "connected", "done", "is_success",
                                          "protective_stop", "emergency_stop", "stopped"
    robot.reference_pose()                (pos (3,), quat xyzw (4,)) in the base frame: the pose the
                                          next action's delta is added to
    robot.wrench()                        latest (6,) wrench [N, Nm] in the tool frame, or None
    robot.action_scale                    ActionScale: metres / radians per unit action per step
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdvla_gym import spec


@dataclass(frozen=True)
class ActionScale:
    """What action 1.0 means per control step (the env's documented per-step limits)."""

    translation_m: float = 0.015
    rotation_rad: float = 0.05


class Robot(abc.ABC):
    """Abstract deploy target; see the module docstring for the contract."""

    name: str = "robot"
    action_scale: ActionScale = ActionScale()
    control_hz: int = spec.CONTROL_HZ

    def connect(self) -> None:  # noqa: B027 - optional for robots that connect in __init__
        """Open the link to the robot (idempotent)."""

    def disconnect(self) -> None:  # noqa: B027
        """Close the link (idempotent); the robot is stopped first."""

    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> None:
        """Start an episode."""

    @abc.abstractmethod
    def get_observation(self) -> dict[str, Any]:
        """The env's observation dict (images, state, force when sensed, instruction)."""

    @abc.abstractmethod
    def send_action(self, action: np.ndarray) -> np.ndarray:
        """Execute one (7,) action; returns the action actually sent."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halt motion now."""

    @abc.abstractmethod
    def status(self) -> dict[str, Any]:
        """Connection, episode and fault flags (see the module docstring)."""

    @abc.abstractmethod
    def reference_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), quaternion xyzw (4,)) in the base frame the next delta applies to."""

    def wrench(self) -> np.ndarray | None:
        """Latest tool-frame wrench (6,) or None when the robot senses no force."""
        return None

    def hold_action(self) -> np.ndarray:
        """The action that keeps the robot still: zero motion, the gripper as it is."""
        action = np.zeros(spec.ACTION_DIM, dtype=np.float32)
        action[6] = float(self.status().get("gripper", 0.0))
        return action

    def close(self) -> None:
        self.disconnect()

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def validate_action(action: Any) -> np.ndarray:
    """(7,) finite numeric -> float32 clipped to [-1, 1]; ``ValueError`` naming the problem
    (:func:`fdvla_gym.spec.validate_action`, the env's own check)."""
    return spec.validate_action(action).astype(np.float32)


def check_observation(obs: Mapping[str, Any], space: Any) -> None:
    """Raise ``ValueError`` naming the first key whose presence or shape differs from ``space``."""
    expected = set(space.spaces)
    if set(obs) != expected:
        raise ValueError(f"observation keys {sorted(obs)} differ from the env's {sorted(expected)}")
    for key, sub in space.spaces.items():
        if hasattr(sub, "spaces"):
            check_observation(obs[key], sub)
        elif getattr(sub, "shape", None) and np.shape(obs[key]) != sub.shape:
            raise ValueError(
                f"observation {key!r} has shape {np.shape(obs[key])}, the env {sub.shape}"
            )
