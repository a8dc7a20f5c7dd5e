"""The one place where env ids are registered with Gymnasium."""

from __future__ import annotations

import re

import gymnasium as gym

from fdvla_gym.spec import CONTROL_HZ, TASK_NAMES

# Episode lengths in control steps at CONTROL_HZ (20 Hz).
MAX_EPISODE_STEPS: dict[str, int] = {"InsertPlug": 200, "CleanWhiteboard": 300, "PressButton": 150}

# v1: joint-torque sensing profiles, protective stop, force-dependent tasks, re-framed cameras
# (dynamics and state layout changed, so the ids moved on; v0 is gone).
ENV_VERSION = "v1"
ENV_IDS: tuple[str, ...] = tuple(f"fdvla_gym/{name}-{ENV_VERSION}" for name in TASK_NAMES)


def register_envs() -> None:
    for name, env_id in zip(TASK_NAMES, ENV_IDS):
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=f"fdvla_gym.envs.tasks:{name}Env",
            max_episode_steps=MAX_EPISODE_STEPS[name],
            kwargs={},
        )
    assert CONTROL_HZ > 0


def _norm(name: str) -> str:
    return re.sub(r"[^a-z0-9]", "", name.lower())


def task_name_for(task: str) -> str:
    """``"InsertPlug" | "insert_plug" | "fdvla_gym/InsertPlug-v1"`` -> ``"InsertPlug"``.

    Raises ``ValueError`` listing the valid names for an unknown task.
    """
    if not isinstance(task, str):
        raise ValueError(f"task must be a string, got {task!r}")
    key = re.sub(r"-v\d+$", "", task.strip().removeprefix("fdvla_gym/"))
    for name in TASK_NAMES:
        if _norm(name) == _norm(key):
            return name
    snake = [re.sub(r"(?<!^)(?=[A-Z])", "_", n).lower() for n in TASK_NAMES]
    raise ValueError(
        f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)} "
        f"(also {', '.join(snake)} or ids fdvla_gym/<Name>-{ENV_VERSION})"
    )


def env_id_for(task: str) -> str:
    """Map ``InsertPlug`` / ``insert_plug`` / ``fdvla_gym/InsertPlug-v1`` to the registered id."""
    return f"fdvla_gym/{task_name_for(task)}-{ENV_VERSION}"
