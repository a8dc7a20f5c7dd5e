"""UR5e model: generated URDFs are current, FK equals the DH table, and the arm is compliant."""

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from fdvla_gym import ENV_IDS
from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.robot import UR5e, dh_forward_kinematics
from fdvla_gym.envs.sim import Sim, asset_path

ROOT = Path(__file__).resolve().parents[2]


def _generator():
    spec = importlib.util.spec_from_file_location("make_urdf", ROOT / "tools" / "make_urdf.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("tool", ["pusher", "eraser", "plug"])
def test_packaged_urdf_is_generated_from_the_dh_table(tool):
    generator = _generator()
    assert Path(asset_path(f"ur5e_{tool}.urdf")).read_text() == generator.make_urdf(tool)


@pytest.mark.parametrize("tool", ["pusher", "eraser", "plug"])
def test_tcp_pose_equals_dh_forward_kinematics(tool):
    sim = Sim()
    robot = UR5e(sim, tool)
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, size=6)
        sim.reset_joints(robot.body, robot.arm_joints, q)
        pos, quat = robot.tcp_pose()
        fk = dh_forward_kinematics(q, robot.flange_to_tcp)
        assert np.linalg.norm(fk[:3, 3] - pos) <= 1e-3
        assert geo.rotation_angle_between(geo.matrix_to_quat(fk[:3, :3]), quat) <= 0.01
        flange_pos, _ = sim.link_pose(robot.body, robot.flange_link)
        assert np.linalg.norm(dh_forward_kinematics(q)[:3, 3] - flange_pos) <= 1e-3
    sim.close()


def test_flange_offset_is_the_tool_only():
    """flange_to_tcp is a pure translation along the flange z axis (no DH leaks into it)."""
    sim = Sim()
    robot = UR5e(sim, "pusher")
    t = robot.flange_to_tcp
    assert np.allclose(t[:3, :3], np.eye(3), atol=1e-6)
    assert np.allclose(t[:2, 3], 0, atol=1e-6) and t[2, 3] > 0.05
    sim.close()


def test_impedance_tracks_targets_in_free_space():
    env = gym.make(ENV_IDS[2], obs_mode="state", force_sensor="ideal")
    env.reset(seed=0)
    robot = env.unwrapped.robot
    start, _ = robot.tcp_pose()
    action = np.zeros(7)
    action[0] = 1.0
    for _ in range(4):
        env.step(action)
    for _ in range(40):
        env.step(np.zeros(7))
    pos, _ = robot.tcp_pose()
    assert pos[0] - start[0] == pytest.approx(0.06, abs=0.003)
    env.close()


def test_pushing_into_a_surface_gives_a_physical_force():
    """Compliance: a target below a rigid surface yields a force ~ stiffness x penetration."""
    # no protective stop: the push is far beyond 50 N at the v1 stiffness
    env = gym.make(ENV_IDS[2], obs_mode="state", force_sensor="ideal", protective_stop_n=None)
    env.reset(seed=0)
    inner = env.unwrapped
    robot, sim = inner.robot, inner.sim
    tcp, _ = robot.tcp_pose()
    # a rigid block right under the tool tip
    sim.create_box((0.05, 0.05, 0.01), tcp + np.array([0, 0, -0.011]), mass=0.0)
    down = np.zeros(7)
    down[2] = -1.0 / 1.5  # 1 cm per step
    for _ in range(2):
        env.step(down)
    for _ in range(30):
        obs, *_ = env.step(np.zeros(7))
    fz = obs["force"].mean(axis=0)[2]
    pos, _ = robot.tcp_pose()
    penetration = pos[2] - robot.target_pos[2]
    k = robot.gains.translational_stiffness
    assert fz < 0  # the block pushes back along -z of the down-pointing tool
    assert -fz == pytest.approx(k * penetration, rel=0.15)
    assert -fz > 5.0
    env.close()
