"""The data engine: DART executes noisy actions and records the shadow expert's clean labels."""

import numpy as np
import pytest

from fdvla_gym import spec
from fdvla_gym.agent_env import make_env
from fdvla_gym.data.collect import collect
from fdvla_gym.data.engine import (
    EXECUTED_ACTION_FEATURE,
    EXECUTED_BY,
    EXECUTED_BY_FEATURE,
    DAggerPolicy,
    DARTPolicy,
)
from fdvla_gym.data.errors import DatasetError
from fdvla_gym.data.reader import LeRobotV3Dataset
from fdvla_gym.rollout import ExpertPolicy, run_episode
from tests._fakes import StillLearner

ENV_ID = "fdvla_gym/PressButton-v1"


@pytest.fixture(scope="module")
def dart_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("dart") / "ds"
    report = collect("PressButton", 2, out, image_size=32, progress=False, noise=0.1)
    assert report["episodes_saved"] == 2
    return out


def test_dart_labels_are_the_expert_on_the_states_the_noise_reached(dart_dataset):
    """Replaying the executed actions, a fresh expert of the same seed gives the stored labels."""
    ds = LeRobotV3Dataset(dart_dataset)
    labels, executed = ds.column(spec.ACTION_FEATURE), ds.column(EXECUTED_ACTION_FEATURE)
    by = ds.column(EXECUTED_BY_FEATURE)
    start, end = ds.episode_range(0)
    seed = int(ds.episodes["seed"][0])
    by = by[start:end].reshape(-1)
    noisy = by == EXECUTED_BY["noisy_expert"]
    # the approach is perturbed, the contact phases are not
    assert noisy[:5].all() and not noisy[-5:].any() and set(by) <= {0, 1}
    # the noise moved the arm: executed translations differ from the labels, rotations do not
    ex, lab = executed[start:end], labels[start:end]
    assert np.abs(ex[noisy, :3] - lab[noisy, :3]).min(axis=1).max() > 1e-3
    np.testing.assert_array_equal(ex[~noisy], lab[~noisy])
    np.testing.assert_array_equal(ex[:, 3:], lab[:, 3:])
    env = make_env(ENV_ID, obs_mode="rgb", image_size=32)
    try:
        obs, _ = env.reset(seed=seed)
        shadow = ExpertPolicy(env, shadow=True)
        shadow.reset(seed)
        for t in range(start, end):
            np.testing.assert_allclose(shadow.act(obs), labels[t], atol=1e-6)
            obs, *_ = env.step(executed[t])
    finally:
        env.close()


def test_dart_records_each_episodes_noise_scale_and_the_setting(dart_dataset):
    ds = LeRobotV3Dataset(dart_dataset, load_data=False)
    scales = [float(s) for s in ds.episodes["noise_scale"]]
    assert all(0.0 <= s <= 0.1 for s in scales) and len(set(scales)) == 2
    assert ds.info["fdvla_gym"]["dart_noise"] == 0.1
    assert ds.info["fdvla_gym"]["dart_phases"] == ["approach"]


def test_resuming_with_another_noise_is_refused(dart_dataset):
    with pytest.raises(DatasetError, match="dart_noise"):
        collect("PressButton", 3, dart_dataset, image_size=32, progress=False, noise=0.0)


def test_dart_noise_is_seeded_by_the_episode():
    env = make_env(ENV_ID, obs_mode="state")
    try:
        runs = []
        for _ in range(2):
            policy = DARTPolicy(env, noise=0.2)
            actions = []
            obs, _ = env.reset(seed=7)
            policy.reset(seed=7)
            for _ in range(5):
                actions.append(policy.act(obs))
                obs, *_ = env.step(actions[-1])
            runs.append(np.stack(actions))
        np.testing.assert_array_equal(runs[0], runs[1])
    finally:
        env.close()


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_dagger_executes_the_learner_or_the_expert_and_labels_with_the_expert(beta):
    env = make_env(ENV_ID, obs_mode="state")
    learner = StillLearner()
    policy = DAggerPolicy(env, learner, beta=beta)
    steps = []
    try:
        run_episode(env, policy, seed=3, subscribers=[_Keep(policy, steps)], max_steps=20)
    finally:
        env.close()
    assert learner.calls == 20  # asked every step, whoever executes
    moving = [np.abs(s.label[:3]).max() > 0 for s in steps]
    assert any(moving)  # the expert wants to approach the button
    for s in steps:
        if beta == 0.0:
            assert s.executed_by == EXECUTED_BY["learner"] and not s.executed.any()
        else:
            assert s.executed_by == EXECUTED_BY["expert"]
            np.testing.assert_array_equal(s.executed, s.label)


