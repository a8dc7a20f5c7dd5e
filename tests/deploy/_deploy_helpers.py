"""Test doubles for the deploy tests (imported by conftest and the test modules)."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fdvla_gym import spec
from fdvla_gym.deploy.robots.base import ActionScale, Robot, validate_action


class KinematicRobot(Robot):
    """A robot whose reference pose integrates what it is sent; records every call with a time.

    ``obs`` carries the tick counter (``obs["tick"]``) so test policies can stamp their actions.
    """

    name = "kinematic"

    def __init__(self, pos=(0.45, 0.0, 0.25), wrench=None) -> None:
        self.action_scale = ActionScale()
        self.start = np.asarray(pos, float)
        self.pos = self.start.copy()
        self.rot = Rotation.from_euler("x", np.pi)  # tool z pointing down
        self.wrench_value = None if wrench is None else np.asarray(wrench, float)
        self.sent: list[tuple[float, np.ndarray]] = []
        self.stop_times: list[float] = []
        self.faults = {"protective_stop": False, "emergency_stop": False}
        self.tick = 0
        self.lock = threading.Lock()

    def reset(self, seed: int | None = None) -> None:
        self.pos = self.start.copy()
        self.rot = Rotation.from_euler("x", np.pi)
        self.tick = 0

    def get_observation(self) -> dict[str, Any]:
        return {
            "state": np.zeros(len(spec.STATE_NAMES), np.float32),
            "instruction": "test",
            "tick": self.tick,
        }

    def send_action(self, action: np.ndarray) -> np.ndarray:
        a = validate_action(action)
        with self.lock:
            self.sent.append((time.monotonic(), a.copy()))
            self.pos = self.pos + a[:3] * self.action_scale.translation_m
            self.rot = Rotation.from_rotvec(a[3:6] * self.action_scale.rotation_rad) * self.rot
            self.tick += 1
        return a

    def stop(self) -> None:
        self.stop_times.append(time.monotonic())

    def status(self) -> dict[str, Any]:
        return {
            "connected": True,
            "done": False,
            "is_success": False,
            "gripper": 0.0,
            **self.faults,
        }

    def reference_pose(self):
        return self.pos.copy(), self.rot.as_quat()

    def wrench(self):
        return self.wrench_value


class QuickAgent:
    """A policy that answers at once with a constant small action (no observation keys)."""

    name, requires = "quick", frozenset()

    def reset(self, seed=None) -> None:
        pass

    def act(self, obs):
        return np.full(spec.ACTION_DIM, 0.1, np.float32)
