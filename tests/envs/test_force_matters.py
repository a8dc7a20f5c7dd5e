"""v1 physics: joint-torque sensing, the protective stop, hidden mechanics, visible cues."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import fdvla_gym  # noqa: F401
from fdvla_gym import spec
from fdvla_gym.envs.registration import env_id_for
from fdvla_gym.envs.sensors import JointTorqueProfile, JointTorqueSensor
from fdvla_gym.envs.tasks import clean_whiteboard, insert_plug, press_button

# ---------------------------------------------------------------------- joint-torque model


def _errors(profile, q, qd, tau, gravity, episodes=400, steps=1):
    """(episodes, 6) error of the last reading of each episode (a fresh sensor per episode)."""
    out = []
    for e in range(episodes):
        sensor = JointTorqueSensor(profile)
        sensor.reset(np.random.default_rng(e), q[0])
        for k in range(steps):
            reading = sensor.measure(q[k], qd[k], tau, gravity)
        out.append(reading - tau)
    return np.asarray(out)


def test_ur5e_torque_error_at_rest_matches_the_documented_model():
    m = JointTorqueProfile.ur5e()
    q = np.zeros((1, 6))
    tau = np.array([10.0, 40.0, 20.0, 3.0, 2.0, 1.0])
    gravity = np.array([0.0, 35.0, 15.0, 2.0, 0.0, 0.0])
    err = _errors("ur5e", q, np.zeros((1, 6)), tau, gravity)
    # at rest: the unknown pre-sliding state (uniform in +-coulomb), kt and gravity errors, noise
    expected = np.sqrt(
        np.square(m.coulomb_nm) / 3
        + np.square(m.kt_error * (tau + 0 * gravity))
        + np.square(m.gravity_error * gravity)
        + np.square(m.white_std)
    )
    assert np.abs(err.mean(axis=0)).max() < 0.6
    np.testing.assert_allclose(err.std(axis=0), expected, rtol=0.15)


def test_ur5e_torque_error_in_motion_is_the_model_mismatch_only():
    m = JointTorqueProfile.ur5e()
    velocity = 0.3  # rad/s, far above the Stribeck velocity: the pre-sliding state saturates
    steps = 10
    qd = np.full((steps, 6), velocity)
    q = np.cumsum(qd * 0.05, axis=0)
    tau = np.full(6, 5.0)
    err = _errors("ur5e", q, qd, tau, np.zeros(6), steps=steps)
    coulomb, viscous = np.asarray(m.coulomb_nm), np.asarray(m.viscous_nm_s)
    motor = tau + coulomb + viscous * velocity
    expected = np.sqrt(
        np.square(m.coulomb_model_error * coulomb * np.tanh(velocity / m.stribeck_velocity))
        + np.square(m.viscous_model_error * viscous * velocity)
        + np.square(m.kt_error * motor)
        + np.square(m.white_std)
    )
    np.testing.assert_allclose(err.std(axis=0), expected, rtol=0.15)


def test_ur5e_torque_in_static_contact_keeps_the_history_of_the_last_motion():
    """Pressed quasi-statically after moving down, the friction residual stays near +coulomb."""
    m = JointTorqueProfile.ur5e()
    steps = 20
    qd = np.zeros((steps, 6))
    qd[:10] = 0.2
    q = np.cumsum(qd * 0.05, axis=0)
    tau = np.full(6, 20.0)
    err = _errors("ur5e", q, qd, tau, np.zeros(6), steps=steps)
    coulomb = np.asarray(m.coulomb_nm)
    # at rest after motion in +q: friction = +coulomb, the velocity model says 0
    np.testing.assert_allclose(err.mean(axis=0), coulomb, rtol=0.1, atol=0.3)
    kt_part = m.kt_error * (tau + coulomb)
    np.testing.assert_allclose(
        err.std(axis=0), np.sqrt(kt_part**2 + np.square(m.white_std)), rtol=0.2
    )


def test_ideal_torque_profile_reports_the_transmitted_torque():
    env = gym.make(env_id_for("PressButton"), obs_mode="state", joint_torque="ideal")
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    names = env.unwrapped.state_names
    torque = obs["state"][[names.index(f"{j}.torque") for j in spec.JOINT_NAMES]]
    np.testing.assert_allclose(torque, env.unwrapped.robot.last_torques, rtol=1e-5, atol=1e-4)
    env.close()


def test_no_torque_profile_has_no_torque_entries():
    env = gym.make(env_id_for("InsertPlug"), obs_mode="state", joint_torque="none")
    obs, _ = env.reset(seed=0)
    names = env.unwrapped.state_names
    assert names == spec.state_names("none") and not any(n.endswith(".torque") for n in names)
    assert obs["state"].shape == (len(names),) == (spec.STATE_DIM - 6,)
    assert env.observation_space["state"].shape == obs["state"].shape
    env.close()
    with pytest.raises(ValueError, match="joint_torque"):
        gym.make(env_id_for("InsertPlug"), joint_torque="exact")


def test_ur5e_torques_differ_from_ideal_by_the_estimator_error():
    obs = {}
    for profile in ("ideal", "ur5e"):
        env = gym.make(env_id_for("PressButton"), obs_mode="state", joint_torque=profile)
        obs[profile], _ = env.reset(seed=1)
        env.close()
    diff = np.abs(obs["ur5e"]["state"][12:18] - obs["ideal"]["state"][12:18])
    assert diff.max() > 0.5  # friction alone is several Nm on the big joints


# ---------------------------------------------------------------------- protective stop


def test_pushing_beyond_the_limit_trips_a_latched_protective_stop():
    env = gym.make(env_id_for("PressButton"), obs_mode="state", protective_stop_n=50.0)
    env.reset(seed=0)
    inner = env.unwrapped
    tcp, _ = inner.robot.tcp_pose()
    inner.sim.create_box((0.05, 0.05, 0.01), tcp + np.array([0, 0, -0.011]), mass=0.0)
    down = np.zeros(7)
    down[2] = -1.0
    for _ in range(10):
        _, reward, terminated, _, info = env.step(down)
        if terminated:
            break
    assert terminated and info["protective_stop"] and not info["is_success"]
    assert reward < -5.0
    # latched: commands are ignored until reset, and the arm no longer pushes
    with pytest.warns(UserWarning, match="reset"):
        _, _, terminated, _, info = inner.step(down)
    assert terminated and info["protective_stop"]
    assert np.linalg.norm(info["force_true"][-1, :3]) < 50.0
    env.close()


def test_a_reset_re_arms_the_protective_stop():
    env = gym.make(env_id_for("PressButton"), obs_mode="state", protective_stop_n=2.0)
    obs, _ = env.reset(seed=0)
    expert = env.unwrapped.make_expert(seed=0)
    for _ in range(150):
        obs, _, terminated, _, info = env.step(expert.act(obs))
        if terminated:
            break
    assert info["protective_stop"] and not info["is_success"]
    _, info = env.reset(seed=0)
    assert not info["protective_stop"] and not env.unwrapped.protective_stopped
    env.close()


# ---------------------------------------------------------------------- hidden and visible


HIDDEN = {
    "PressButton": (press_button, "LATCH_FORCE_RANGE", (44.0, 45.0), "latch_force"),
    "CleanWhiteboard": (
        clean_whiteboard,
        "MOUNT_STIFFNESS_RANGE",
        (9500.0, 10000.0),
        "mount_stiffness",
    ),
    "InsertPlug": (insert_plug, "SEAT_FORCE_RANGE", (29.0, 30.0), "seat_force"),
}


@pytest.mark.parametrize("task", sorted(HIDDEN))
def test_hidden_parameters_vary_and_do_not_render(task, monkeypatch):
    module, constant, extreme, key = HIDDEN[task]
    env = gym.make(env_id_for(task), image_size=64)
    values = [env.unwrapped.reset(seed=s)[1] and env.unwrapped.task.params[key] for s in range(4)]
    assert len(set(np.round(values, 6))) == 4
    images = {}
    for size in (64, 128):
        env = gym.make(env_id_for(task), image_size=size)
        obs, _ = env.reset(seed=7)
        normal = env.unwrapped.task.params[key]
        monkeypatch.setattr(module, constant, extreme)
        obs2, _ = env.reset(seed=7)
        monkeypatch.undo()
        assert env.unwrapped.task.params[key] != normal
        for cam in spec.CAMERA_NAMES:
            np.testing.assert_array_equal(obs["images"][cam], obs2["images"][cam])
        images[size] = obs
        env.close()


def test_board_tilt_is_below_what_the_cameras_resolve(monkeypatch):
    """The hidden tilt moves the surface ~1-2 mm: a faint shading change, a few edge pixels."""
    env = gym.make(env_id_for("CleanWhiteboard"), image_size=64)
    task = env.unwrapped.task
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        slope = task.surface_slope.copy()
        marks_z = task.mark_pos[:, 2] - task.surface_z
        monkeypatch.setattr(clean_whiteboard, "SURFACE_SLOPE_RANGE", 1e-12)
        flat, _ = env.reset(seed=seed)  # same draws, the slope ~0
        monkeypatch.undo()
        assert np.abs(slope).max() > 1e-3 and np.abs(task.surface_slope).max() < 1e-9
        # the marks ride the tilted surface: their heights spread by up to a few millimetres
        assert 1e-4 < np.ptp(marks_z) < 0.005
        for cam in spec.CAMERA_NAMES:
            diff = np.abs(obs["images"][cam].astype(int) - flat["images"][cam]).max(axis=2)
            assert (diff > 20).sum() <= 20, (seed, cam)  # a few mark-edge pixels
            assert np.percentile(diff, 99) <= 3, (seed, cam)  # shading: a few grey levels
    env.close()


def test_board_tilt_moves_the_surface_under_a_lane():
    """Across one lane the tilt alone shifts the surface a constant-depth press meets."""
    env = gym.make(env_id_for("CleanWhiteboard"), obs_mode="state")
    env.reset(seed=1)
    task = env.unwrapped.task
    ends = task.board_xy + np.array([[-0.08, 0.0], [0.08, 0.0]])
    heights = task.surface_height_at(ends)
    assert abs(heights[1] - heights[0]) == pytest.approx(0.16 * abs(task.surface_slope[0]))
    assert abs(heights[1] - heights[0]) > 5e-4
    env.close()


def _press_down(env, steps, rate_m):
    action = np.zeros(7)
    action[2] = -rate_m / 0.015
    obs = None
    for _ in range(steps):
        obs, *_ = env.step(action)
    return obs


def test_button_cap_travel_is_visible_and_grows_with_force():
    env = gym.make(env_id_for("PressButton"), image_size=64, protective_stop_n=None)
    env.reset(seed=2)
    task = env.unwrapped.task
    expert = env.unwrapped.make_expert(seed=2)
    obs, _ = env.reset(seed=2)
    while expert.phase != "press":
        obs, *_ = env.step(expert.act(obs))
    rest = obs["images"]["wrist"].copy()
    depths, forces = [], []
    for _ in range(3):
        obs = _press_down(env, 4, 0.001)
        depths.append(task.depth())
        forces.append(task.button_force)
    assert np.all(np.diff(forces) > 0) and np.all(np.diff(depths) > 0)
    assert (np.abs(obs["images"]["wrist"].astype(int) - rest).sum(axis=2) > 30).sum() > 10
    env.close()


def test_board_deflection_grows_with_push_force():
    env = gym.make(env_id_for("CleanWhiteboard"), obs_mode="state", protective_stop_n=None)
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    expert = env.unwrapped.make_expert(seed=0)
    while expert.phase != "wipe":
        obs, *_ = env.step(expert.act(obs))
    deflections, forces = [], []
    for _ in range(3):
        _press_down(env, 3, 0.0005)
        deflections.append(task.board_deflection)
        forces.append(task.normal_force)
    assert np.all(np.diff(forces) > 0) and np.all(np.diff(deflections) > 0)
    env.close()


def _success_rate(task, strategy, seeds):
    env = gym.make(env_id_for(task), obs_mode="state")
    wins = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        expert = env.unwrapped.make_expert(seed=seed, strategy=strategy)
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if terminated or truncated:
                break
        wins.append(bool(info["is_success"]))
    env.close()
    return float(np.mean(wins))


@pytest.mark.parametrize("task", ["PressButton", "CleanWhiteboard", "InsertPlug"])
def test_force_expert_succeeds_on_held_out_seeds(task):
    assert _success_rate(task, "force", range(5000, 5004)) == 1.0


# the information ladder's measured margins (percentage points on the evaluation seeds
# 100000-100099, `fdvla-gym benchmark`): proprioceptive minus vision-only expert; the slow test
# below holds half of each on held-out seeds
PROPRIOCEPTION_OVER_VISION_PP = {"InsertPlug": 76, "CleanWhiteboard": 46, "PressButton": 18}


@pytest.mark.slow
@pytest.mark.parametrize("task", ["PressButton", "CleanWhiteboard", "InsertPlug"])
def test_the_information_ladder_is_ordered(task):
    """force >= proprioceptive >= vision-only > random (random never succeeds: tested in
    test_experts). The F/T sensor buys speed more than success over proprioception, so force and
    proprioception are equal within 3 of 60 episodes; contact sensing of either kind buys at
    least half the measured margin over vision alone."""
    seeds = range(5000, 5060)
    force, proprio, vision = (
        _success_rate(task, s, seeds) for s in ("force", "proprioceptive", "blind")
    )
    assert force >= 0.95 and force >= proprio - 0.05, (force, proprio)
    assert proprio - vision >= PROPRIOCEPTION_OVER_VISION_PP[task] / 200, (proprio, vision)
    assert vision > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("task", ["PressButton", "CleanWhiteboard", "InsertPlug"])
def test_blind_is_the_strongest_vision_only_strategy(task):
    """``strategy="blind"`` (the benchmark's "vision-only expert" row) succeeds at least as often
    as every other strategy without contact sensing of the task on the calibration seeds."""
    strategies = gym.make(env_id_for(task)).unwrapped.task.expert_strategies
    others = [s for s in strategies if s not in ("force", "proprioceptive", "blind")]
    seeds = range(40)
    blind = _success_rate(task, "blind", seeds)
    assert others
    for strategy in others:
        assert blind >= _success_rate(task, strategy, seeds), strategy
