"""Evaluation: success rate with a 95% Wilson interval on fixed evaluation seeds.

``fdvla-gym eval --agent <checkpoint dir or agent name> --task PressButton --episodes 30``

Evaluation seeds start at :data:`EVAL_SEED_START`; demonstrations use seeds from 0, so the
two never overlap. Episodes can run in parallel worker processes (``workers``); each worker
builds its own env and agent, so results do not depend on the number of workers.

Every episode runs through :func:`fdvla_gym.rollout.run_episode`; :class:`EpisodeLog` (the
per-episode record) and :class:`~fdvla_gym.video.VideoRecorder` subscribe to it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from fdvla_gym._fs import atomic_write_json, jsonable
from fdvla_gym.agent_env import (
    agent_image_size,
    build_agent,
    import_pybullet_quietly,
    is_privileged,
    joint_torque_for,
    make_env,
    obs_mode_for,
)
from fdvla_gym.agents.base import check_state_layout
from fdvla_gym.rollout import (
    DEMO_SEED_LIMIT,
    EVAL_SEED_START,
    EpisodeResult,
    Subscriber,
    run_episode,
    seed_episode,
)

__all__ = [  # build_agent, obs_mode_for, joint_torque_for: re-exported for existing callers
    "DEMO_SEED_LIMIT", "EVAL_SEED_START", "EpisodeLog", "build_agent", "episode_record",
    "evaluate", "import_pybullet_quietly", "joint_torque_for", "obs_mode_for", "run_episodes",
    "seeded_episodes",
    "wilson_interval",
]  # fmt: skip

# info keys that are not an episode's metrics (the force trace is long; success is its own key)
NOT_METRICS = ("force_true", "is_success")


def wilson_interval(
    successes: int, trials: int, z: float = 1.959963984540054
) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if trials <= 0:
        raise ValueError(f"trials must be > 0, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def episode_record(result: EpisodeResult, image_size: int) -> dict[str, Any]:
    """One episode's evaluation record (JSON types): seed, success, steps, return, wall time,
    the camera size and the env's final ``info`` entries as ``metrics``."""
    info = result.final_info
    return {
        "seed": int(result.seed),
        "success": bool(info["is_success"]),
        "steps": result.steps,
        "return": result.total_reward,
        "wall_time_s": result.wall_time_s,
        "image_size": int(image_size),
        "metrics": {k: jsonable(v, strict=False) for k, v in info.items() if k not in NOT_METRICS},
    }


class EpisodeLog(Subscriber):
    """Subscriber keeping :func:`episode_record` of every episode it sees, in order."""

    def __init__(self, image_size: int) -> None:
        self.image_size = int(image_size)
        self.records: list[dict[str, Any]] = []

    def on_episode_end(self, result: EpisodeResult) -> None:
        self.records.append(episode_record(result, self.image_size))


def agent_and_env(
    agent_spec: str,
    task: str,
    *,
    appearance: str = "default",
    force_sensor: str = "ur5e",
    image_size: int | None = None,
    joint_torque: str | None = None,
    cameras: bool = False,
    agent_overrides: dict | None = None,
    max_episode_steps: int | None = None,
) -> tuple[Any, Any, int]:
    """``(agent, env, camera size)`` for evaluating ``agent_spec`` on ``task``.

    The env has the cheapest observation mode with every key the agent requires (``cameras``:
    at least rgb, e.g. for videos), the agent's image size unless ``image_size`` is given and
    the joint-torque profile of its trained state layout unless ``joint_torque`` is given.
    A privileged agent is built with the env; another layout than the agent's is refused.
    """
    overrides = agent_overrides or {}
    probe = None if is_privileged(agent_spec) else build_agent(agent_spec, None, **overrides)
    mode = obs_mode_for(probe)
    size = image_size if image_size is not None else agent_image_size(probe)
    if cameras and mode == "state":
        mode = "rgb"
    env = make_env(task, max_episode_steps, obs_mode=mode, image_size=size, appearance=appearance,
                   force_sensor=force_sensor,
                   joint_torque=joint_torque or joint_torque_for(probe))  # fmt: skip
    try:
        agent = probe if probe is not None else build_agent(agent_spec, env, **overrides)
        trained = getattr(getattr(agent, "config", None), "state_names", None)
        if trained is not None:
            check_state_layout(agent_spec, trained, env.unwrapped.state_names)
    except BaseException:
        env.close()
        raise
    return agent, env, size


