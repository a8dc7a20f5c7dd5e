"""The proprioceptive expert: contact from the encoders and its own commands, never the F/T sensor."""

import pytest

from fdvla_gym.agent_env import make_env
from fdvla_gym.rollout import ExpertPolicy, run_episode

PROPRIOCEPTIVE_TASKS = ["PressButton", "InsertPlug", "CleanWhiteboard"]


class _NoSensor(Exception):
    pass


@pytest.mark.parametrize("task", PROPRIOCEPTIVE_TASKS)
def test_it_succeeds_without_reading_the_force_sensor(task, monkeypatch):
    env = make_env(f"fdvla_gym/{task}-v1", obs_mode="state", force_sensor="none",
                   joint_torque="none")  # fmt: skip
    sensor = env.unwrapped.task.sensor

    def forbidden(*args, **kwargs):
        raise _NoSensor("the proprioceptive expert read the F/T sensor")

    try:
        env.reset(seed=0)
        monkeypatch.setattr(sensor, "measured_window", forbidden)
        results = [run_episode(env, ExpertPolicy(env, "proprioceptive"), seed) for seed in range(3)]
    finally:
        env.close()
    assert all(r.success for r in results)


def test_the_force_expert_does_read_it(monkeypatch):
    """The check above can fail: the force expert trips it."""
    env = make_env("fdvla_gym/PressButton-v1", obs_mode="state", force_sensor="none")
    try:
        env.reset(seed=0)

        def forbidden(*args, **kwargs):
            raise _NoSensor

        monkeypatch.setattr(env.unwrapped.task.sensor, "measured_window", forbidden)
        with pytest.raises(_NoSensor):
            run_episode(env, ExpertPolicy(env, "force"), 0)
    finally:
        env.close()
