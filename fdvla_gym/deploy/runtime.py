"""The deploy loop: policy (local or remote) -> chunk executor -> robot (behind the safety layer).

One tick (20 Hz by default)::

    obs = robot.get_observation()
    step = executor.step(obs, tick)          # action due now, or hold-still
    sent = robot.send_action(step.action)    # what the robot actually got (after safety)
    subscribers.on_step(record)

Subscribers (``on_episode_start(info)``, ``on_step(record)``, ``on_episode_end(result)``; also
``before_first_action(obs)``, the episode's first observation before anything moves) see
everything; :class:`~fdvla_gym.deploy.record.EpisodeRecorder` is the one that writes a LeRobot v3
dataset. They are notified through :func:`fdvla_gym.rollout.notify`, with the same three hooks as
the simulation episode loop (:func:`fdvla_gym.rollout.run_episode`).

Why this is not ``run_episode``: a robot is not a gymnasium env. The loop reads an observation,
sends an action and asks for a status (there is no ``step`` returning the next observation and a
reward); actions come from a chunk executor that may hold still while a chunk is in flight; ticks
are paced on the wall clock (and skipped when the loop falls behind); a lost policy link stops
the robot at once; the safety layer can latch mid-episode. The events carry what only this loop
knows (raw vs sent action, latencies, safety events), so they are deploy's own types.

The safety watchdog watches this loop. In ``sync`` mode it is paused while the loop waits for a
chunk on purpose (the robot holds still; the client's request timeout bounds a remote wait,
``policy_timeout_s`` a local one, whose expiry latches the watchdog) and re-armed by the next
action.

Losing the policy server (the websocket closes, or a request fails or times out) stops the
robot at once, holds still, and retries the connection in the background; the queue restarts on
reconnect. At an episode boundary the runtime waits for a lost server (``reconnect_timeout_s``).
An episode ends when the robot says ``done``, after ``max_steps``, or when the safety layer
latches (the latch survives until a person re-arms it). An episode cut short by an exception
(Ctrl-C, a server error, a crash) stops the robot and still reaches ``on_episode_end``, with
``EpisodeResult.aborted`` naming why, before the exception propagates.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from fdvla_gym.deploy.executor import ChunkExecutor, ExecutorStep, PolicyTimeoutError
from fdvla_gym.deploy.policy import PRIVILEGED_ENV
from fdvla_gym.deploy.robots.base import Robot
from fdvla_gym.deploy.safety import SafetyEvent, SafetyLayer
from fdvla_gym.rollout import notify


class SafetyLatchedError(RuntimeError):
    """An episode cannot start while the safety layer is latched (re-arm first)."""


class ObservationMismatchError(ValueError):
    """The robot's observation lacks what the policy needs (checked before the first action)."""


def check_observation(policy: Any, obs: dict[str, Any]) -> None:
    """Compare what ``policy`` needs (``requires``; a remote policy's metadata: cameras, state
    length) with the robot's first observation; raises
    :class:`ObservationMismatchError` naming every difference. Image sizes are not compared:
    the agent resizes what it gets."""
    name = getattr(policy, "name", type(policy).__name__)
    problems = []
    need = set(getattr(policy, "requires", ()) or ()) - {PRIVILEGED_ENV}  # a sim's expert
    missing = sorted(
        k for k in need if obs.get(k) is None or (isinstance(obs[k], dict) and not obs[k])
    )
    if missing:
        problems.append(f"needs observation key(s) {missing}; the robot gives {sorted(obs)}")
    meta = getattr(policy, "metadata", None)
    want = meta.get("observation") if isinstance(meta, dict) else None
    if isinstance(want, dict):
        images = obs.get("images") or {}
        if want.get("obs_mode", "state") != "state" and images:
            cams = sorted(set(want.get("cameras") or ()) - set(images))
            if cams:
                problems.append(f"needs camera(s) {cams}; the robot gives {sorted(images)}")
        names = want.get("state_names")
        state = obs.get("state")
        if "state" in need and names and state is not None and np.size(state) != len(names):
            problems.append(
                f"needs a state of {len(names)} values; the robot gives {np.size(state)}"
            )
    if problems:
        raise ObservationMismatchError(f"policy {name}: " + "; ".join(problems))


@dataclass
class StepRecord:
    """One tick as the subscribers see it (``obs`` is what the policy saw before acting)."""

    tick: int
    obs: dict[str, Any]
    raw_action: np.ndarray
    sent_action: np.ndarray
    source: str
    due: int | None
    dropped: int
    inference_ms: float | None
    loop_ms: float
    observation_age_ms: float
    events: list[SafetyEvent]
    status: dict[str, Any]