def run_episodes(
    agent_spec: str,
    task: str,
    seeds: Sequence[int],
    appearance: str = "default",
    force_sensor: str = "ur5e",
    image_size: int | None = None,
    video_seeds: Sequence[int] = (),
    joint_torque: str | None = None,
    video_dir: str | None = None,
    agent_overrides: dict | None = None,
    max_episode_steps: int | None = None,
) -> list[dict[str, Any]]:
    """Run one episode per seed in this process; returns one record per episode
    (:func:`episode_record`, plus ``"video"``: its path for the ``video_seeds`` when
    ``video_dir`` is given). The global RNGs are seeded per episode (:func:`seed_episode`)."""
    import torch

    import_pybullet_quietly()
    # one intra-op thread per worker: policies here are small, and an OpenMP pool that waits on
    # a busy second core makes each tiny op ~100x slower (measured: conv1d 0.17 ms vs 32 ms)
    torch.set_num_threads(1)
    if not seeds:
        return []
    agent, env, size = agent_and_env(
        agent_spec, task, appearance=appearance, force_sensor=force_sensor,
        image_size=image_size, joint_torque=joint_torque, cameras=bool(video_seeds),
        agent_overrides=agent_overrides, max_episode_steps=max_episode_steps,
    )  # fmt: skip
    try:
        return seeded_episodes(env, agent, seeds, size,
                               lambda seed: _video_recorder(task, seed, video_seeds, video_dir))  # fmt: skip
    finally:
        env.close()


def seeded_episodes(
    env: Any,
    agent: Any,
    seeds: Sequence[int],
    image_size: int,
    video_for: Callable[[int], Any | None] = lambda seed: None,
    subscribers: Sequence[Subscriber] = (),
) -> list[dict[str, Any]]:
    """One episode of ``agent`` (any object with ``reset`` / ``act``) in ``env`` per seed, each
    seeded by :func:`seed_episode`; one :func:`episode_record` per episode (plus ``"video"``
    where ``video_for(seed)`` gives a recorder). ``subscribers`` see every episode too."""
    log = EpisodeLog(image_size)
    for seed in seeds:
        video = video_for(int(seed))
        seed_episode(int(seed))
        subs = [s for s in (video, log) if s is not None] + list(subscribers)
        run_episode(env, agent, int(seed), subs)
        if video is not None:
            log.records[-1]["video"] = str(video.path)
    return log.records


def _video_recorder(
    task: str, seed: int, video_seeds: Sequence[int], video_dir: str | None
) -> Any | None:
    if video_dir is None or seed not in video_seeds:
        return None
    from fdvla_gym.video import VideoRecorder

    return VideoRecorder(Path(video_dir) / f"{Path(task).name}_seed{seed}.mp4")


def _check_counts(
    episodes: int,
    workers: int,
    image_size: int | None,
    videos: int,
    force_tracking_episodes: int,
    seed_start: int,
) -> None:
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if image_size is not None and image_size < 1:
        raise ValueError(f"image_size must be >= 1 (or omitted for the agent's), got {image_size}")
    if videos < 0 or force_tracking_episodes < 0:
        raise ValueError(
            f"videos and force-tracking episodes must be >= 0, got {videos}, {force_tracking_episodes}"
        )
    if seed_start < 0:
        raise ValueError(f"seed_start must be >= 0, got {seed_start}")


def _run_sharded(
    agent: str, task: str, seeds: list[int], workers: int, kwargs: dict[str, Any],
    ray: Any = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """Episodes in this process (``workers == 1``), in spawned worker processes, or (``ray``: a
    :class:`~fdvla_gym._ray.RayOptions`) in ``workers`` Ray tasks of one CPU each.

    A worker's exception (e.g. a force agent in the sensor-free profile) is re-raised here as
    itself, once; the other shards are cancelled.
    """
    shards = [seeds[i::workers] for i in range(workers) if seeds[i::workers]]
    if ray is not None:
        return _run_on_ray(agent, task, shards, kwargs, ray)
    if workers == 1:
        return run_episodes(agent, task, seeds, **kwargs)
    with ProcessPoolExecutor(max_workers=len(shards), mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_episodes, agent, task, shard, **kwargs) for shard in shards]
        try:
            records = [r for f in futures for r in f.result()]
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return sorted(records, key=lambda r: r["seed"])


def _run_on_ray(
    agent: str, task: str, shards: list[list[int]], kwargs: dict[str, Any], options: Any
) -> list[dict[str, Any]]:
    """The shards as Ray tasks (a shard is a list of seeds; the agent a path or name): the same
    records as local workers. A lost worker is retried (``options.max_retries``); a task's own
    exception is re-raised here as itself."""
    from fdvla_gym._ray import connect, task_error

    ray = connect(options)
    remote = ray.remote(run_episodes).options(num_cpus=1, max_retries=options.max_retries)
    refs = [remote.remote(str(agent), task, shard, **kwargs) for shard in shards]
    try:
        records = [r for part in ray.get(refs) for r in part]
    except Exception as err:
        for ref in refs:
            ray.cancel(ref, force=True)
        _, inner = task_error(err)
        raise inner from None
    return sorted(records, key=lambda r: r["seed"])


