"""Chunk execution: turn a policy's action chunks into one action per control tick.

Time is counted in control ticks (``tick`` k happens at ``t0 + k / control_hz``); every queued
action carries the tick it is due at, so "past due" is exact and independent of float jitter.

``sync``: ask for a chunk, execute its actions on consecutive ticks, ask again when it is used
up. The runtime waits for the reply (the robot holds still; in simulation time does not pass),
so the chunk starts at the tick it is executed at and nothing is ever late.

``async``: the request for the next chunk goes out from a background thread as soon as the queue
holds ``<= threshold * chunk_size`` actions, with the tick of the observation it was computed
from; action ``i`` of that chunk is due at ``obs_tick + i``. The control loop never waits:

- actions whose due tick has passed when they arrive (or later) are dropped, never executed;
- overlapping chunks are merged by ``merge``:

  * ``"latest"`` (default): from the new chunk's first due tick on, the new chunk replaces what
    was queued (the freshest observation wins);
  * ``"blend"``: on ticks both chunks cover, ``w * new + (1 - w) * old`` with ``w`` rising
    linearly from ``1 / (n + 1)`` to ``n / (n + 1)`` over the ``n`` overlapping ticks (smooth
    hand-over at chunk boundaries), then the new chunk alone;

- an empty queue gives the robot's hold-still action, never a stale one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fdvla_gym.deploy.policy import agent_chunk

MODES = ("sync", "async")


class PolicyTimeoutError(TimeoutError):
    """A local policy gave no chunk within the executor's ``policy_timeout_s`` (sync mode)."""


MERGE_RULES = ("latest", "blend")


@dataclass
class TimedAction:
    """One queued action: due at control tick ``due``; from chunk ``chunk_id`` position ``index``."""

    action: np.ndarray
    due: int
    chunk_id: int
    index: int


@dataclass
class ExecutorStep:
    """What the executor gave for one tick."""

    action: np.ndarray
    tick: int
    source: str  # "policy" or "hold"
    due: int | None = None
    chunk_id: int | None = None
    dropped: int = 0
    inference_ms: float | None = None  # the latest chunk's round trip, when one arrived this tick
    error: str | None = None


@dataclass
class _Pending:
    future: Future
    obs_tick: int
    started: float
    meta: dict = field(default_factory=dict)