@dataclass
class EpisodeResult:
    """Outcome of one deployed episode."""

    seed: int | None
    steps: int = 0
    success: bool = False
    episode_return: float = 0.0
    latched: str | None = None
    sent_actions: list[np.ndarray] = field(default_factory=list)
    raw_actions: list[np.ndarray] = field(default_factory=list)
    events: list[SafetyEvent] = field(default_factory=list)
    holds: int = 0
    dropped: int = 0
    overruns: int = 0
    link_losses: int = 0
    stop_times: list[float] = field(default_factory=list)
    wall_time_s: float = 0.0
    aborted: str | None = None  # why the episode ended early (Ctrl-C, a server error, a crash)


class Subscriber(Protocol):
    """What the runtime notifies: the hooks of :class:`fdvla_gym.rollout.Subscriber` with the
    deploy loop's events (any of the three may be left out)."""

    def on_episode_start(self, info: dict[str, Any]) -> None: ...
    def on_step(self, record: StepRecord) -> None: ...
    def on_episode_end(self, result: EpisodeResult) -> None: ...


class _Link:
    """Watches a remote policy's connection and reconnects in the background."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.remote = hasattr(policy, "connected") and hasattr(policy, "reconnect")
        self._thread: threading.Thread | None = None

    def up(self) -> bool:
        return (not self.remote) or bool(self.policy.connected)

    def retry(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self.policy.reconnect, daemon=True)
            self._thread.start()

    def wait(self, timeout_s: float) -> None:
        """Let a background reconnection attempt finish (before reconnecting in the foreground)."""
        if self._thread is not None:
            self._thread.join(timeout_s)


class DeployRuntime:
    """Args:
    policy: local agent or :class:`~fdvla_gym.deploy.client.RemoteAgent`.
    robot: any :class:`Robot` (wrap it in :class:`SafetyLayer`; the CLI always does).
    mode / merge / threshold: the :class:`ChunkExecutor` settings.
    rate_hz: control rate. realtime: pace ticks on the wall clock (False: as fast as possible).
    max_steps: per-episode cap (None: until the robot reports ``done``).
    policy_timeout_s: sync mode, local policy: a chunk that takes longer latches the watchdog
        (a remote policy is bounded by its request timeout instead).
    reconnect_timeout_s: at an episode boundary, how long to wait for a lost policy server
        (reconnecting) before giving up with :class:`DeployConnectionError`.
    subscribers: objects with ``on_episode_start`` / ``on_step`` / ``on_episode_end``.
    progress: show a tqdm bar per episode.
    """

    def __init__(
        self,
        policy: Any,
        robot: Robot,
        mode: str = "sync",
        rate_hz: float = 20.0,
        realtime: bool = True,
        max_steps: int | None = None,
        subscribers: Iterable[Any] = (),
        merge: str = "latest",
        threshold: float = 0.5,
        progress: bool = False,
        clock: Callable[[], float] = time.perf_counter,
        reconnect_timeout_s: float = 30.0,
        policy_timeout_s: float | None = 10.0,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.policy, self.robot = policy, robot
        self.period = 1.0 / float(rate_hz)
        self.realtime, self.max_steps, self.progress = realtime, max_steps, progress
        self.subscribers = list(subscribers)
        self.clock = clock
        self.executor = ChunkExecutor(
            policy, robot.hold_action, mode=mode, threshold=threshold, merge=merge, clock=clock,
            wait_budget_s=min(0.02, 0.4 * self.period), policy_timeout_s=policy_timeout_s,
        )  # fmt: skip
        self.link = _Link(policy)
        self._link_up = True
        self.reconnect_timeout_s = float(reconnect_timeout_s)
        self._aborted: EpisodeResult | None = None
        self.results: list[EpisodeResult] = []  # of the latest run(), also when it raised

    def run(
        self, episodes: int | None = None, seed_start: int = 0, seeds: Iterable[int] | None = None
    ) -> list[EpisodeResult]:
        """``episodes`` episodes on seeds ``seed_start, seed_start + 1, ...`` (or on ``seeds``);
        stops after a latch. :attr:`results` holds the finished episodes even when it raises."""
        if seeds is None:
            seeds = range(seed_start, seed_start + int(episodes or 0))
        self.results = results = []
        for seed in seeds:
            self._aborted = None
            try:
                result = self.run_episode(seed)
            except BaseException:
                if self._aborted is not None:
                    results.append(self._aborted)
                raise
            results.append(result)
            if result.latched:
                break
        return results

    def _reset_policy(self, seed: int | None) -> None:
        """``policy.reset(seed)``; a lost remote policy is waited for (reconnecting) for up to
        ``reconnect_timeout_s`` while the robot stands still between episodes."""
        from fdvla_gym.deploy.client import DeployConnectionError

        deadline = time.monotonic() + self.reconnect_timeout_s
        while True:
            try:
                self.policy.reset(seed)
                return
            except DeployConnectionError as err:
                if not self.link.remote or time.monotonic() >= deadline:
                    raise DeployConnectionError(
                        f"{err} (waited {self.reconnect_timeout_s:g} s at the start of the "
                        f"episode on seed {seed})"
                    ) from err
            self.link.wait(max(0.0, deadline - time.monotonic()))
            if not self.link.up():
                self.policy.reconnect(timeout_s=min(1.0, max(0.1, deadline - time.monotonic())))
            if not self.link.up():
                time.sleep(min(0.25, max(0.0, deadline - time.monotonic())))

    def run_episode(self, seed: int | None = None) -> EpisodeResult:
        """One episode; the robot is stopped when it ends, however it ends."""
        latched = getattr(self.robot, "latched", None)
        if latched is not None:
            raise SafetyLatchedError(
                f"safety stop latched ({latched.kind}: {latched.detail}); re-arm first"
            )
        self.robot.reset(seed)
        self._reset_policy(seed)
        self.executor.reset()
        result = EpisodeResult(seed=seed)
        self._emit(
            "on_episode_start",
            {"seed": seed, "robot": self.robot.name, "policy": getattr(self.policy, "name", "")},
        )
        bar = _progress_bar(self.max_steps, seed) if self.progress else None
        started = self.clock()
        n_events = len(getattr(self.robot, "events", ()))
        try:
            self._loop(result, bar)
        except BaseException as err:
            self.robot.stop()
            if result.steps:  # the episode in progress is kept (recorded), marked as aborted
                result.aborted = _reason(err)
                result.wall_time_s = self.clock() - started
                result.events = list(getattr(self.robot, "events", ())[n_events:])
                self._aborted = result
                try:
                    self._emit("on_episode_end", result)
                except Exception as sub_err:  # noqa: BLE001 - the abort's cause is what counts
                    warnings.warn(f"saving the aborted episode failed: {sub_err}", stacklevel=2)
            raise
        finally:
            if bar is not None:
                bar.close()
            if isinstance(self.robot, SafetyLayer):
                self.robot.idle()
        result.wall_time_s = self.clock() - started
        result.events = list(getattr(self.robot, "events", ())[n_events:])  # incl. between ticks
        self._emit("on_episode_end", result)
        return result

    def _loop(self, result: EpisodeResult, bar: Any) -> None:
        t0, tick = self.clock(), 0
        self._link_up = True
        while True:
            tick_start = self.clock()
            obs = self.robot.get_observation()
            if result.steps == 0:  # before the first action is sent
                check_observation(self.policy, obs)
                self._emit("before_first_action", obs)
            n_events = len(getattr(self.robot, "events", ()))
            step = self._policy_step(obs, tick, result)
            sent = self.robot.send_action(step.action)
            status = self.robot.status()
            self._record(result, obs, step, sent, status, tick_start, n_events)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    hold=result.holds, dropped=result.dropped, success=status.get("is_success")
                )
            if (
                status.get("done")
                or status.get("safety_latched")
                or getattr(self.robot, "latched", None)
            ):
                break
            if self.max_steps is not None and result.steps >= self.max_steps:
                break
            tick, t0 = self._next_tick(tick, t0, result, step)
        if isinstance(self.robot, SafetyLayer):
            self.robot.check_faults()  # e.g. the episode ended in a protective stop
        st = self.robot.status()
        result.success = bool(st.get("is_success", False))
        latched = getattr(self.robot, "latched", None)
        result.latched = None if latched is None else latched.kind

    def _policy_step(self, obs: dict[str, Any], tick: int, result: EpisodeResult) -> ExecutorStep:
        from fdvla_gym.deploy.client import DeployConnectionError, RemoteError

        if self.link.up():
            if not self._link_up:
                self.executor.reset()  # a fresh queue after a reconnect (or a timed-out request)
                self._link_up = True
            if self.executor.will_block() and isinstance(self.robot, SafetyLayer):
                self.robot.idle()  # sync: the loop waits for the policy on purpose (robot holds)
            self.executor.last_exception = None
            try:
                step = self.executor.step(obs, tick)
            except DeployConnectionError as err:  # sync: the link closed or the request timed out
                step = ExecutorStep(self.robot.hold_action(), tick, "hold", error=str(err))
                lost = True
            except PolicyTimeoutError as err:  # sync: a local policy hangs
                if not isinstance(self.robot, SafetyLayer):
                    raise
                self.robot.trip_watchdog(str(err))
                return ExecutorStep(self.robot.hold_action(), tick, "hold", error=str(err))
            else:
                failure = self.executor.last_exception  # async: what the request raised
                if isinstance(failure, RemoteError):
                    raise failure  # the server answered with an error: no action will come
                lost = isinstance(failure, DeployConnectionError)
            if not lost and (step.error is None or self.link.up()):
                return step
        self._link_lost(result)  # a timeout is a lost link too: stop, hold, ask again next tick
        if not self.link.up():
            self.link.retry()
        return ExecutorStep(self.robot.hold_action(), tick, "hold", error="policy link down")

    def _link_lost(self, result: EpisodeResult) -> None:
        """First sight of a lost policy link: stop the robot now; the loop then holds still."""
        if self._link_up:
            self._link_up = False
            self.robot.stop()
            result.stop_times.append(time.monotonic())
            result.link_losses += 1
            self.executor.reset()

    def _sleep_until(self, due: float, result: EpisodeResult) -> None:
        """Sleep to ``due``, watching a remote link every 5 ms (a loss stops the robot at once)."""
        while True:
            now = self.clock()
            if now >= due:
                return
            if self.link.remote and self._link_up and not self.link.up():
                self._link_lost(result)
            time.sleep(min(0.005, due - now) if self.link.remote else due - now)

    def _next_tick(
        self, tick: int, t0: float, result: EpisodeResult, step: ExecutorStep
    ) -> tuple[int, float]:
        """The next tick index (skipping ticks the loop fell behind on) and the clock origin."""
        tick += 1
        if not self.realtime:
            return tick, t0
        now = self.clock()
        if self.executor.mode == "sync" and step.inference_ms is not None:
            t0 = max(t0, now - tick * self.period)  # the robot waited for the policy: re-base
        due = t0 + tick * self.period
        if now > due + self.period:  # fell behind by more than a tick: skip the missed ticks
            result.overruns += 1
            tick = int(math.floor((now - t0) / self.period))
            due = t0 + tick * self.period
        self._sleep_until(due, result)
        return tick, t0

    def _record(self, result: EpisodeResult, obs: dict, step: ExecutorStep, sent: np.ndarray,
                status: dict, tick_start: float, n_events: int) -> None:  # fmt: skip
        events = list(getattr(self.robot, "events", ())[n_events:])
        result.steps += 1
        result.episode_return += float(status.get("reward", 0.0) or 0.0)
        result.sent_actions.append(np.asarray(sent, np.float32))
        result.raw_actions.append(np.asarray(step.action, np.float32))
        result.events.extend(events)
        result.holds += step.source == "hold"
        result.dropped += step.dropped
        record = StepRecord(
            tick=step.tick, obs=obs, raw_action=np.asarray(step.action, np.float32),
            sent_action=np.asarray(sent, np.float32), source=step.source, due=step.due,
            dropped=step.dropped, inference_ms=step.inference_ms,
            loop_ms=(self.clock() - tick_start) * 1e3,
            observation_age_ms=float(status.get("observation_age_s", 0.0)) * 1e3,
            events=events, status=status,
        )  # fmt: skip
        self._emit("on_step", record)

    def _emit(self, hook: str, payload: Any) -> None:
        notify(self.subscribers, hook, payload)

    def close(self) -> None:
        self.executor.close()


def _reason(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}"[:300] if text else type(err).__name__


def _progress_bar(total: int | None, seed: int | None) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=f"deploy seed {seed}", unit="step", leave=False)


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """JSON-able summary: success rate (of the episodes that ran to their end), per-episode
    outcome, interventions, aborted episodes."""
    done = [r for r in results if r.aborted is None]
    return {
        "episodes": len(done),
        "successes": sum(r.success for r in done),
        "success_rate": (sum(r.success for r in done) / len(done)) if done else 0.0,
        "aborted": len(results) - len(done),
        "per_episode": [
            {
                "seed": r.seed, "success": r.success, "steps": r.steps, "return": r.episode_return,
                "latched": r.latched, "holds": r.holds, "dropped": r.dropped, "overruns": r.overruns,
                "link_losses": r.link_losses, "safety_events": [e.kind for e in r.events],
                "wall_time_s": r.wall_time_s, "aborted": r.aborted,
            }
            for r in results
        ],
    }  # fmt: skip
