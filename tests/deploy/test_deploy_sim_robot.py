"""SimRobot: exactly the env's observation, and the injected latency / delay / frame drops."""

from __future__ import annotations

import numpy as np
import pytest

from fdvla_gym.deploy.robots.base import check_observation
from fdvla_gym.deploy.robots.sim import SimRobot

pytestmark = pytest.mark.timeout(120)


def _run(robot: SimRobot, actions) -> list[dict]:
    robot.reset(seed=5)
    seen = [robot.get_observation()]
    for a in actions:
        robot.send_action(a)
        seen.append(robot.get_observation())
    return seen


UP = np.array([0, 0, 1.0, 0, 0, 0, 0], np.float32)


def test_observation_is_exactly_the_envs():
    import gymnasium as gym

    robot = SimRobot("PressButton", obs_mode="rgb", image_size=32)
    robot.reset(seed=3)
    obs = robot.get_observation()
    check_observation(obs, robot.observation_space)
    env = gym.make(robot.env_id, obs_mode="rgb", image_size=32)
    ref, _ = env.reset(seed=3)
    for key in ("state", "force"):
        np.testing.assert_array_equal(obs[key], ref[key])
    np.testing.assert_array_equal(obs["images"]["main"], ref["images"]["main"])
    sent = robot.send_action(np.array([2.0, 0, 0, 0, 0, 0, 0]))
    assert sent[0] == 1.0  # clipped: what was actually sent
    with pytest.raises(ValueError, match="non-finite"):
        robot.send_action(np.array([np.nan] * 7))
    env.close()
    robot.close()


def test_sensor_free_profile_has_no_force_key():
    robot = SimRobot("PressButton", obs_mode="state", force_sensor="none")
    robot.reset(seed=0)
    assert "force" not in robot.get_observation() and robot.wrench() is not None
    robot.close()


def test_observation_latency_returns_the_observation_of_that_long_ago():
    plain = _run(SimRobot("PressButton", obs_mode="state"), [UP] * 6)
    late = _run(SimRobot("PressButton", obs_mode="state", observation_latency_s=0.1), [UP] * 6)
    for k in range(2, 7):  # 100 ms = 2 control periods
        np.testing.assert_array_equal(late[k]["state"], plain[k - 2]["state"])
    np.testing.assert_array_equal(late[1]["state"], plain[0]["state"])


def test_action_delay_executes_actions_later():
    plain = SimRobot("PressButton", obs_mode="state")
    delayed = SimRobot("PressButton", obs_mode="state", action_delay_s=0.15)
    _run(plain, [UP] * 2)
    z_plain = plain.reference_pose()[0][2]
    _run(delayed, [UP] * 2)
    z0 = delayed.reference_pose()[0][2]
    delayed.reset(seed=5)
    start = delayed.reference_pose()[0][2]
    assert z0 == pytest.approx(start)  # after 2 steps nothing has moved yet (3 steps of delay)
    assert z_plain > start + 0.02
    _run(delayed, [UP] * 5)
    assert delayed.reference_pose()[0][2] == pytest.approx(z_plain, abs=1e-9)  # 2 of 5 executed


def test_dropped_camera_frames_repeat_the_previous_frame():
    robot = SimRobot("PressButton", obs_mode="rgb", image_size=32, frame_drop_prob=1.0)
    seen = _run(robot, [UP] * 3)
    for obs in seen[1:]:
        np.testing.assert_array_equal(obs["images"]["main"], seen[0]["images"]["main"])
    assert robot.frames_dropped == 6
    half = SimRobot("PressButton", obs_mode="rgb", image_size=32, frame_drop_prob=0.5)
    _run(half, [UP] * 20)
    assert 8 <= half.frames_dropped <= 32
    robot.close()
    half.close()


def test_injection_arguments_are_checked():
    with pytest.raises(ValueError, match="observation_latency_s"):
        SimRobot("PressButton", obs_mode="state", observation_latency_s=-1)
    with pytest.raises(ValueError, match="frame_drop_prob"):
        SimRobot("PressButton", obs_mode="state", frame_drop_prob=2)


def test_a_stopped_arm_settles_within_its_stopping_distance():
    """After a stop (a lost policy link, a latch) and hold-still actions the arm, moving at
    0.3 m/s, settles onto its last impedance target (which tracks the arm within ~2 mm) within
    about 10 ticks, and no further than 3 mm from where it was stopped; then it stays still."""
    robot = SimRobot("PressButton", obs_mode="state", max_episode_steps=10**4)
    try:
        robot.reset(seed=5)
        move = np.array([-1.0, 0, -0.3, 0, 0, 0, 0], np.float32)  # ~15 mm/step, free space
        for _ in range(6):
            robot.send_action(move)
        arm = robot.env.unwrapped.robot
        at_stop = np.asarray(arm.tcp_pose()[0], float)
        robot.stop()
        path = []
        for _ in range(30):
            robot.send_action(robot.hold_action())
            path.append(np.asarray(arm.tcp_pose()[0], float))
        path = np.asarray(path)
        assert np.linalg.norm(path - at_stop, axis=1).max() < 3e-3
        late = np.linalg.norm(np.diff(path[15:], axis=0), axis=1)
        assert late.max() < 5e-5  # at rest: < 0.05 mm per tick
        assert np.abs(robot.get_observation()["state"][6:12]).max() < 0.01  # joint speeds
    finally:
        robot.close()
