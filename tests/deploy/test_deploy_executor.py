"""Chunk executor: sync order, async due ticks, past-due drops, merge rules, hold-still;
a slow policy in real time never makes the robot execute a past-due action."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from _deploy_helpers import KinematicRobot

from fdvla_gym import spec
from fdvla_gym.deploy.executor import ChunkExecutor, TimedAction, merge_chunks
from fdvla_gym.deploy.runtime import DeployRuntime

pytestmark = pytest.mark.timeout(60)
HOLD = np.zeros(spec.ACTION_DIM, np.float32)


class ChunkPolicy:
    """Chunks of ``n`` actions; action i of chunk c is ``[c, i, ...] / 100``; optional gate."""

    name = "chunks"
    requires = frozenset()

    def __init__(self, n: int = 4, delay: float = 0.0, gate: threading.Event | None = None) -> None:
        self.n, self.delay, self.gate = n, delay, gate
        self.calls: list[tuple[float, float]] = []  # (obs time, call time)
        self.chunks: list[np.ndarray] = []

    def reset(self, seed=None) -> None:
        pass

    @property
    def actions_per_call(self) -> int:
        return self.n

    def act(self, obs):
        raise AssertionError("the executor asks a chunked agent for chunks")

    def act_chunk(self, obs):
        if self.gate is not None:
            self.gate.wait(5)
        if self.delay:
            time.sleep(self.delay)
        c = len(self.chunks) + 1
        chunk = np.zeros((self.n, spec.ACTION_DIM), np.float32)
        chunk[:, 0] = c / 100
        chunk[:, 1] = np.arange(self.n) / 100
        self.chunks.append(chunk)
        self.calls.append((float(obs.get("time", 0.0)), time.monotonic()))
        return chunk

    @staticmethod
    def decode(action: np.ndarray) -> tuple[int, int]:
        return int(round(action[0] * 100)), int(round(action[1] * 100))


def test_sync_executes_a_chunk_in_order_then_asks_again():
    policy = ChunkPolicy(n=3)
    ex = ChunkExecutor(policy, lambda: HOLD, mode="sync")
    got = [ChunkPolicy.decode(ex.step({}, t).action) for t in range(7)]
    assert got == [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2), (3, 0)]
    assert len(policy.chunks) == 3


def test_async_drops_past_due_actions_and_holds_while_waiting():
    gate = threading.Event()
    policy = ChunkPolicy(n=5, gate=gate)
    ex = ChunkExecutor(policy, lambda: HOLD, mode="async", wait_budget_s=0.0)
    first = ex.step({}, 0)  # request for tick 0 goes out; nothing queued yet
    assert first.source == "hold" and np.array_equal(first.action, HOLD)
    assert ex.step({}, 1).source == "hold"
    gate.set()
    deadline = time.monotonic() + 2
    while not ex._pending.future.done() and time.monotonic() < deadline:
        time.sleep(0.001)
    step = ex.step({}, 2)  # the chunk for tick 0 arrives at tick 2: actions 0 and 1 are past due
    assert step.source == "policy" and ChunkPolicy.decode(step.action) == (1, 2)
    assert step.dropped == 2 and step.due == 2


def test_empty_queue_gives_hold_not_a_stale_action():
    policy = ChunkPolicy(n=2, gate=threading.Event())  # never answers
    ex = ChunkExecutor(
        policy, lambda: np.full(spec.ACTION_DIM, 0.5, np.float32), mode="async", wait_budget_s=0.0
    )
    ex._insert(np.full((2, spec.ACTION_DIM), 0.9, np.float32), 0, 99)  # a chunk for ticks 0, 1
    assert ex.step({}, 0).action[0] == pytest.approx(0.9)
    for t in range(3, 6):  # tick 1's action is stale now; the queue is empty otherwise
        step = ex.step({}, t)
        assert step.source == "hold" and step.action[0] == pytest.approx(0.5)
    assert ex.dropped_total == 1


def _timed(values, start, chunk_id):
    return [
        TimedAction(np.full(spec.ACTION_DIM, v, np.float32), start + i, chunk_id, i)
        for i, v in enumerate(values)
    ]


def test_merge_latest_replaces_from_the_new_chunks_first_tick():
    old = _timed([1, 1, 1, 1], 10, 1)
    new = _timed([2, 2, 2], 12, 2)
    merged = merge_chunks(old, new, "latest")
    assert [a.due for a in merged] == [10, 11, 12, 13, 14]
    assert [float(a.action[0]) for a in merged] == [1, 1, 2, 2, 2]


def test_merge_blend_weights_rise_linearly_over_the_overlap():
    old = _timed([0, 0, 0, 0], 10, 1)
    new = _timed([1, 1, 1, 1], 12, 2)  # overlap: ticks 12 and 13 (n = 2)
    merged = merge_chunks(old, new, "blend")
    assert [a.due for a in merged] == [10, 11, 12, 13, 14, 15]
    np.testing.assert_allclose([a.action[0] for a in merged], [0, 0, 1 / 3, 2 / 3, 1, 1], rtol=1e-6)


def test_executor_rejects_unknown_settings():
    with pytest.raises(ValueError, match="mode"):
        ChunkExecutor(ChunkPolicy(), lambda: HOLD, mode="fast")
    with pytest.raises(ValueError, match="merge"):
        ChunkExecutor(ChunkPolicy(), lambda: HOLD, merge="average")


class StampedRobot(KinematicRobot):
    def get_observation(self):
        obs = super().get_observation()
        obs["time"] = time.monotonic()
        return obs


def test_slow_policy_never_makes_the_robot_execute_a_past_due_action():
    period = 1 / 20
    policy = ChunkPolicy(n=8, delay=1.6 * period)  # slower than one control period
    robot = StampedRobot()
    runtime = DeployRuntime(policy, robot, mode="async", rate_hz=20, realtime=True, max_steps=50)
    result = runtime.run_episode(seed=0)
    runtime.close()
    executed = 0
    for t_send, action in robot.sent:
        if not action[0]:
            continue  # hold-still
        c, i = ChunkPolicy.decode(action)
        obs_time, _ = policy.calls[c - 1]
        lateness = t_send - (obs_time + i * period)
        assert lateness < 0.5 * period, (
            f"chunk {c} action {i} executed {lateness * 1e3:.0f} ms after it was due"
        )
        assert i >= 1  # action 0 of every chunk was due before the reply could arrive
        executed += 1
    assert executed >= 20 and result.dropped > 0 and result.holds >= 1
