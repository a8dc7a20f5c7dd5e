"""The deploy runtime end to end: a served agent through executor + safety + SimRobot equals
``evaluate`` on the same seed; losing the server stops the robot within one control period and
the client reconnects; episodes are recorded as LeRobot v3 datasets."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from _deploy_helpers import KinematicRobot, QuickAgent

from fdvla_gym import agents, spec
from fdvla_gym.deploy.client import RemoteAgent
from fdvla_gym.deploy.policy import agent_factory
from fdvla_gym.deploy.robots.sim import SimRobot
from fdvla_gym.deploy.runtime import DeployRuntime, SafetyLatchedError
from fdvla_gym.deploy.safety import SafetyLayer, SafetyLimits
from fdvla_gym.deploy.server import PolicyServer

pytestmark = pytest.mark.timeout(180)
RECORDER_NAME = "_deploy_test_recorder"
RECORDED: list[np.ndarray] = []
_CHECKPOINT: dict[str, str] = {}


class _Recording:
    """A loaded checkpoint whose every ``act`` result is appended to :data:`RECORDED`."""

    def __init__(self) -> None:
        self.inner = agents.load(_CHECKPOINT["path"])
        self.name, self.requires, self.config = (
            self.inner.name,
            self.inner.requires,
            self.inner.config,
        )

    def reset(self, seed=None) -> None:
        self.inner.reset(seed=seed)

    def act(self, obs):
        action = self.inner.act(obs)
        RECORDED.append(np.array(action, copy=True))
        return action


def _register_recorder(path: str) -> None:
    _CHECKPOINT["path"] = path
    if RECORDER_NAME not in agents.available():
        agents.register_agent(
            RECORDER_NAME, _Recording, description="test: records evaluate's actions",
            kind="imitation", requires={"images", "state", "instruction"},
        )  # fmt: skip


def test_sync_deploy_through_server_safety_and_simrobot_equals_evaluate(tiny_checkpoint):
    from fdvla_gym.evaluate import EVAL_SEED_START, evaluate

    seed, steps = EVAL_SEED_START + 3, 25
    _register_recorder(tiny_checkpoint)
    RECORDED.clear()
    report = evaluate(
        RECORDER_NAME, "PressButton", episodes=1, seed_start=seed, max_episode_steps=steps
    )
    expected = list(RECORDED)
    episode = report["per_episode"][0]

    with (
        PolicyServer(agent_factory(tiny_checkpoint), port=0) as server,
        RemoteAgent(server.url) as remote,
    ):
        obs_spec = remote.metadata["observation"]
        robot = SafetyLayer(
            SimRobot(
                "PressButton",
                obs_mode=obs_spec["obs_mode"],
                image_size=obs_spec["image_size"],
                max_episode_steps=steps,
            )
        )
        runtime = DeployRuntime(remote, robot, mode="sync", realtime=False)
        result = runtime.run_episode(seed=seed)
        runtime.close()
        robot.close()
    assert result.steps == episode["steps"] == len(expected)
    np.testing.assert_array_equal(np.stack(result.sent_actions), np.stack(expected))
    np.testing.assert_array_equal(np.stack(result.raw_actions), np.stack(expected))
    assert result.success == episode["success"]
    assert result.episode_return == pytest.approx(episode["return"], abs=1e-9)
    assert result.events == [] and result.holds == 0 and result.dropped == 0  # nothing intervened


def test_killing_the_server_stops_the_robot_within_one_period_and_the_client_reconnects():
    period = 1 / 20
    server = PolicyServer(QuickAgent, port=0).start()
    port = server.port
    remote = RemoteAgent(server.url, timeout_s=2)
    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=5))
    runtime = DeployRuntime(remote, safe, mode="async", rate_hz=20, realtime=True, max_steps=70)
    box: dict = {}
    thread = threading.Thread(target=lambda: box.setdefault("result", runtime.run_episode(seed=0)))
    thread.start()
    time.sleep(1.0)
    t_kill = time.monotonic()
    server.stop()
    time.sleep(0.6)
    sent_while_down = len(robot.sent)
    restarted = PolicyServer(QuickAgent, port=port).start()
    thread.join(10)
    runtime.close()
    result = box["result"]
    assert result.link_losses == 1
    assert robot.stop_times, "the robot was never stopped"
    assert robot.stop_times[0] - t_kill <= period, (
        f"stopped {1e3 * (robot.stop_times[0] - t_kill):.0f} ms after the kill"
    )
    moving_after = [a for t, a in robot.sent[sent_while_down:] if a[0] > 0]
    assert moving_after, "no policy action after the server came back"
    down = [a for t, a in robot.sent if robot.stop_times[0] <= t < robot.stop_times[0] + 0.5]
    assert down and all(not a[:6].any() for a in down)  # hold-still while the link was down
    assert remote.connected
    remote.close()
    restarted.stop()
    safe.close()


def test_an_episode_does_not_start_while_latched():
    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1)))
    safe.estop()
    runtime = DeployRuntime(QuickAgent(), safe, realtime=False, max_steps=3)
    with pytest.raises(SafetyLatchedError, match="estop"):
        runtime.run_episode(seed=0)
    safe.rearm()
    assert runtime.run_episode(seed=0).steps == 3
    safe.close()


def test_a_latch_mid_episode_ends_it_and_is_reported():
    robot = KinematicRobot(wrench=np.zeros(6))
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1)))

    class Spiker(QuickAgent):
        calls = 0

        def act(self, obs):
            Spiker.calls += 1
            if Spiker.calls == 5:
                robot.wrench_value = np.array([0, 0, 90.0, 0, 0, 0])
            return super().act(obs)

    runtime = DeployRuntime(Spiker(), safe, realtime=False, max_steps=50)
    result = runtime.run_episode(seed=0)
    assert result.latched == "force_limit" and result.steps == 5 and len(robot.sent) == 4
    safe.close()


def test_deployed_episodes_are_recorded_as_a_lerobot_v3_dataset(tmp_path):
    import json

    from fdvla_gym.data.reader import LeRobotV3Dataset
    from fdvla_gym.deploy.record import EpisodeRecorder

    robot = SafetyLayer(SimRobot("PressButton", obs_mode="rgb", image_size=32, max_episode_steps=6))
    recorder = EpisodeRecorder(tmp_path / "ds")
    policy = agents.make("random")
    runtime = DeployRuntime(policy, robot, realtime=False, subscribers=[recorder])
    results = runtime.run(2, seed_start=7)
    recorder.close()
    robot.close()
    ds = LeRobotV3Dataset(tmp_path / "ds")
    assert len(ds) == 12
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    for key in ("observation.images.main", "observation.state", "observation.force", "action", "action.raw",
                "deploy.latency_ms", "deploy.flags", "deploy.safety"):  # fmt: skip
        assert key in info["features"], key
    np.testing.assert_allclose(
        ds.column("action")[:6], np.stack(results[0].sent_actions), atol=1e-7
    )
    np.testing.assert_allclose(
        ds.column("action.raw")[:6], np.stack(results[0].raw_actions), atol=1e-7
    )
    assert ds.column("deploy.safety").shape == (12, len(info["features"]["deploy.safety"]["names"]))


class _SlowChunks(QuickAgent):
    actions_per_call = 3

    def act_chunk(self, obs):
        time.sleep(0.3)
        return np.full((3, spec.ACTION_DIM), 0.1, np.float32)


def test_sync_waits_for_a_slow_policy_without_tripping_the_watchdog():
    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=0.1))
    runtime = DeployRuntime(_SlowChunks(), safe, mode="sync", realtime=True, max_steps=7)
    result = runtime.run_episode(seed=0)
    assert result.latched is None and result.steps == 7 and len(robot.sent) == 7
    safe.close()


def test_a_hung_control_loop_trips_the_watchdog():
    class Hang:
        def on_step(self, record):
            if record.tick == 2:
                time.sleep(0.4)

    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=0.1))
    runtime = DeployRuntime(QuickAgent(), safe, realtime=True, max_steps=20, subscribers=[Hang()])
    result = runtime.run_episode(seed=0)
    assert result.latched == "watchdog" and result.steps == 3 and len(robot.sent) == 3
    assert [e.kind for e in result.events] == ["watchdog"]
    safe.close()


def test_an_episode_ending_in_a_protective_stop_latches_the_safety_layer():
    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1)))

    class StopsAtThree(QuickAgent):
        n = 0

        def act(self, obs):
            StopsAtThree.n += 1
            if StopsAtThree.n == 3:
                robot.faults["protective_stop"] = True
            return super().act(obs)

    result = DeployRuntime(StopsAtThree(), safe, realtime=False, max_steps=3).run_episode(seed=0)
    assert result.latched == "robot_fault" and safe.latched.detail == "protective_stop"
    safe.close()
