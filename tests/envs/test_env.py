"""Env contract: seeding, action validation, long rollouts, appearance modes."""

import gymnasium as gym
import numpy as np
import pytest

from fdvla_gym import ENV_IDS


def _flatten(obs, prefix=""):
    out = {}
    for key, value in obs.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _rollout(env_id, seed, steps=20, **kwargs):
    env = gym.make(env_id, image_size=32, **kwargs)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    frames = [_flatten(obs)]
    for _ in range(steps):
        obs, *_ = env.step(env.action_space.sample())
        frames.append(_flatten(obs))
    env.close()
    return frames


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_observations_bitwise(env_id):
    a = _rollout(env_id, seed=5)
    b = _rollout(env_id, seed=5)
    for fa, fb in zip(a, b):
        assert fa.keys() == fb.keys()
        for key in fa:
            if isinstance(fa[key], np.ndarray):
                assert fa[key].tobytes() == fb[key].tobytes(), key
            else:
                assert fa[key] == fb[key]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_different_seeds_differ(env_id):
    a = _rollout(env_id, seed=1, steps=2)
    b = _rollout(env_id, seed=2, steps=2)
    assert not np.array_equal(a[0]["state"], b[0]["state"])
    assert not np.array_equal(a[0]["images.main"], b[0]["images.main"])
    assert not np.array_equal(a[-1]["force"], b[-1]["force"])


@pytest.mark.parametrize(
    "action, message",
    [
        (np.full(7, np.nan), "non-finite"),
        (np.array([0, 0, np.inf, 0, 0, 0, 0.0]), "non-finite"),
        (np.zeros(6), r"shape \(7,\)"),
        (np.zeros((1, 7)), r"shape \(7,\)"),
        ("forward", "numeric"),
    ],
)
def test_bad_actions_raise_value_error(action, message):
    env = gym.make(ENV_IDS[0], obs_mode="state")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.unwrapped.step(action)
    env.close()


def test_out_of_range_actions_are_clipped():
    env = gym.make(ENV_IDS[2], obs_mode="state")
    env.reset(seed=0)
    robot = env.unwrapped.robot
    before = robot.target_pos.copy()
    env.step(np.array([100.0, 0, 0, 0, 0, 0, 0]))
    assert robot.target_pos[0] - before[0] == pytest.approx(0.015, abs=1e-9)
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_long_random_rollout_stays_finite(env_id):
    env = gym.make(env_id, obs_mode="state", max_episode_steps=None)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for step in range(2000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.all(np.isfinite(obs["state"])) and np.all(np.isfinite(obs["force"])), step
        assert np.isfinite(reward)
        if terminated:
            obs, _ = env.reset()
    env.close()


@pytest.mark.parametrize("mode", ["novel_background", "visual_perturbation"])
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_appearance_changes_images_not_task_state(env_id, mode):
    base = gym.make(env_id, image_size=48)
    other = gym.make(env_id, image_size=48, appearance=mode)
    obs_a, _ = base.reset(seed=11)
    obs_b, _ = other.reset(seed=11)
    assert np.array_equal(obs_a["state"], obs_b["state"])
    assert base.unwrapped.task.params == other.unwrapped.task.params
    assert np.abs(obs_a["images"]["main"].astype(int) - obs_b["images"]["main"]).mean() > 3.0
    action = np.zeros(7)
    action[2] = -0.3
    for _ in range(3):
        obs_a, *_ = base.step(action)
        obs_b, *_ = other.step(action)
    assert np.array_equal(obs_a["state"], obs_b["state"])
    base.close()
    other.close()


def test_render_rgb_array():
    env = gym.make(ENV_IDS[0], render_mode="rgb_array", obs_mode="state")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    env.close()


def _expert_states(env, seed, steps=40):
    obs, _ = env.reset(seed=seed)
    expert = env.unwrapped.make_expert(seed=seed)
    states = [obs["state"]]
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        states.append(obs["state"])
        if terminated or truncated:
            break
    return np.array(states)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_does_not_depend_on_earlier_episodes(env_id):
    """A seed replays bitwise in a fresh env and in one that already ran contact-rich episodes."""
    fresh = gym.make(env_id, obs_mode="state")
    used = gym.make(env_id, obs_mode="state")
    for seed in (1, 2):
        _expert_states(used, seed, steps=60)
    assert np.array_equal(_expert_states(fresh, 7), _expert_states(used, 7))
    fresh.close()
    used.close()
