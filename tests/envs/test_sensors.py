"""The wrist F/T sensor: weights read as weights, and the ur5e profile's noise is as documented."""

import numpy as np
import pytest

from fdvla_gym.envs.robot import UR5e
from fdvla_gym.envs.sensors import GRAVITY, ForceTorqueSensor, FTNoiseProfile
from fdvla_gym.envs.sim import Sim


def _hold(sim, robot, sensor, seconds):
    for _ in range(int(seconds * sim.physics_hz)):
        robot.apply_control()
        sim.step()
        sensor.record()
    sensor.update()
    return sensor.measured_window().mean(axis=0)


@pytest.mark.parametrize("load_kg", [0.5, 1.5])
def test_ideal_sensor_reads_a_load_resting_on_the_tool_within_two_percent(load_kg):
    """Tool (flat eraser face) pointing up; a box of known mass rests on it."""
    sim = Sim()
    robot = UR5e(sim, "eraser")
    sensor = ForceTorqueSensor(sim, robot, "ideal", 48)
    up = np.array([0.0, 0.0, 0.0, 1.0])  # tool z = world z
    target = np.array([0.45, 0.0, 0.3])
    robot.reset(robot.solve_ik(target, up))
    robot.set_target(target, up)
    sensor.reset(np.random.default_rng(0))
    empty = _hold(sim, robot, sensor, 1.0)
    # the tool's own weight is compensated: nothing on it reads ~0 (in any orientation)
    assert np.abs(empty[:3]).max() < 0.05
    tcp, _ = robot.tcp_pose()
    sim.create_box((0.025, 0.02, 0.02), tcp + np.array([0, 0, 0.0205]), mass=load_kg)
    loaded = _hold(sim, robot, sensor, 2.0)
    weight = load_kg * GRAVITY
    # the box presses on the tool along -z of the up-pointing tool frame
    assert -loaded[2] == pytest.approx(weight, rel=0.02)
    assert np.linalg.norm(loaded[:2]) < 0.02 * weight
    sim.close()


def test_off_axis_load_gives_the_lever_moment():
    """A load resting 4 cm off the tool axis gives a moment of weight x 4 cm about the sensor."""
    sim = Sim()
    robot = UR5e(sim, "eraser")
    sensor = ForceTorqueSensor(sim, robot, "ideal", 48)
    up = np.array([0.0, 0.0, 0.0, 1.0])
    target = np.array([0.45, 0.0, 0.3])
    robot.reset(robot.solve_ik(target, up))
    robot.set_target(target, up)
    sensor.reset(np.random.default_rng(0))
    _hold(sim, robot, sensor, 0.5)
    tcp, _ = robot.tcp_pose()
    load_kg, lever = 0.4, 0.025
    # tool x = world x for this orientation; the box sits at +x of the axis
    sim.create_box((0.012, 0.012, 0.012), tcp + np.array([lever, 0, 0.0125]), mass=load_kg)
    loaded = _hold(sim, robot, sensor, 2.0)
    weight = load_kg * GRAVITY
    assert -loaded[2] == pytest.approx(weight, rel=0.03)
    # force (0, 0, -W) at (lever, 0, h): moment = r x F = (0, lever * W, 0)
    assert loaded[4] == pytest.approx(lever * weight, rel=0.1)
    sim.close()


def test_tool_weight_compensated_in_any_orientation():
    sim = Sim()
    robot = UR5e(sim, "plug")
    sensor = ForceTorqueSensor(sim, robot, "ideal", 24)
    for euler in [(np.pi, 0, 0), (np.pi / 2, 0, 0), (np.pi * 0.75, 0.3, 0.2)]:
        quat = Sim.euler_to_quat(euler)
        target = np.array([0.4, 0.1, 0.35])
        robot.reset(robot.solve_ik(target, quat))
        robot.set_target(target, quat)
        sensor.reset(np.random.default_rng(0))
        wrench = _hold(sim, robot, sensor, 1.0)
        assert np.abs(wrench[:3]).max() < 0.05, euler
        assert np.abs(wrench[3:]).max() < 0.01, euler
    sim.close()


class _ConstantRobot:
    """Stands in for the UR5e: a fixed raw reading, tool pointing down, massless tool."""

    tool_mass = 0.0
    tool_com_in_sensor_frame = np.zeros(3)
    body = 0
    tool_link = 0

    def __init__(self, raw):
        self.raw = np.asarray(raw, dtype=float)

    def raw_sensor_wrench(self):
        return self.raw.copy()

    def raw_sensor_reading(self):
        return tuple(self.raw)

    def tool_quat_raw(self):
        return (1.0, 0.0, 0.0, 0.0)


