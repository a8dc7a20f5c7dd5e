"""A shadow expert labels states that something else brought the arm to (DAgger's labeller)."""

import numpy as np
import pytest

from fdvla_gym.agent_env import make_env

SEED = 4


@pytest.fixture
def env():
    e = make_env("fdvla_gym/PressButton-v1", obs_mode="state")
    yield e
    e.close()


def _drive(env, expert, goal, steps, max_step=0.004):
    """Move the arm toward ``goal`` with our own actions; the expert only labels. Returns the
    last label."""
    label = None
    for _ in range(steps):
        label = expert.act({})
        env.step(expert.orientation_hold(expert.move_toward(goal, max_step)))
    return label


def _cap(env):
    task = env.unwrapped.task
    pos, _ = task.sim.body_pose(task.button)
    return np.array([pos[0], pos[1], task.cap_top_z()])


def test_a_press_the_learner_started_goes_on_slowly_from_its_depth(env):
    env.reset(seed=SEED)
    expert = env.unwrapped.make_expert(seed=SEED, shadow=True)
    cap = _cap(env)
    _drive(env, expert, cap + [0, 0, 0.01], 60)  # straight above, skipping the expert's hover
    label = _drive(env, expert, cap - [0, 0, 0.003], 10)
    assert expert.phase == "press"
    robot = env.unwrapped.robot
    assert expert.press_offset == pytest.approx(cap[2] - robot.target_pos[2], abs=1e-3)
    # one more slow step down (<= 0.6 mm of the 15 mm action scale), no lateral motion
    assert -0.6e-3 / 0.015 <= label[2] < 0 and np.abs(label[:2]).max() < 0.01


def test_without_shadow_the_expert_keeps_its_own_history(env):
    env.reset(seed=SEED)
    expert = env.unwrapped.make_expert(seed=SEED)
    cap = _cap(env)
    _drive(env, expert, cap + [0, 0, 0.01], 60)
    _drive(env, expert, cap - [0, 0, 0.003], 10)
    assert expert.phase == "approach"  # it never reached its own hover point


def test_a_latched_button_is_let_go_of(env):
    env.reset(seed=SEED)
    expert = env.unwrapped.make_expert(seed=SEED, shadow=True)
    cap = _cap(env)
    _drive(env, expert, cap + [0, 0, 0.01], 60)
    task = env.unwrapped.task
    for _ in range(150):  # push on until the latch gives
        if task.latched:
            break
        _drive(env, expert, env.unwrapped.robot.target_pos - [0, 0, 0.0008], 1)
    assert task.latched
    label = expert.act({})
    assert expert.phase == "release" and label[2] > 0.3  # up, quickly


def test_off_the_cap_the_approach_starts_again(env):
    env.reset(seed=SEED)
    expert = env.unwrapped.make_expert(seed=SEED, shadow=True)
    cap = _cap(env)
    _drive(env, expert, cap + [0, 0, 0.01], 60)
    _drive(env, expert, cap - [0, 0, 0.002], 8)
    assert expert.phase == "press"
    label = _drive(env, expert, cap + [0.03, 0, 0.005], 15)  # the learner slid off the cap
    assert expert.phase == "approach"
    assert label[0] < 0 and label[2] > 0  # back over the cap and up to the hover height
