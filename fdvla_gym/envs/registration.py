"""The one place where env ids are registered with Gymnasium."""

from __future__ import annotations

import gymnasium as gym

from fdvla_gym.spec import CONTROL_HZ, TASK_NAMES

# Episode lengths in control steps at CONTROL_HZ (20 Hz).
MAX_EPISODE_STEPS: dict[str, int] = {"InsertPlug": 200, "CleanWhiteboard": 300, "PressButton": 150}

ENV_IDS: tuple[str, ...] = tuple(f"fdvla_gym/{name}-v0" for name in TASK_NAMES)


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


def env_id_for(task: str) -> str:
    """Map ``InsertPlug`` / ``insert_plug`` / ``fdvla_gym/InsertPlug-v0`` to the registered id."""
    key = task.strip()
    if key in ENV_IDS:
        return key
    norm = key.replace("_", "").replace("-", "").lower()
    for name, env_id in zip(TASK_NAMES, ENV_IDS):
        if norm in (name.lower(), f"{name.lower()}v0"):
            return env_id
    raise ValueError(
        f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)} (or ids {', '.join(ENV_IDS)})"
    )