class _Keep:
    def __init__(self, policy, steps):
        self.policy, self.steps = policy, steps

    def on_step(self, transition):
        self.steps.append(self.policy.last)


def test_bad_noise_and_beta_are_refused():
    with pytest.raises(ValueError, match="noise"):
        DARTPolicy(None, noise=float("nan"))
    with pytest.raises(ValueError, match="beta"):
        DAggerPolicy(None, StillLearner(), beta=1.5)


def test_the_exact_teacher_knows_the_socket_and_labels_like_it():
    """InsertPlug's expert reads the socket off by 0.5-5 mm; the exact teacher reads it true,
    with every other parameter of the episode unchanged (the same draws)."""
    env = make_env("fdvla_gym/InsertPlug-v1", obs_mode="state")
    try:
        env.reset(seed=7)
        vision = env.unwrapped.make_expert(seed=7, shadow=True)
        exact = env.unwrapped.make_expert(seed=7, shadow=True, exact=True)
        socket = env.unwrapped.task.socket_position()
        assert np.linalg.norm(vision.estimate()[0] - socket[:2]) >= 0.0005
        np.testing.assert_array_equal(exact.estimate()[0], socket[:2])
        assert exact.estimate()[1] == socket[2]
        assert (exact.speed, exact.search_n, exact.seat_n) == (
            vision.speed,
            vision.search_n,
            vision.seat_n,
        )
    finally:
        env.close()


def test_the_exact_teacher_wipes_from_the_lane_nearest_the_tcp():
    """CleanWhiteboard's expert sweeps its lanes from a random outer lane and a random end; the
    exact teacher from the outer lane and the end nearest the TCP, whatever its own seed (a
    label that is a function of the observation)."""
    env = make_env("fdvla_gym/CleanWhiteboard-v1", obs_mode="state")
    try:
        first_lane_is_nearest = {"vision": [], "exact": []}
        for seed in range(12):
            env.reset(seed=seed)
            tcp = env.unwrapped.task.robot.tcp_pose()[0][:2]
            for teacher in first_lane_is_nearest:
                plans = [env.unwrapped.make_expert(seed=s, exact=teacher == "exact").waypoints
                         for s in (seed, seed + 100)]  # fmt: skip
                for wps in plans:
                    lanes = sorted({round(float(w[1]), 3) for w in wps})
                    near = min((lanes[0], lanes[-1]), key=lambda y: abs(y - tcp[1]))
                    first_lane_is_nearest[teacher].append(abs(wps[0][1] - near) < 0.009)
                if teacher == "exact":
                    assert len({round(float(w[1]), 2) for w in plans[0]}) == len(
                        {round(float(w[1]), 2) for w in plans[1]}
                    )
                    first, second = (np.array(wps[:2]) for wps in plans)
                    assert abs(first[0, 1] - second[0, 1]) < 0.009  # the same lane first
                    assert np.sign(first[1, 0] - first[0, 0]) == np.sign(
                        second[1, 0] - second[0, 0]
                    )
                    assert abs(first[0, 0] - tcp[0]) <= abs(first[1, 0] - tcp[0])
        assert all(first_lane_is_nearest["exact"])
        assert not all(first_lane_is_nearest["vision"])  # the reference expert's random order
    finally:
        env.close()


def test_collect_records_the_teacher_and_refuses_to_mix_teachers(tmp_path):
    out = tmp_path / "exact"
    collect("InsertPlug", 1, out, image_size=32, progress=False, teacher="exact")
    ds = LeRobotV3Dataset(out)
    assert ds.info["fdvla_gym"]["teacher"] == "exact"
    assert EXECUTED_BY_FEATURE in ds.features  # recorded through the engine, noise or not
    with pytest.raises(DatasetError, match="teacher"):
        collect("InsertPlug", 2, out, image_size=32, progress=False)
    with pytest.raises(ValueError, match="unknown teacher"):
        collect("InsertPlug", 1, tmp_path / "x", image_size=32, progress=False, teacher="oracle")
    assert not (tmp_path / "x").exists()


CW_ENV_ID = "fdvla_gym/CleanWhiteboard-v1"


def _dart_steps(policy, env, seed, steps):
    """``[(phase, label, executed, executed_by)]`` of the first ``steps`` steps from ``seed``."""
    obs, _ = env.reset(seed=seed)
    policy.reset(seed=seed)
    out = []
    for _ in range(steps):
        executed = policy.act(obs)
        phase = policy.shadow.expert_phase()
        out.append((phase, policy.last.label, executed, policy.last.executed_by))
        obs, _, terminated, truncated, _ = env.step(executed)
        if terminated or truncated:
            break
    return out