class _FakeSim:
    dt = 1.0 / 240

    def link_pose(self, body, link):
        return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])


def _samples(raw, n, seed=0, window=24):
    sensor = ForceTorqueSensor(_FakeSim(), _ConstantRobot(raw), "ur5e", window)
    sensor.reset(np.random.default_rng(seed))
    out = []
    for _ in range(n // window):
        for _ in range(window):
            sensor.record()
        sensor.update()
        out.append(sensor.measured_window())
    return np.concatenate(out), sensor


def test_ur5e_white_noise_matches_datasheet_precision():
    profile = FTNoiseProfile.ur5e()
    readings, _ = _samples(np.zeros(6), 24 * 400)
    # differences remove the slow bias; white noise std = std(diff) / sqrt(2)
    white = np.diff(readings, axis=0).std(axis=0) / np.sqrt(2)
    assert white[:3] == pytest.approx([profile.white_force_std] * 3, rel=0.1)
    assert white[3:] == pytest.approx([profile.white_torque_std] * 3, rel=0.1)
    assert profile.white_force_std * 3 == pytest.approx(3.5)  # datasheet precision = 3 sigma


def test_ur5e_bias_has_documented_stationary_spread():
    profile = FTNoiseProfile.ur5e()
    means = np.array([_samples(np.zeros(6), 240, seed=s)[0].mean(axis=0) for s in range(300)])
    # across seeds the per-episode offset has the bias std (white noise averages out over 240)
    assert means[:, :3].std() == pytest.approx(profile.bias_force_std, rel=0.2)
    total = np.sqrt(profile.white_force_std**2 + profile.bias_force_std**2) * 3
    assert total == pytest.approx(4.0)  # datasheet accuracy = 3 sigma of all errors


def test_ur5e_saturation_and_quantisation():
    profile = FTNoiseProfile.ur5e()
    readings, _ = _samples([-200.0, 0, 0, 30.0, 0, 0], 48)
    # raw = -external, so the sensor sees +200 N and -30 Nm: both clipped at the ranges
    assert np.all(readings[:, 0] == pytest.approx(profile.force_range))
    assert np.all(readings[:, 3] == pytest.approx(-profile.torque_range))
    forces = readings[:, 1:3] / profile.force_resolution
    assert np.allclose(forces, np.round(forces), atol=1e-3)


def test_contact_excites_ringing():
    """A step in the true force rings at the documented frequency and decays."""
    profile = FTNoiseProfile.ur5e()
    sensor = ForceTorqueSensor(_FakeSim(), _ConstantRobot(np.zeros(6)), "ur5e", 240)
    sensor.reset(np.random.default_rng(0))
    sensor.noise = FTNoiseProfile(
        **{
            **profile.as_dict(),
            "white_force_std": 0.0,
            "white_torque_std": 0.0,
            "bias_force_std": 0.0,
            "bias_torque_std": 0.0,
            "force_resolution": 1e-6,
        }
    )
    sensor._bias[:] = 0
    sensor.robot.raw = np.array([0, 0, -10.0, 0, 0, 0])  # a 10 N contact appears
    for _ in range(240):
        sensor.record()
    sensor.update()
    fz = sensor.measured_window()[:, 2].astype(float) - 10.0
    assert np.abs(fz[:10]).max() > 2.0  # rings right after the step
    assert np.abs(fz[-60:]).max() < 0.05  # and has decayed after 0.75 s
    crossings = np.sum(np.diff(np.sign(fz[:60])) != 0)
    expected = 2 * profile.vibration_hz * 60 / 240
    assert abs(crossings - expected) <= 3


def test_sensor_profiles_validated():
    with pytest.raises(ValueError, match="force_sensor"):
        ForceTorqueSensor(_FakeSim(), _ConstantRobot(np.zeros(6)), "perfect", 10)


def test_iir_filter_is_lfilter_bitwise():
    """The sensor's direct call of lfilter's core gives lfilter's bits (state and output)."""
    from scipy.signal import lfilter

    from fdvla_gym.envs.sensors import iir_filter

    rng = np.random.default_rng(0)
    for a in (np.array([1.0, -0.99]), np.array([1.0, -1.7, 0.93])):
        x = rng.standard_normal((12, 6))
        zi = rng.standard_normal((len(a) - 1, 6))
        ref_out, ref_zf = lfilter(np.array([1.0]), a, x, axis=0, zi=zi)
        out, zf = iir_filter(np.array([1.0]), a, x, zi)
        assert out.tobytes() == ref_out.tobytes() and zf.tobytes() == ref_zf.tobytes()
