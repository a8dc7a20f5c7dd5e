"""The safety layer: nothing outside its limits reaches the robot (property tests), force and
watchdog latches, the software e-stop, and latches that hold until an explicit re-arm."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _deploy_helpers import KinematicRobot
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fdvla_gym import spec
from fdvla_gym.deploy.safety import SafetyLayer, SafetyLimits

LIMITS = dict(cone_axis=(0.0, 0.0, -1.0), watchdog_timeout_s=30.0)
EPS = 1e-6

finite = st.floats(-1e6, 1e6, allow_nan=False)
anything = st.floats(allow_nan=True, allow_infinity=True, width=32)
actions = st.one_of(
    st.lists(finite, min_size=7, max_size=7).map(np.array),
    st.lists(anything, min_size=7, max_size=7).map(np.array),
    st.lists(st.floats(-1, 1), min_size=7, max_size=7).map(np.array),
    st.lists(finite, min_size=0, max_size=12).map(np.array),  # wrong shapes
    st.sampled_from([None, "left", {"dx": 1}, [[0.0] * 7]]),
)


def _check_sent(layer: SafetyLayer, robot: KinematicRobot, pos0, rot0) -> None:
    lim = layer.limits
    _, a = robot.sent[-1]
    assert a.shape == (spec.ACTION_DIM,) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    delta = a[:3] * robot.action_scale.translation_m
    rot = a[3:6] * robot.action_scale.rotation_rad
    assert np.linalg.norm(delta) <= lim.max_step_translation_m + EPS
    assert np.linalg.norm(rot) <= lim.max_step_rotation_rad + EPS
    lo = np.minimum(lim.workspace_low, pos0) - EPS
    hi = np.maximum(lim.workspace_high, pos0) + EPS
    assert (robot.pos >= lo).all() and (robot.pos <= hi).all()
    before = layer.tilt(rot0)
    assert layer.tilt(robot.rot) <= max(lim.cone_half_angle_rad, before) + 1e-4


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    action=actions,
    pos=st.lists(st.floats(-0.2, 1.0), min_size=3, max_size=3),
    tilt=st.lists(st.floats(-1.2, 1.2), min_size=3, max_size=3),
    force=st.floats(0, 100),
    torque=st.floats(0, 15),
)
def test_no_action_outside_the_limits_ever_reaches_the_robot(action, pos, tilt, force, torque):
    robot = KinematicRobot(pos=pos, wrench=[0.0, 0.0, force, torque, 0.0, 0.0])
    rot0 = Rotation.from_rotvec(tilt) * Rotation.from_euler("x", np.pi)
    layer = SafetyLayer(robot, SafetyLimits(**LIMITS))
    layer.reset()
    robot.rot = rot0
    try:
        layer.send_action(action)
        lim = layer.limits
        if force >= lim.force_hard_n or torque >= lim.torque_hard_nm:
            assert not robot.sent and layer.latched is not None
            assert layer.latched.kind in ("force_limit", "torque_limit")
            return
        assert len(robot.sent) == 1
        _check_sent(layer, robot, np.asarray(pos), rot0)
    finally:
        layer.close()


@pytest.mark.parametrize(
    "push",
    [
        [1, 1, 1, 1, 1, 1, 0],
        [-1, -1, -1, -1, 0, 0, 0],
        [1e9, -1e9, 1e9, 1e9, -1e9, 1e9, 1],
    ],
)
def test_adversarial_pushes_stay_in_the_box_and_the_cone(push):
    robot = KinematicRobot()
    layer = SafetyLayer(robot, SafetyLimits(**LIMITS))
    layer.reset()
    try:
        for _ in range(400):
            pos0, rot0 = robot.pos.copy(), robot.rot
            layer.send_action(np.array(push, float))
            _check_sent(layer, robot, pos0, rot0)
        lim = layer.limits
        assert (robot.pos >= lim.workspace_low - EPS).all() and (
            robot.pos <= lim.workspace_high + EPS
        ).all()
        assert layer.tilt(robot.rot) <= lim.cone_half_angle_rad + 1e-4
        kinds = {e.kind for e in layer.events}
        assert "workspace_clamped" in kinds and "orientation_limited" in kinds
    finally:
        layer.close()


def test_rejected_actions_become_hold_still_and_are_events():
    robot = KinematicRobot()
    layer = SafetyLayer(robot, SafetyLimits(**LIMITS))
    layer.reset()
    sent = layer.send_action(np.array([np.nan, 0, 0, 0, 0, 0, 0]))
    np.testing.assert_array_equal(sent, robot.hold_action())
    np.testing.assert_array_equal(robot.pos, robot.start)
    assert layer.events[-1].kind == "rejected_action"
    layer.close()


def test_soft_force_limit_scales_the_motion_down():
    lim = SafetyLimits(**LIMITS)
    mid = 0.5 * (lim.force_soft_n + lim.force_hard_n)
    robot = KinematicRobot(wrench=[0.0, 0.0, mid, 0.0, 0.0, 0.0])
    layer = SafetyLayer(robot, lim)
    layer.reset()
    sent = layer.send_action(np.array([0.5, 0, 0, 0, 0, 0, 0], np.float32))
    assert sent[0] == pytest.approx(0.25, rel=1e-5)  # half way between soft and hard: x0.5
    assert layer.latched is None and layer.events[-1].kind == "force_scaled"
    layer.close()


def test_force_spike_latches_and_stays_latched_until_rearmed():
    robot = KinematicRobot(wrench=np.zeros(6))
    layer = SafetyLayer(robot, SafetyLimits(**LIMITS))
    layer.reset()
    layer.send_action(np.full(7, 0.1))
    assert len(robot.sent) == 1
    robot.wrench_value = np.array([0.0, 0.0, 80.0, 0.0, 0.0, 0.0])  # spike
    layer.send_action(np.full(7, 0.1))
    assert layer.latched.kind == "force_limit" and len(robot.stop_times) == 1
    robot.wrench_value = np.zeros(6)  # the spike is gone: still latched
    for _ in range(5):
        sent = layer.send_action(np.full(7, 0.1))
        np.testing.assert_array_equal(sent, robot.hold_action())
    layer.reset(seed=1)  # a new episode does not clear a latch either
    layer.send_action(np.full(7, 0.1))
    assert len(robot.sent) == 1 and layer.latched.kind == "force_limit"
    layer.rearm()
    layer.send_action(np.full(7, 0.1))
    assert len(robot.sent) == 2 and layer.latched is None
    assert [e.kind for e in layer.events if e.kind in ("force_limit", "rearmed")] == [
        "force_limit",
        "rearmed",
    ]
    layer.close()


def test_watchdog_stops_and_latches_when_actions_stop_coming():
    robot = KinematicRobot()
    layer = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=0.1))
    layer.reset()
    layer.send_action(np.zeros(7))
    deadline = time.monotonic() + 3.0
    while layer.latched is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert layer.latched is not None and layer.latched.kind == "watchdog"
    assert robot.stop_times and robot.stop_times[0] - robot.sent[0][0] < 0.1 + 0.2
    layer.send_action(np.full(7, 0.5))  # fresh actions do not clear it
    assert len(robot.sent) == 1
    layer.rearm()
    layer.send_action(np.full(7, 0.5))
    assert len(robot.sent) == 2
    layer.close()


def test_watchdog_is_quiet_while_idle_between_episodes():
    robot = KinematicRobot()
    layer = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=0.05))
    layer.reset()
    layer.send_action(np.zeros(7))
    layer.idle()
    time.sleep(0.3)
    assert layer.latched is None
    layer.close()


def test_software_estop_latches():
    robot = KinematicRobot()
    layer = SafetyLayer(robot, SafetyLimits(**LIMITS))
    layer.reset()
    layer.estop()
    assert layer.latched.kind == "estop" and robot.stop_times
    layer.send_action(np.full(7, 0.2))
    assert not robot.sent
    layer.rearm()
    layer.send_action(np.full(7, 0.2))
    assert len(robot.sent) == 1
    layer.close()


def test_robot_protective_stop_latches_and_blocks_rearm_until_cleared():
    robot = KinematicRobot()
    layer = SafetyLayer(robot, SafetyLimits(**LIMITS))
    layer.reset()
    robot.faults["protective_stop"] = True
    layer.send_action(np.full(7, 0.2))
    assert layer.latched.kind == "robot_fault" and not robot.sent
    with pytest.raises(RuntimeError, match="protective_stop"):
        layer.rearm()
    robot.faults["protective_stop"] = False
    layer.rearm()
    layer.send_action(np.full(7, 0.2))
    assert len(robot.sent) == 1
    layer.close()


def test_limits_are_validated():
    with pytest.raises(ValueError, match="soft < hard"):
        SafetyLimits(force_soft_n=50, force_hard_n=40)
    with pytest.raises(ValueError, match="workspace_low"):
        SafetyLimits(workspace_low=(1, 1, 1), workspace_high=(0, 0, 0))
