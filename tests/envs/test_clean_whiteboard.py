"""CleanWhiteboard: erasing needs force, the force expert succeeds, reset restores the marks."""

from __future__ import annotations

import numpy as np
import pytest

from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.tasks.base import DOWN_QUAT
from fdvla_gym.envs.tasks.clean_whiteboard import (
    BOARD_RGBA,
    ERASE_FORCE_N,
    ERASE_FORCE_RANGE,
    N_MARKS,
    NOMINAL_SURFACE_Z,
    SURFACE_Z_RANGE,
    CleanWhiteboardEnv,
)


@pytest.fixture(scope="module")
def env():
    e = CleanWhiteboardEnv(obs_mode="state")
    yield e
    e.close()


def _drive(env, target, steps, max_step=0.004):
    """Move the controller target toward ``target`` (slowly, no impact) and hold it."""
    robot = env.robot
    info = {}
    for _ in range(steps):
        delta = np.asarray(target) - robot.target_pos
        norm = np.linalg.norm(delta)
        if norm > max_step:
            delta = delta / norm * max_step
        action = np.zeros(7)
        action[:3] = delta / robot.max_translation_m
        action[3:6] = np.clip(
            geo.quat_error(DOWN_QUAT, robot.target_quat) / robot.max_rotation_rad, -1, 1
        )
        _, _, _, _, info = env.step(np.clip(action, -1, 1))
    return info


def _over_mark(env, seed, dz, settle=15):
    """Reset, then bring the eraser over mark 0 with the target ``dz`` above the surface."""
    env.reset(seed=seed)
    task = env.task
    mark = task.mark_pos[0]
    _drive(env, [mark[0], mark[1], task.surface_z + 0.03], 40, max_step=0.012)
    _drive(env, [mark[0], mark[1], task.surface_z + 0.003], 25, max_step=0.003)  # come to rest
    task.max_normal_force = 0.0
    # creep down (a fast arm hitting the board presses hard for a moment: that erases too)
    info = _drive(env, [mark[0], mark[1], task.surface_z + dz], settle, max_step=0.0003)
    return task, info


def test_spaces_metrics_and_instruction(env):
    obs, info = env.reset(seed=0)
    assert obs["instruction"] == "clean the whiteboard"
    assert env.observation_space.contains(obs)
    for key in ("erased_fraction", "marks_remaining", "normal_force_n", "is_success"):
        assert key in info
    assert info["marks_remaining"] == N_MARKS and info["erased_fraction"] == 0.0
    assert abs(env.task.surface_z - NOMINAL_SURFACE_Z) <= SURFACE_Z_RANGE


def test_hovering_erases_nothing(env):
    task, info = _over_mark(env, seed=1, dz=0.002)
    assert task.footprint_mask()[0]  # the felt is right over the mark...
    assert task.max_normal_force == 0.0
    assert info["marks_remaining"] == N_MARKS  # ...but without contact nothing is erased


def test_light_touch_erases_nothing(env):
    task, info = _over_mark(env, seed=1, dz=-0.003, settle=30)
    assert task.footprint_mask()[0]
    assert 0.0 < info["normal_force_n"] < ERASE_FORCE_N  # touching, but too lightly
    assert info["marks_remaining"] == N_MARKS


def _press_in_band(env, seed):
    """Over mark 0, creep down until the 100 ms contact force is inside the erase band."""
    task, info = _over_mark(env, seed=seed, dz=0.0, settle=5)
    mark = task.mark_pos[0]
    z = task.surface_z
    while info["normal_force_n"] < sum(ERASE_FORCE_RANGE) / 2 and z > task.surface_z - 0.03:
        z -= 0.0003
        info = _drive(env, [mark[0], mark[1], z], 1, max_step=0.0003)
    return task, info, z


def test_pressing_without_wiping_erases_nothing(env):
    task, info, z = _press_in_band(env, seed=1)
    info = _drive(env, env.robot.target_pos, 10)  # hold still: a dab, not a wipe
    assert ERASE_FORCE_RANGE[0] <= info["normal_force_n"] <= ERASE_FORCE_RANGE[1]
    assert task.footprint_mask()[0] and info["marks_remaining"] == N_MARKS


def test_wiping_in_the_band_erases_under_the_felt(env):
    task, info, z = _press_in_band(env, seed=1)
    start = env.robot.target_pos.copy()
    for k in range(12):  # small strokes back and forth over the mark (2 cm/s)
        target = start + np.array([0.003 * (1 if k % 2 == 0 else -1), 0.0, 0.0])
        info = _drive(env, target, 3, max_step=0.001)
    assert task.erased[0] and info["marks_remaining"] < N_MARKS
    # only marks the felt passed over are erased, and they take the board colour
    near = np.abs(task.mark_pos[:, :2] - start[:2]) <= np.array([0.025 + 0.004, 0.04 + 0.004])
    assert not (task.erased & ~near.all(axis=1)).any()
    np.testing.assert_allclose(env.sim.visual_rgba(task.marks[0]), BOARD_RGBA, atol=1e-6)


def _run_expert(env, seed, use_force=True, max_steps=300):
    obs, info = env.reset(seed=seed)
    expert = env.make_expert(seed=seed, use_force=use_force)
    steps = 0
    while steps < max_steps:
        obs, _, terminated, _, info = env.step(expert.act(obs))
        steps += 1
        if terminated:
            break
    return info, steps


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_force_expert_succeeds(env, seed):
    info, steps = _run_expert(env, seed)
    assert info["is_success"], info
    assert info["erased_fraction"] == 1.0 and info["marks_remaining"] == 0
    assert steps < 300


def test_reset_restores_all_marks(env):
    info, _ = _run_expert(env, seed=3)
    assert info["marks_remaining"] == 0
    _, info = env.reset(seed=3)
    task = env.task
    assert info["marks_remaining"] == N_MARKS and not info["is_success"]
    for body, rgba in zip(task.marks, task.mark_rgba, strict=True):
        np.testing.assert_allclose(env.sim.visual_rgba(body), rgba, atol=1e-6)
    # same seed, same scene
    first = task.mark_pos.copy()
    env.reset(seed=3)
    np.testing.assert_allclose(task.mark_pos, first)


def test_board_height_is_randomised(env):
    heights = []
    for seed in range(8):
        env.reset(seed=seed)
        heights.append(env.task.surface_z)
    assert np.ptp(heights) > 0.015


@pytest.mark.slow
def test_success_rates_statistics(env, request):
    # not run by default (minutes): ``pytest -m slow tests/envs/test_clean_whiteboard.py``
    if "slow" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("statistical check; run with -m slow")
    force = sum(_run_expert(env, s)[0]["is_success"] for s in range(100))
    open_loop = sum(_run_expert(env, s, use_force=False)[0]["is_success"] for s in range(100))
    rng = np.random.default_rng(0)
    random_ok = 0
    for s in range(20):
        env.reset(seed=s)
        for _ in range(300):
            _, _, terminated, _, info = env.step(rng.uniform(-1, 1, 7))
            if terminated:
                break
        random_ok += info["is_success"]
    assert force >= 95
    assert open_loop <= force - 15
    assert random_ok == 0
