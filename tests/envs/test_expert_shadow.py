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


# ---------------------------------------------------------------------------------- InsertPlug


@pytest.fixture
def plug_env():
    e = make_env("fdvla_gym/InsertPlug-v1", obs_mode="state")
    yield e
    e.close()


def _into_the_hole(env, expert):
    """Our own actions: straight above the true hole, then 8 mm into it (no approach, no
    search). Returns the last label."""
    hole = env.unwrapped.task.socket_position()
    _drive(env, expert, hole + [0, 0, 0.01], 45)
    label = _drive(env, expert, hole - [0, 0, 0.008], 12)
    assert not env.unwrapped.protective_stopped
    return label


def test_a_peg_put_into_the_hole_is_inserted_from_there(plug_env):
    plug_env.reset(seed=SEED)
    expert = plug_env.unwrapped.make_expert(seed=SEED, shadow=True)
    label = _into_the_hole(plug_env, expert)
    task = plug_env.unwrapped.task
    assert task.insertion_depth() > 0.005
    assert expert.phase == "insert"
    tcp, _ = plug_env.unwrapped.robot.tcp_pose()
    assert np.allclose(expert.hole_xy, tcp[:2], atol=2e-3)
    # push on down the hole, no lateral motion (a side force would jam it)
    assert label[2] < -0.05 and np.abs(label[:2]).max() < 0.05


def test_without_shadow_the_plug_expert_keeps_its_own_history(plug_env):
    plug_env.reset(seed=SEED)
    expert = plug_env.unwrapped.make_expert(seed=SEED)
    label = _into_the_hole(plug_env, expert)
    assert expert.phase == "approach"  # it never reached its own hover pose
    assert label[2] > 0  # back up to it


def test_a_clicked_in_plug_is_held_lightly(plug_env):
    plug_env.reset(seed=SEED)
    expert = plug_env.unwrapped.make_expert(seed=SEED, shadow=True)
    _into_the_hole(plug_env, expert)
    task, robot = plug_env.unwrapped.task, plug_env.unwrapped.robot
    for _ in range(80):  # push on until the contacts click in
        if task.clicked:
            break
        _drive(plug_env, expert, robot.target_pos - [0, 0, 0.0008], 1)
    assert task.clicked and not task.jammed and not plug_env.unwrapped.protective_stopped
    label = expert.act({})
    assert expert.phase == "hold"
    assert np.abs(label[:3]).max() < 0.1  # a light hold, no lift, no lateral push


def test_far_off_the_socket_mid_insert_the_approach_starts_again(plug_env):
    plug_env.reset(seed=SEED)
    expert = plug_env.unwrapped.make_expert(seed=SEED, shadow=True)
    _into_the_hole(plug_env, expert)
    assert expert.phase == "insert"
    hole = plug_env.unwrapped.task.socket_position()
    _drive(plug_env, expert, hole + [0, 0, 0.03], 12)  # pulled out, up
    label = _drive(plug_env, expert, hole + [0.05, 0, 0.03], 15)  # and away
    assert expert.phase == "approach" and expert.tare_steps == 0
    assert not plug_env.unwrapped.protective_stopped
    assert label[0] < 0 and abs(label[0]) > abs(label[1])  # back over the socket


def test_lifted_just_out_of_the_hole_it_feels_down_again(plug_env):
    plug_env.reset(seed=SEED)
    expert = plug_env.unwrapped.make_expert(seed=SEED, shadow=True)
    _into_the_hole(plug_env, expert)
    hole = plug_env.unwrapped.task.socket_position()
    label = _drive(plug_env, expert, hole + [0, 0, 0.008], 8)
    assert expert.phase == "descend" and label[2] < 0


def test_on_the_rim_away_from_the_hole_the_spiral_search_runs(plug_env):
    plug_env.reset(seed=SEED)
    expert = plug_env.unwrapped.make_expert(seed=SEED, shadow=True)
    hole = plug_env.unwrapped.task.socket_position()
    _drive(plug_env, expert, hole + [0.006, 0, 0.004], 45)
    # down onto the rim gently (a fast touch trips the protective stop), a light push
    label = _drive(plug_env, expert, hole + [0.006, 0, -0.001], 16, max_step=0.0005)
    assert not plug_env.unwrapped.protective_stopped and not plug_env.unwrapped.task.is_failed()
    tcp, _ = plug_env.unwrapped.robot.tcp_pose()
    assert tcp[2] > hole[2] - 0.001  # on the rim, not in the hole
    assert expert.phase == "search"
    est_xy, _ = expert.estimate()
    assert np.allclose(expert.center, est_xy)
    robot = plug_env.unwrapped.robot
    r = np.linalg.norm(tcp[:2] - est_xy)
    if r <= 0.009:  # the spiral resumed at its turn through the contact point
        assert abs(expert.spiral_pitch * expert.theta / (2 * np.pi) - r) < expert.spiral_pitch
    # the next commanded point is on the spiral around the estimate, at the rim's height
    nxt = robot.target_pos + label[:3] * robot.max_translation_m
    assert np.linalg.norm(nxt[:2] - est_xy) <= 0.0095
    assert abs(label[2]) < 0.05


