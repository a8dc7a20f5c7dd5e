"""InsertPlug: seating detection, metrics, and force making the difference (estimate error > clearance)."""

import gymnasium as gym
import numpy as np
import pytest

from fdvla_gym.envs.tasks.insert_plug import (
    CLEARANCE_M,
    HOLE_DEPTH_M,
    SEAT_TOLERANCE_M,
    InsertPlugEnv,
)

ENV_ID = "fdvla_gym/InsertPlug-v1"
METRICS = ("insertion_depth_m", "max_insertion_depth_m", "lateral_error_m", "tilt_deg", "seated")


def run_expert(env, seed, expert_seed=None, use_force=True, max_steps=200):
    obs, info = env.reset(seed=seed)
    strategy = "force" if use_force else "blind"  # blind: the plunge
    expert = env.make_expert(seed=seed if expert_seed is None else expert_seed, strategy=strategy)
    for _ in range(max_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return info, expert


@pytest.fixture(scope="module")
def env():
    e = InsertPlugEnv(obs_mode="state")
    yield e
    e.close()


def test_metrics_and_instruction_present(env):
    obs, info = env.reset(seed=0)
    assert obs["instruction"] == "insert the plug into the socket"
    for key in METRICS:
        assert key in info, key
    assert info["insertion_depth_m"] == 0.0 and not info["seated"] and not info["is_success"]
    _, reward, _, _, info = env.step(np.zeros(7))
    assert np.isfinite(reward)
    for key in METRICS:
        assert key in info, key


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_force_expert_seats_the_plug(env, seed):
    info, expert = run_expert(env, seed)
    assert info["is_success"] and info["seated"], (seed, expert.phase, info["insertion_depth_m"])
    assert info["insertion_depth_m"] >= HOLE_DEPTH_M - SEAT_TOLERANCE_M
    assert info["lateral_error_m"] < 0.003
    assert info["tilt_deg"] < 3.0


def _expert_seed_with_large_error(env, seed, at_least):
    env.reset(seed=seed)
    for expert_seed in range(200):
        expert = env.make_expert(seed=expert_seed)
        if np.min(np.abs(expert.estimate_error)) > at_least:  # off on both axes
            return expert_seed
    raise AssertionError("no expert seed with a large estimation error")


def test_open_loop_fails_when_estimate_error_exceeds_clearance(env):
    seed = 4
    expert_seed = _expert_seed_with_large_error(env, seed, CLEARANCE_M + 0.001)
    info, expert = run_expert(env, seed, expert_seed, use_force=False)
    assert not info["is_success"] and not info["seated"]
    assert info["max_insertion_depth_m"] < 0.002  # stuck on the rim
    # the same estimate with force: found by the search and seated
    info, expert = run_expert(env, seed, expert_seed, use_force=True)
    assert info["is_success"], (expert.phase, info["max_insertion_depth_m"])


def test_resting_on_the_rim_is_not_seated(env):
    env.reset(seed=5)
    task = env.task
    hole = task.socket_position()
    # from above, the tip pushed onto the rim 6 mm beside the hole centre: it stays on the rim
    expert = env.make_expert(seed=0)
    for step in range(40):
        target = hole + np.array([CLEARANCE_M + 0.0045, 0.0, 0.01 if step < 20 else -0.003])
        info = env.step(expert.orientation_hold(expert.move_toward(target, 0.005)))[-1]
    tcp, _ = env.robot.tcp_pose()
    assert abs(tcp[2] - hole[2]) < 0.002  # resting on the rim, pushed by the controller
    assert info["insertion_depth_m"] == 0.0 and not info["seated"] and not info["is_success"]


def test_random_policy_does_not_succeed():
    env = gym.make(ENV_ID, obs_mode="state")
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(60):
        *_, terminated, truncated, info = env.step(env.action_space.sample())
        assert not info["is_success"]
        if terminated or truncated:
            break
    env.close()


def _rate(seeds, use_force=True, random=False):
    env = gym.make(ENV_ID, obs_mode="state")
    env.action_space.seed(0)
    wins = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        expert = env.unwrapped.make_expert(seed=seed, strategy="force" if use_force else "blind")
        while True:
            action = env.action_space.sample() if random else expert.act(obs)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        wins.append(bool(info["is_success"]))
    env.close()
    return float(np.mean(wins))


@pytest.mark.slow
def test_statistical_rates():
    force = _rate(range(5000, 5100))
    blind = _rate(range(5000, 5100), use_force=False)
    assert force >= 0.95, force
    assert blind <= 0.4, (force, blind)
    assert _rate(range(20), random=True) == 0.0