class ChunkExecutor:
    """Args:
    policy: a local agent or :class:`~fdvla_gym.deploy.client.RemoteAgent` (chunks via
        :func:`~fdvla_gym.deploy.policy.agent_chunk`).
    hold: zero-arg callable giving the hold-still action (``robot.hold_action``).
    mode: ``"sync"`` or ``"async"``.
    threshold: async only; ask ahead when the queue holds at most this fraction of a chunk.
    merge: async only; ``"latest"`` or ``"blend"`` (see the module docstring).
    wait_budget_s: async only; when nothing is due this tick, wait at most this long for the
        request in flight (a policy faster than that acts on the tick it saw; default 20 ms,
        under half a 20 Hz period).
    policy_timeout_s: sync only, local policies only (a remote one has its request timeout):
        a chunk that takes longer raises :class:`PolicyTimeoutError` (the call is left running
        in its thread; the runtime latches the watchdog). None: wait for ever.
    """

    def __init__(
        self,
        policy: Any,
        hold: Callable[[], np.ndarray],
        mode: str = "sync",
        threshold: float = 0.5,
        merge: str = "latest",
        clock: Callable[[], float] | None = None,
        wait_budget_s: float = 0.02,
        policy_timeout_s: float | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"executor mode must be one of {MODES}, got {mode!r}")
        if merge not in MERGE_RULES:
            raise ValueError(f"merge rule must be one of {MERGE_RULES}, got {merge!r}")
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {threshold}")
        self.policy, self.hold, self.mode = policy, hold, mode
        self.threshold, self.merge = float(threshold), merge
        self.wait_budget_s = float(wait_budget_s)
        self.clock = clock or time.perf_counter
        self.queue: list[TimedAction] = []
        self._chunks = 0
        self._chunk_len = 1
        self._pending: _Pending | None = None
        self._pool = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="chunk")
            if mode == "async"
            else None
        )
        remote = hasattr(policy, "connected")  # RemoteAgent: bounded by its request timeout
        self.policy_timeout_s = None if remote else policy_timeout_s
        self._sync_pool: ThreadPoolExecutor | None = None
        self.dropped_total = 0
        self.last_error: str | None = None
        self.last_exception: BaseException | None = None  # async: what the last request raised

    def reset(self) -> None:
        """Forget queued actions and any request in flight (its reply is ignored)."""
        self.queue = []
        self._pending = None
        self.last_error = None
        self.last_exception = None

    def close(self) -> None:
        for pool in (self._pool, self._sync_pool):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)

    def will_block(self) -> bool:
        """True when the next :meth:`step` waits for the policy (sync mode, queue used up)."""
        return self.mode == "sync" and not self.queue

    # ------------------------------------------------------------------ per tick
    def step(self, obs: Mapping[str, Any], tick: int) -> ExecutorStep:
        """The action for control tick ``tick`` given the newest observation ``obs``."""
        if self.mode == "sync":
            return self._step_sync(obs, tick)
        return self._step_async(obs, tick)

    def _step_sync(self, obs: Mapping[str, Any], tick: int) -> ExecutorStep:
        inference_ms = None
        if not self.queue:
            started = self.clock()
            chunk = self._bounded_chunk(obs)
            inference_ms = (self.clock() - started) * 1e3
            self._insert(chunk, tick, self._next_chunk_id())
        item = self.queue.pop(0)
        return ExecutorStep(item.action, tick, "policy", item.due, item.chunk_id, 0, inference_ms)

    def _bounded_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        if self.policy_timeout_s is None:
            return agent_chunk(self.policy, obs)
        if self._sync_pool is None:
            self._sync_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        future = self._sync_pool.submit(agent_chunk, self.policy, obs)
        try:
            return future.result(timeout=self.policy_timeout_s)
        except TimeoutError:
            self._sync_pool.shutdown(wait=False)  # its thread is stuck in the policy: a new one
            self._sync_pool = None
            raise PolicyTimeoutError(
                f"the policy gave no action within {self.policy_timeout_s:g} s"
            ) from None

    def _step_async(self, obs: Mapping[str, Any], tick: int) -> ExecutorStep:
        inference_ms, error = self._collect(tick)
        dropped = self._drop_past_due(tick)
        if self._pending is None and len(self.queue) <= self.threshold * self._chunk_len:
            self._pending = _Pending(
                self._pool.submit(agent_chunk, self.policy, dict(obs)), tick, self.clock()
            )
        if not (self.queue and self.queue[0].due == tick) and self._pending is not None:
            # nothing due now: give the request in flight a bounded part of this tick
            try:
                self._pending.future.exception(timeout=self.wait_budget_s)
            except TimeoutError:
                pass
            ms, err = self._collect(tick)
            inference_ms, error = ms if ms is not None else inference_ms, err or error
            dropped += self._drop_past_due(tick)
        if self.queue and self.queue[0].due == tick:
            item = self.queue.pop(0)
            return ExecutorStep(
                item.action, tick, "policy", item.due, item.chunk_id, dropped, inference_ms, error
            )
        return ExecutorStep(self._hold(), tick, "hold", None, None, dropped, inference_ms, error)

    def _hold(self) -> np.ndarray:
        return np.asarray(self.hold(), dtype=np.float32)

    def _collect(self, tick: int) -> tuple[float | None, str | None]:
        pending = self._pending
        if pending is None or not pending.future.done():
            return None, None
        self._pending = None
        elapsed = (self.clock() - pending.started) * 1e3
        try:
            chunk = pending.future.result(timeout=0)
        except Exception as err:  # noqa: BLE001 - reported; the loop decides what to do
            self.last_exception = err
            self.last_error = f"{type(err).__name__}: {err}"
            return elapsed, self.last_error
        self._insert(chunk, pending.obs_tick, self._next_chunk_id())
        return elapsed, None

    def _drop_past_due(self, tick: int) -> int:
        keep = [a for a in self.queue if a.due >= tick]
        dropped = len(self.queue) - len(keep)
        self.queue = keep
        self.dropped_total += dropped
        return dropped

    def _next_chunk_id(self) -> int:
        self._chunks += 1
        return self._chunks

    def _insert(self, chunk: np.ndarray, first_due: int, chunk_id: int) -> None:
        chunk = np.asarray(chunk, dtype=np.float32)
        self._chunk_len = max(self._chunk_len, len(chunk))
        new = [TimedAction(chunk[i].copy(), first_due + i, chunk_id, i) for i in range(len(chunk))]
        self.queue = merge_chunks(self.queue, new, self.merge)


def merge_chunks(
    old: list[TimedAction], new: list[TimedAction], rule: str = "latest"
) -> list[TimedAction]:
    """Merge a new chunk into the queue (both sorted by ``due``); see the module docstring."""
    if not new:
        return list(old)
    start = new[0].due
    before = [a for a in old if a.due < start]
    if rule == "latest":
        return before + new
    overlap = {a.due: a for a in old if a.due >= start}
    shared = [a for a in new if a.due in overlap]
    n = len(shared)
    merged = []
    k = 0
    for item in new:
        if item.due in overlap:
            k += 1
            w = k / (n + 1)
            action = (w * item.action + (1 - w) * overlap[item.due].action).astype(np.float32)
            merged.append(TimedAction(action, item.due, item.chunk_id, item.index))
        else:
            merged.append(item)
    return before + merged
