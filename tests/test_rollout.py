"""The one episode loop: order of subscriber calls, what a transition holds, max_steps."""

import gymnasium as gym
import numpy as np

import fdvla_gym  # noqa: F401
from fdvla_gym.envs.registration import env_id_for
from fdvla_gym.rollout import ExpertPolicy, Subscriber, run_episode


class Log(Subscriber):
    def __init__(self):
        self.events = []

    def on_episode_start(self, start):
        self.events.append(("start", start.seed))

    def on_step(self, step):
        self.events.append(("step", step.t, step.obs, step.next_obs, step.action))

    def on_episode_end(self, result):
        self.events.append(("end", result.steps, result.success))


def test_subscribers_see_every_transition_in_order():
    env = gym.make(env_id_for("PressButton"), obs_mode="state")
    log = Log()
    result = run_episode(env, ExpertPolicy(env), seed=5000, subscribers=[log])
    assert log.events[0] == ("start", 5000) and log.events[-1][0] == "end"
    steps = [e for e in log.events if e[0] == "step"]
    assert len(steps) == result.steps and [s[1] for s in steps] == list(range(result.steps))
    for before, after in zip(steps, steps[1:]):  # next_obs of step t is obs of step t + 1
        np.testing.assert_array_equal(before[3]["state"], after[2]["state"])
    assert result.success and result.terminated and log.events[-1] == ("end", result.steps, True)
    env.close()


def test_loop_matches_a_hand_written_one():
    env = gym.make(env_id_for("InsertPlug"), obs_mode="state")
    result = run_episode(env, ExpertPolicy(env), seed=5001)
    obs, _ = env.reset(seed=5001)
    expert = env.unwrapped.make_expert(seed=5001)
    total, steps = 0.0, 0
    while True:
        action = np.asarray(expert.act(obs), dtype=np.float32)  # as ExpertPolicy (and datasets)
        obs, reward, terminated, truncated, info = env.step(action)
        total, steps = total + reward, steps + 1
        if terminated or truncated:
            break
    assert (result.steps, result.success) == (steps, info["is_success"])
    assert result.total_reward == total
    env.close()


def test_max_steps_truncates():
    env = gym.make(env_id_for("CleanWhiteboard"), obs_mode="state")
    log = Log()
    result = run_episode(env, ExpertPolicy(env, "blind"), seed=5000, subscribers=[log], max_steps=7)
    assert result.steps == 7 and result.truncated and not result.terminated
    assert sum(e[0] == "step" for e in log.events) == 7
    env.close()
