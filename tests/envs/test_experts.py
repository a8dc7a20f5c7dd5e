"""Scripted experts solve their tasks, random actions do not, and force is informative."""

import gymnasium as gym
import numpy as np
import pytest

from fdvla_gym import ENV_IDS


def run_expert(env, seed, use_force=True):
    obs, info = env.reset(seed=seed)
    expert = env.unwrapped.make_expert(seed=seed, use_force=use_force)
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            return bool(info["is_success"])


def success_rate(env_id, seeds, use_force=True):
    env = gym.make(env_id, obs_mode="state")
    wins = [run_expert(env, s, use_force) for s in seeds]
    env.close()
    return float(np.mean(wins))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_expert_succeeds_on_first_seeds(env_id):
    assert success_rate(env_id, range(5)) == 1.0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_expert_is_deterministic(env_id):
    env = gym.make(env_id, obs_mode="state")
    traces = []
    for _ in range(2):
        obs, _ = env.reset(seed=3)
        expert = env.unwrapped.make_expert(seed=3)
        actions = [expert.act(obs)]
        for _ in range(15):
            obs, *_ = env.step(actions[-1])
            actions.append(expert.act(obs))
        traces.append(np.array(actions))
    assert np.array_equal(traces[0], traces[1])
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_expert_success_rate_at_least_95_percent(env_id):
    assert success_rate(env_id, range(100)) >= 0.95


# PressButton-v1's known defect: force buys less than 20 points over a blind agent that looks
RETRYING_BLIND_LATCHES = pytest.mark.xfail(
    strict=True,
    reason="PressButton-v1: a force-blind press that looks whether the cap stayed down and "
    "presses deeper if not latches ~80 % (seeds 0-39: 32/40)",
)


@pytest.mark.slow
@pytest.mark.parametrize(
    "env_id",
    [pytest.param(e, marks=RETRYING_BLIND_LATCHES) if "PressButton" in e else e for e in ENV_IDS],
)
def test_force_is_informative(env_id):
    seeds = range(40)
    with_force = success_rate(env_id, seeds, use_force=True)
    blind = success_rate(env_id, seeds, use_force=False)
    assert with_force - blind >= 0.2, (with_force, blind)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_random_policy_never_succeeds(env_id):
    env = gym.make(env_id, obs_mode="state")
    env.action_space.seed(0)
    for seed in range(20):
        env.reset(seed=seed)
        while True:
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            if terminated or truncated:
                break
        assert not info["is_success"], seed
    env.close()