# ---------------------------------------------------------------------------- CleanWhiteboard

BOARD_SEED = 1


@pytest.fixture
def board_env():
    e = make_env("fdvla_gym/CleanWhiteboard-v1", obs_mode="state")
    yield e
    e.close()


def _wiping(env, shadow=True, steps=8):
    """The expert moves the arm itself until it has wiped ``steps`` steps of its first lane."""
    env.reset(seed=BOARD_SEED)
    expert = env.unwrapped.make_expert(seed=BOARD_SEED, shadow=shadow)
    for _ in range(200):
        if expert.phase == "wipe":
            break
        env.step(expert.act({}))
    for _ in range(steps):
        env.step(expert.act({}))
    assert expert.phase == "wipe" and not env.unwrapped.protective_stopped
    return expert


def test_lifted_off_mid_wipe_it_feels_down_again(board_env):
    expert = _wiping(board_env)
    robot = board_env.unwrapped.robot
    label = _drive(board_env, expert, robot.target_pos + [0, 0, 0.02], 8)
    assert expert.phase == "descend"
    assert label[2] < -0.2 and np.abs(label[:2]).max() < 0.01  # straight down, quickly


def test_without_shadow_the_wipe_goes_on_in_the_air(board_env):
    expert = _wiping(board_env, shadow=False)
    robot = board_env.unwrapped.robot
    _drive(board_env, expert, robot.target_pos + [0, 0, 0.02], 8)
    assert expert.phase == "wipe"


def test_lifted_high_mid_wipe_the_approach_starts_again(board_env):
    expert = _wiping(board_env)
    robot = board_env.unwrapped.robot
    label = _drive(board_env, expert, robot.target_pos + [0, 0, 0.08], 25)
    assert expert.phase == "approach" and expert.tare_steps == 0
    assert expert.wp_index % 2 == 0  # back to the current stroke's start
    start = expert.waypoints[expert.wp_index]
    assert label[2] < 0  # down to the hover height
    assert np.dot(label[:2], start - robot.target_pos[:2]) >= 0


def test_moved_along_the_board_the_wipe_goes_on_from_there(board_env):
    expert = _wiping(board_env)
    robot = board_env.unwrapped.robot
    waypoint = expert.waypoints[expert.wp_index]
    # slide the felt 4 cm sideways (across the lane) at the commanded height
    goal = robot.target_pos + [0, 0.04 * np.sign(robot.target_pos[1] - waypoint[1] or 1), 0]
    label = _drive(board_env, expert, goal, 12, max_step=0.006)
    assert not board_env.unwrapped.protective_stopped
    assert board_env.unwrapped.task.contact_normal_force() > 0.5
    assert expert.phase == "wipe"
    assert expert.z_cmd == pytest.approx(robot.target_pos[2], abs=1.1e-3)
    waypoint = expert.waypoints[expert.wp_index]
    assert np.dot(label[:2], waypoint - robot.target_pos[:2]) > 0  # on toward its waypoint


def test_the_boards_wiped_state_is_the_progress(board_env):
    board_env.reset(seed=BOARD_SEED)
    expert = board_env.unwrapped.make_expert(seed=BOARD_SEED, shadow=True)
    task = board_env.unwrapped.task
    assert len(expert.waypoints) >= 4
    # someone wiped the first lane clean (the marks under its stroke)
    a, b = expert.waypoints[0], expert.waypoints[1]
    lo, hi = min(a[0], b[0]) - 0.03, max(a[0], b[0]) + 0.03
    under = (np.abs(task.mark_pos[:, 1] - a[1]) <= 0.045) & (task.mark_pos[:, 0] >= lo)
    under &= task.mark_pos[:, 0] <= hi
    task.erased |= under
    label = expert.act({})
    assert expert.wp_index >= 2 and expert.phase == "approach"
    above = expert.waypoints[expert.wp_index]
    assert np.dot(label[:2], above - board_env.unwrapped.robot.target_pos[:2]) > 0
    task.erased[:] = True  # ... and then the whole board
    expert.act({})
    assert expert.phase == "lift"


# -------------------------------------------------------------------- its own run in shadow


@pytest.mark.parametrize("env_id", ["fdvla_gym/InsertPlug-v1", "fdvla_gym/CleanWhiteboard-v1"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_shadow_expert_moving_the_arm_itself_still_succeeds(env_id, seed):
    from fdvla_gym.rollout import ExpertPolicy, run_episode

    env = make_env(env_id, obs_mode="state")
    try:
        assert run_episode(env, ExpertPolicy(env, shadow=True), seed).success
    finally:
        env.close()
