"""benchmarks/force_information.py: the commanded-target features, read without changing the env."""

import gymnasium as gym
import numpy as np
from _scripts import load_script

import fdvla_gym  # noqa: F401
from fdvla_gym.envs.registration import env_id_for
from fdvla_gym.envs.sensors import JointTorqueSensor


def _rollout(fi, record: bool, steps: int = 25):
    env = gym.make(env_id_for("PressButton"), joint_torque="ideal", image_size=32)
    obs, _ = env.reset(seed=5000)
    ur5e = JointTorqueSensor("ur5e")
    ur5e.reset(np.random.default_rng([5000, 7]), env.unwrapped.robot.joint_state()[0])
    expert = env.unwrapped.make_expert(seed=5000)
    states, rows = [], []
    for _ in range(steps):
        obs, *_ = env.step(expert.act(obs))
        states.append(obs["state"].copy())
        if record:
            rows.append(fi._step_record(env, obs, ur5e))
    stiffness = env.unwrapped.robot.gains.translational_stiffness
    env.close()
    return np.stack(states), rows, stiffness


def test_target_features_are_target_and_deflection_and_recording_changes_nothing():
    fi = load_script("benchmarks/force_information.py")
    states, rows, stiffness = _rollout(fi, record=True)
    plain, _, _ = _rollout(fi, record=False)
    np.testing.assert_array_equal(states, plain)  # reading the controller is side-effect free
    for state, row in zip(states, rows, strict=True):
        features = row["state_target"]
        assert features.shape == (26 - 6 + 3 + 3,)
        target, deflection = features[-6:-3], features[-3:]
        np.testing.assert_allclose(target - state[fi.TCP_POS], deflection, atol=1e-6)
        assert row["k_dz"] == stiffness * deflection[2]