def test_contact_dart_perturbs_the_wipe_sideways_and_never_the_press():
    env = make_env(CW_ENV_ID, obs_mode="state")
    try:
        steps = _dart_steps(DARTPolicy(env, noise=0.0, contact_noise=0.2), env, 3, 160)
    finally:
        env.close()
    sliding = [s for s in steps if s[0] in ("wipe", "revisit")]
    other = [s for s in steps if s[0] not in ("wipe", "revisit")]
    assert len(sliding) > 20 and other  # the episode reached its strokes
    for _, label, executed, by in other:  # no approach noise asked for: the expert's own
        assert by == EXECUTED_BY["expert"]
        np.testing.assert_array_equal(executed, label)
    lateral = np.array([np.abs(ex[:2] - lab[:2]).max() for _, lab, ex, _ in sliding])
    assert all(by == EXECUTED_BY["noisy_expert"] for *_, by in sliding)
    assert np.median(lateral) > 1e-3  # the felt's target is pushed sideways
    for _, label, executed, _ in sliding:  # the press and the rotation stay the expert's
        np.testing.assert_array_equal(executed[2:], label[2:])


def test_contact_dart_leaves_the_approach_noise_as_it_was():
    env = make_env(CW_ENV_ID, obs_mode="state")
    try:
        plain = _dart_steps(DARTPolicy(env, noise=0.2), env, 5, 200)
        both = _dart_steps(DARTPolicy(env, noise=0.2, contact_noise=0.2), env, 5, 200)
    finally:
        env.close()
    first_slide = next(i for i, s in enumerate(both) if s[0] in ("wipe", "revisit"))
    assert first_slide > 5
    for a, b in zip(plain[:first_slide], both[:first_slide]):
        np.testing.assert_array_equal(a[2], b[2])
    assert any(not np.array_equal(a[2], b[2]) for a, b in zip(plain, both))


def test_contact_noise_needs_an_expert_that_slides():
    env = make_env(ENV_ID, obs_mode="state")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match="SLIDING_PHASES"):
            DARTPolicy(env, noise=0.1, contact_noise=0.1).reset(seed=0)
    finally:
        env.close()
    with pytest.raises(ValueError, match="contact_noise"):
        DARTPolicy(None, noise=0.1, contact_noise=-1.0)


def test_a_refused_contact_noise_leaves_no_folder_but_keeps_one_that_was_there(tmp_path):
    kwargs = {"image_size": 32, "progress": False, "contact_noise": 0.2}
    with pytest.raises(ValueError, match="SLIDING_PHASES"):
        collect(ENV_ID, 1, tmp_path / "new", **kwargs)
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine").mkdir()
    with pytest.raises(ValueError, match="SLIDING_PHASES"):
        collect(ENV_ID, 1, tmp_path / "mine", **kwargs)
    assert (tmp_path / "mine").is_dir()  # the user's folder stays


def test_collect_records_the_contact_noise_and_refuses_to_mix_it(tmp_path):
    out = tmp_path / "cw"
    report = collect("CleanWhiteboard", 1, out, image_size=32, progress=False, contact_noise=0.2)
    assert report["episodes_saved"] == 1
    ds = LeRobotV3Dataset(out, load_data=False)
    assert ds.info["fdvla_gym"]["dart_contact_noise"] == 0.2
    assert 0.0 < float(ds.episodes["contact_noise_scale"][0]) <= 0.2
    with pytest.raises(DatasetError, match="dart_contact_noise"):
        collect("CleanWhiteboard", 2, out, image_size=32, progress=False)


def test_a_dataset_interrupted_before_its_first_episode_resumes_with_its_settings(tmp_path):
    def interrupted(env_id, **kwargs):
        env = make_env(env_id, **kwargs)

        def step(action):
            raise KeyboardInterrupt

        env.step = step
        return env

    out = tmp_path / "cw"
    with pytest.raises(KeyboardInterrupt):
        collect("CleanWhiteboard", 1, out, image_size=32, progress=False, contact_noise=0.2,
                teacher="exact", env_factory=interrupted)  # fmt: skip
    assert LeRobotV3Dataset(out, load_data=False).total_episodes == 0
    report = collect("CleanWhiteboard", 1, out, image_size=32, progress=False, contact_noise=0.2,
                     teacher="exact")  # fmt: skip
    assert report["episodes_saved"] == 1
    info = LeRobotV3Dataset(out, load_data=False).info["fdvla_gym"]
    assert info["dart_contact_noise"] == 0.2 and info["teacher"] == "exact"