def evaluate(
    agent: str,
    task: str,
    episodes: int = 30,
    seed_start: int = EVAL_SEED_START,
    workers: int = 1,
    appearance: str = "default",
    force_sensor: str = "ur5e",
    image_size: int | None = None,
    videos: int = 0,
    joint_torque: str | None = None,
    out: str | Path | None = None,
    agent_overrides: dict | None = None,
    max_episode_steps: int | None = None,
    force_tracking_episodes: int = 0,
    backend: str = "local",
    ray: Any = None,
) -> dict[str, Any]:
    """Evaluate ``agent`` (checkpoint dir or name) on ``episodes`` fixed seeds of ``task``.

    Returns (and writes to ``out/eval.json`` when ``out`` is given) the success rate, its 95%
    Wilson interval and one record per episode. ``videos`` = how many of the first episodes
    to record as MP4 (both cameras and the F/T trace) under ``out/videos``.
    ``max_episode_steps`` shortens episodes (default: the registered limit).
    ``joint_torque``: the env's joint-torque profile (default: ``"none"`` for an agent trained
    on a state without torques, else ``"ur5e"``); another layout than the agent's is refused.
    ``force_tracking_episodes``: for force-distilling agents, that many extra rollouts measure
    how well the predicted force token tracks the real one (see :mod:`fdvla_gym.force_tracking`);
    the summary goes into the report and the plot to ``out/force_tracking.png``.
    ``backend="ray"``: the ``workers`` shards run as Ray tasks (``ray``: a
    :class:`~fdvla_gym._ray.RayOptions`, default a local cluster); the same seeds and records.
    """
    from fdvla_gym.envs.registration import env_id_for

    env_id_for(task)  # clear error for an unknown task before any work
    _check_counts(episodes, workers, image_size, videos, force_tracking_episodes, seed_start)
    ray = _ray_options(backend, ray)
    seeds = list(range(seed_start, seed_start + episodes))
    kwargs = dict(
        appearance=appearance,
        force_sensor=force_sensor,
        image_size=image_size,
        joint_torque=joint_torque,
        video_seeds=seeds[:videos],
        video_dir=str(Path(out) / "videos") if (out is not None and videos) else None,
        agent_overrides=agent_overrides,
        max_episode_steps=max_episode_steps,
    )
    started = time.perf_counter()
    records = _run_sharded(agent, task, seeds, workers, kwargs, ray)
    protocol = {"episodes": episodes, "seed_start": seed_start, "appearance": appearance,
                "force_sensor": force_sensor, "image_size": records[0]["image_size"],
                "max_episode_steps": max_episode_steps}  # fmt: skip
    report = _report(str(agent), task, records, protocol, workers)
    report["agent_overrides"] = dict(agent_overrides or {})  # e.g. acting settings
    report["wall_time_s"] = time.perf_counter() - started
    report["per_episode"] = records
    if force_tracking_episodes > 0:
        tracking = _force_tracking(agent, task, force_tracking_episodes, seed_start, image_size,
                                   max_episode_steps, out, agent_overrides)  # fmt: skip
        if tracking is not None:
            report["force_tracking"] = tracking
    if out is not None:
        atomic_write_json(Path(out) / "eval.json", report, indent=2)
    return report


def _ray_options(backend: str, ray: Any) -> Any:
    """The Ray options of ``backend`` (``None``: local); ``ValueError`` for other backends or
    Ray options without ``backend="ray"``."""
    from fdvla_gym._ray import BACKENDS, RayOptions

    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {list(BACKENDS)}")
    if backend == "local":
        if ray is not None and ray != RayOptions():
            raise ValueError("--address needs --backend ray")
        return None
    return ray or RayOptions()


def _report(
    agent: str, task: str, records: list[dict[str, Any]], protocol: dict[str, Any], workers: int
) -> dict[str, Any]:
    """The report's summary (in ``eval.json``'s key order, before its wall time and episodes)."""
    successes = sum(r["success"] for r in records)
    low, high = wilson_interval(successes, len(records))
    return {
        "agent": agent, "task": task, "appearance": protocol["appearance"],
        "force_sensor": protocol["force_sensor"], "episodes": len(records),
        "successes": successes, "success_rate": successes / len(records),
        "wilson_95": [low, high], "seed_start": protocol["seed_start"],
        "image_size": protocol["image_size"], "max_episode_steps": protocol["max_episode_steps"],
        "protocol": protocol, "workers": workers,
    }  # fmt: skip


def _force_tracking(
    agent: str, task: str, episodes: int, seed_start: int, image_size: int | None,
    max_episode_steps: int | None, out: str | Path | None, agent_overrides: dict | None = None,
) -> dict[str, Any] | None:  # fmt: skip
    """The force-token tracking summary (its plot to ``out``); ``None`` for an agent that does
    not distil force."""
    from fdvla_gym.force_tracking import (
        NotDistillingError,
        force_token_tracking,
        plot_force_tracking,
    )

    try:
        tracking = force_token_tracking(agent, task, episodes=episodes, seed_start=seed_start,
                                        image_size=image_size, agent_overrides=agent_overrides,
                                        max_episode_steps=max_episode_steps)  # fmt: skip
    except NotDistillingError:
        return None
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        plot_force_tracking(tracking, Path(out) / "force_tracking.png")
    return {k: v for k, v in tracking.items() if k != "trace"}
