"""Issue #23: deploy survives a bad network, a slow server and a hostile client."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _deploy_helpers import KinematicRobot

from fdvla_gym import spec
from fdvla_gym.deploy.client import RemoteAgent, RequestTimeout
from fdvla_gym.deploy.runtime import DeployRuntime
from fdvla_gym.deploy.safety import SafetyLayer, SafetyLimits
from fdvla_gym.deploy.server import PolicyServer

pytestmark = pytest.mark.timeout(120)


class FirstCallSlow:
    """Its first ``act`` takes ``delay`` seconds (longer than the client's request timeout)."""

    name, requires = "first_call_slow", frozenset()

    def __init__(self, delay: float = 1.0) -> None:
        self.delay, self.calls = delay, 0

    def reset(self, seed=None) -> None:
        pass

    def act(self, obs):
        self.calls += 1
        if self.calls == 1:
            time.sleep(self.delay)
        return np.full(spec.ACTION_DIM, self.calls / 100, np.float32)


def test_a_late_reply_is_dropped_by_id_and_the_next_request_gets_its_own():
    with (
        PolicyServer(FirstCallSlow, port=0) as server,
        RemoteAgent(server.url, timeout_s=0.3) as remote,
    ):
        with pytest.raises(RequestTimeout):
            remote.act({})
        time.sleep(0.9)  # the late reply (to request 1) is on the wire now
        assert remote.act({})[0] == pytest.approx(0.02)  # the second call's own reply
        assert remote.late_replies == 1 and remote.ping() > 0


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_reply_slower_than_the_timeout_is_a_lost_link_not_a_crash(mode):
    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=5))
    with (
        PolicyServer(FirstCallSlow, port=0) as server,
        RemoteAgent(server.url, timeout_s=0.3) as remote,
    ):
        runtime = DeployRuntime(remote, safe, mode=mode, realtime=True, max_steps=30)
        result = runtime.run_episode(seed=0)
        runtime.close()
    safe.close()
    assert result.steps == 30 and result.latched is None
    assert result.link_losses >= 1 and robot.stop_times  # the robot was stopped and held still
    moving = [a for _, a in robot.sent if a[0] > 0]
    assert moving and all(a[0] > 0.01 for a in moving)  # never the timed-out request's action
    assert remote.late_replies >= 1  # the requests queued behind the slow one timed out too
