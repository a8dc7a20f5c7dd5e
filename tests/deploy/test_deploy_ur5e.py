"""UR5eRTDERobot against both fakes (recording and PyBullet closed loop), each injected fault,
and the real ur_rtde against 127.0.0.1 with nothing listening."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from fdvla_gym import spec
from fdvla_gym.deploy.client import DeployConnectionError
from fdvla_gym.deploy.robots.camera import FakeCamera
from fdvla_gym.deploy.robots.fake_rtde import PyBulletRTDE, RecordingRTDE
from fdvla_gym.deploy.robots.ur5e import UR5eRTDERobot, state_reader
from fdvla_gym.deploy.runtime import DeployRuntime
from fdvla_gym.deploy.safety import SafetyLayer, SafetyLimits

pytestmark = pytest.mark.timeout(120)
PERIOD = 1 / 20


def _robot(fake, **kw) -> UR5eRTDERobot:
    cams = {"main": FakeCamera(32), "wrist": FakeCamera(32)}
    robot = UR5eRTDERobot(
        "127.0.0.1", cameras=cams, control_factory=fake.factory, receive_factory=fake.factory, **kw
    )
    robot.connect()
    robot.reset(0)
    return robot


def _wait(cond, timeout=3.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.005)
    return cond()


@pytest.fixture
def recording():
    fake = RecordingRTDE()
    robot = _robot(fake)
    yield fake, robot
    robot.disconnect()


def test_connect_zeroes_the_force_sensor_and_the_observation_matches_the_env(recording):
    import gymnasium as gym

    import fdvla_gym  # noqa: F401
    from fdvla_gym.envs.registration import env_id_for

    fake, robot = recording
    assert fake.count("zeroFtSensor") >= 1
    obs = robot.get_observation()
    env = gym.make(env_id_for("PressButton"), obs_mode="rgb", image_size=32)
    space = env.observation_space
    env.close()
    assert set(obs) == set(space.spaces)
    assert obs["state"].shape == space["state"].shape and obs["state"].dtype == np.float32
    assert obs["force"].shape == space["force"].shape
    assert {k: v.shape for k, v in obs["images"].items()} == {
        "main": (32, 32, 3),
        "wrist": (32, 32, 3),
    }
    assert obs["instruction"] == "press the emergency stop button"
    names = list(spec.STATE_NAMES)
    np.testing.assert_allclose(
        obs["state"][names.index("tcp.x") : names.index("tcp.z") + 1], fake.pose[:3], atol=1e-6
    )
    qw = obs["state"][names.index("tcp.qw")]
    qx = obs["state"][names.index("tcp.qx")]
    assert abs(qx) == pytest.approx(1.0, abs=1e-6) and qw == pytest.approx(
        0.0, abs=1e-6
    )  # rotvec (pi, 0, 0)
    assert obs["state"][names.index("elbow.torque")] == pytest.approx(2.0)


def test_servoL_streams_at_500hz_towards_a_bounded_speed_capped_goal(recording):
    fake, robot = recording
    start = fake.pose[:3].copy()
    n0 = fake.count("servoL")
    t0 = time.monotonic()
    for _ in range(10):
        sent = robot.send_action(np.array([1.0, 0, 0, 0, 0, 0, 0.5]))
        time.sleep(PERIOD)
    elapsed = time.monotonic() - t0
    rate = (fake.count("servoL") - n0) / elapsed
    assert 300 < rate <= 520, rate  # ~500 Hz on a loaded CI machine
    poses = fake.servo_poses()
    steps = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)
    assert steps.max() <= robot.max_speed[0] * robot.servo_dt + 1e-9  # speed cap per servo tick
    goal, _ = robot.reference_pose()
    assert np.linalg.norm(goal - fake.pose[:3]) <= robot.max_goal_lead_m + 1e-9  # bounded lead
    assert fake.pose[0] > start[0] + 0.05
    assert sent[6] == pytest.approx(0.5) and robot.status()["gripper"] == pytest.approx(0.5)
    args = [a for n, a in fake.calls if n == "servoL"][-1]
    assert args[3] == pytest.approx(0.002)  # dt of the 500 Hz loop


def test_stop_halts_streaming_and_calls_servoStop(recording):
    fake, robot = recording
    robot.send_action(np.array([1.0, 0, 0, 0, 0, 0, 0]))
    time.sleep(0.05)
    robot.stop()
    assert fake.count("servoStop") == 1
    n = fake.count("servoL")
    time.sleep(0.05)
    assert fake.count("servoL") == n and robot.status()["stopped"]


def test_force_window_is_tool_frame_zeroed_and_shows_a_spike(recording):
    fake, robot = recording
    assert np.abs(robot.force_window_array()).max() < 1e-9
    fake.inject("force_spike", newtons=60.0)
    assert _wait(lambda: abs(robot.force_window_array()[-1, 2]) > 50)
    # tool z points down (rotvec (pi,0,0)): +60 N along base z is -60 N along tool z
    assert robot.force_window_array()[-1, 2] == pytest.approx(-60.0, abs=1e-6)


@pytest.mark.parametrize("fault", ["protective_stop", "force_spike", "disconnect"])
def test_each_fault_stops_and_latches_through_the_safety_layer(fault):
    fake = RecordingRTDE()
    robot = _robot(fake)
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=5))
    safe.reset(0)
    safe.send_action(np.array([0.5, 0, 0, 0, 0, 0, 0]))
    fake.inject(fault)
    if fault == "protective_stop":
        assert _wait(lambda: robot.status()["protective_stop"])
    elif fault == "force_spike":
        assert _wait(lambda: robot.wrench() is not None and np.linalg.norm(robot.wrench()[:3]) > 50)
    else:
        assert _wait(lambda: not robot.status()["connected"])
    n = fake.count("servoL")
    safe.send_action(np.array([0.5, 0, 0, 0, 0, 0, 0]))
    expected = {
        "protective_stop": "robot_fault",
        "force_spike": "force_limit",
        "disconnect": "robot_fault",
    }[fault]
    assert safe.latched is not None and safe.latched.kind == expected
    time.sleep(0.05)
    assert fake.count("servoL") == n  # nothing streamed after the fault
    fake.clear(fault)
    if fault != "disconnect":
        robot.reset(1)
        safe.rearm()
        safe.send_action(np.array([0.5, 0, 0, 0, 0, 0, 0]))
        assert _wait(lambda: fake.count("servoL") > n)
    safe.close()


def test_state_names_come_from_the_spec_and_unknown_names_are_refused():
    read = state_reader(["elbow.pos", "tcp.qw", "gripper"])
    raw = {
        "q": np.arange(6.0),
        "qd": np.zeros(6),
        "tau": np.zeros(6),
        "tcp": np.arange(7.0),
        "gripper": np.array([0.3]),
    }
    np.testing.assert_allclose(read(raw), [2.0, 6.0, 0.3])
    with pytest.raises(ValueError, match="'elbow.temperature'"):
        state_reader(["elbow.temperature"])


def test_closed_loop_on_the_pybullet_ur5e_moves_the_simulated_tcp():
    fake = PyBulletRTDE("PressButton", seed=0)
    robot = UR5eRTDERobot("127.0.0.1", control_factory=fake.factory, receive_factory=fake.factory)
    robot.connect()
    robot.reset(0)
    try:
        start = fake.tcp_position()
        for _ in range(15):
            robot.send_action(np.array([0, 0, 1.0, 0, 0, 0, 0]))  # up, away from the button
            time.sleep(PERIOD)
        assert _wait(lambda: fake.tcp_position()[2] > start[2] + 0.05)
        # the arm may still be rising (the stream runs in its own thread, slower on a busy
        # machine): the observed height lies between the sim's just before and just after
        before = fake.tcp_position()[2]
        obs = robot.get_observation()
        after = fake.tcp_position()[2]
        observed_z = obs["state"][list(spec.STATE_NAMES).index("tcp.z")]
        assert before - 2e-3 <= observed_z <= after + 2e-3
        assert "images" not in obs and obs["force"].shape == (spec.DEFAULT_FORCE_WINDOW, 6)
        fake.inject("protective_stop")
        assert _wait(lambda: robot.status()["protective_stop"])
        n = fake.count("servoL")
        z = fake.tcp_position()[2]
        time.sleep(0.1)
        assert fake.count("servoL") == n and fake.tcp_position()[2] == pytest.approx(z, abs=1e-4)
    finally:
        robot.disconnect()
        fake.close()


def test_closed_loop_runtime_with_safety_on_the_pybullet_ur5e_and_fault_injection():
    fake = PyBulletRTDE("PressButton", seed=1)
    robot = UR5eRTDERobot("127.0.0.1", control_factory=fake.factory, receive_factory=fake.factory)
    safe = SafetyLayer(robot, SafetyLimits(watchdog_timeout_s=5))
    robot.connect()

    class Up:
        name, requires = "up", frozenset()
        calls = 0

        def reset(self, seed=None):
            pass

        def act(self, obs):
            Up.calls += 1
            if Up.calls == 12:
                fake.inject("disconnect")
            return np.array([0, 0, 0.5, 0, 0, 0, 0], np.float32)

    runtime = DeployRuntime(Up(), safe, rate_hz=20, realtime=True, max_steps=40)
    result = runtime.run_episode(seed=0)
    runtime.close()
    assert result.latched == "robot_fault" and 12 <= result.steps < 40
    safe.close()
    fake.close()


def test_connection_failure_is_a_clean_error_naming_host_and_port():
    pytest.importorskip("rtde_receive")
    with socket.socket() as s:  # make sure nothing listens on the RTDE port here
        assert s.connect_ex(("127.0.0.1", 30004)) != 0
    robot = UR5eRTDERobot("127.0.0.1")
    with pytest.raises(
        DeployConnectionError, match=r"cannot connect to the UR5e at 127\.0\.0\.1:30004"
    ):
        robot.connect()
    with pytest.raises(DeployConnectionError, match="not connected"):
        robot.get_observation()


def test_fake_connection_failure_is_the_same_clean_error():
    fake = RecordingRTDE()
    fake.inject("disconnect")
    robot = UR5eRTDERobot("127.0.0.1", control_factory=fake.factory, receive_factory=fake.factory)
    with pytest.raises(DeployConnectionError, match=r"127\.0\.0\.1:30004"):
        robot.connect()


def test_opencv_camera_crops_resizes_and_converts_bgr_lazily(monkeypatch):
    import sys
    import types

    from fdvla_gym.deploy.robots.camera import OpenCVCamera

    frame = np.zeros((48, 64, 3), np.uint8)
    frame[:, :, 0] = 200  # blue in OpenCV's BGR order
    frame[:, :8] = 0  # the left border, cropped away

    class Capture:
        def __init__(self, source):
            self.source, self.released = source, False

        def isOpened(self):  # noqa: N802
            return True

        def read(self):
            return True, frame

        def release(self):
            self.released = True

    fake_cv2 = types.SimpleNamespace(
        VideoCapture=Capture, INTER_AREA=3,
        resize=lambda img, size, interpolation: img[: size[1], : size[0]],
    )  # fmt: skip
    camera = OpenCVCamera(0, size=32)
    assert camera._cap is None  # nothing opened (cv2 not even imported) before the first read
    monkeypatch.setitem(sys.modules, "cv2", fake_cv2)
    img = camera.read()
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    assert (img[..., 2] == 200).all() and (img[..., 0] == 0).all()  # RGB now; border cropped
    camera.close()


def test_opencv_camera_without_opencv_is_a_clear_error(monkeypatch):
    import sys

    from fdvla_gym.deploy.robots.camera import OpenCVCamera

    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(ImportError, match="opencv-python-headless"):
        OpenCVCamera(0).read()
