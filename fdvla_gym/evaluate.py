"""Evaluation: success rate with a 95% Wilson interval on fixed evaluation seeds.

``fdvla-gym eval --agent <checkpoint dir or agent name> --task PressButton --episodes 30``

Evaluation seeds start at :data:`EVAL_SEED_START`; demonstrations use seeds from 0, so the
two never overlap. Episodes can run in parallel worker processes (``workers``); each worker
builds its own env and agent, so results do not depend on the number of workers.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.agents.base import check_state_layout

EVAL_SEED_START = 100_000
DEMO_SEED_LIMIT = EVAL_SEED_START  # collection refuses seeds at or above this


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


def obs_mode_for(agent: Any) -> str:
    """The cheapest observation mode that has every key the agent requires."""
    requires = getattr(agent, "requires", frozenset())
    if "point_cloud" in requires:
        return "pointcloud"
    if "images" in requires:
        return "rgb"
    return "state"


def build_agent(agent_spec: str, env: Any, **overrides: Any) -> Any:
    """An agent from a checkpoint directory or a registered name (the scripted experts,
    :data:`~fdvla_gym.agents.scripted.PRIVILEGED_AGENTS`, get the env)."""
    from fdvla_gym import agents
    from fdvla_gym.agents.scripted import PRIVILEGED_AGENTS

    path = Path(agent_spec)
    if path.exists():
        return agents.load(path)
    if agent_spec in PRIVILEGED_AGENTS:
        return agents.make(agent_spec, env=env, **overrides)
    if agent_spec not in agents.available():
        raise ValueError(
            f"--agent {agent_spec!r} is neither a checkpoint directory nor a registered agent; "
            f"agents: {', '.join(agents.available())}"
        )
    return agents.make(agent_spec, **overrides)


def import_pybullet_quietly() -> None:
    """Import pybullet with its build-time banner (printed to stderr) silenced."""
    import sys

    if "pybullet" in sys.modules:
        return
    sys.stderr.flush()
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        import pybullet  # noqa: F401
    except ImportError:  # pragma: no cover - the env layer reports it when it is needed
        pass
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _seed_episode(seed: int) -> None:
    """Seed the global RNGs per episode: results depend on the seed, not on the worker split."""
    import random

    import torch

    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _agent_image_size(agent: Any, default: int) -> int:
    config = getattr(agent, "config", None)
    for name in ("env_image_size", "image_size"):
        size = getattr(config, name, None)
        if isinstance(size, int) and size >= 16:
            return size
    return default


def joint_torque_for(agent: Any) -> str:
    """The joint-torque profile an agent's trained state layout implies (``"ur5e"`` default)."""
    names = getattr(getattr(agent, "config", None), "state_names", None)
    if names is not None and not any(str(n).endswith(".torque") for n in names):
        return "none"
    return "ur5e"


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
    """Run one episode per seed in this process; returns one record per episode."""
    import gymnasium as gym
    import torch

    import fdvla_gym  # noqa: F401  (registers the envs in spawned workers)
    from fdvla_gym.agents.scripted import PRIVILEGED_AGENTS
    from fdvla_gym.envs.registration import env_id_for

    import_pybullet_quietly()

    # one intra-op thread per worker: policies here are small, and an OpenMP pool that waits on
    # a busy second core makes each tiny op ~100x slower (measured: conv1d 0.17 ms vs 32 ms)
    torch.set_num_threads(1)
    env_id = env_id_for(task)
    # a probe env lets privileged agents bind to the env they act in
    env = None
    agent = None
    records = []
    for seed in seeds:
        if env is None:
            probe = (
                build_agent(agent_spec, None, **(agent_overrides or {}))
                if agent_spec not in PRIVILEGED_AGENTS
                else None
            )
            mode = obs_mode_for(probe) if probe is not None else "state"
            if image_size is not None:
                size = image_size
            else:
                size = _agent_image_size(probe, 128) if probe is not None else 128
            if video_seeds and mode == "state":
                mode = "rgb"  # videos need the cameras
            limit = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}
            env = gym.make(
                env_id,
                obs_mode=mode,
                image_size=size,
                appearance=appearance,
                force_sensor=force_sensor,
                joint_torque=joint_torque or joint_torque_for(probe),
                **limit,
            )
            agent = (
                probe
                if probe is not None
                else build_agent(agent_spec, env, **(agent_overrides or {}))
            )
            trained = getattr(getattr(agent, "config", None), "state_names", None)
            if trained is not None:
                check_state_layout(agent_spec, trained, env.unwrapped.state_names)
        started = time.perf_counter()
        _seed_episode(int(seed))
        obs, info = env.reset(seed=int(seed))
        agent.reset(seed=int(seed))
        frames = [] if seed in video_seeds else None
        steps, total_reward = 0, 0.0
        force_trace = []
        while True:
            action = agent.act(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            steps += 1
            total_reward += float(reward)
            if frames is not None:
                frames.append((obs["images"]["main"], obs["images"]["wrist"]))
                force_trace.append(np.asarray(info["force_true"][-1], dtype=float))
            if terminated or truncated:
                break
        record = {
            "seed": int(seed),
            "success": bool(info["is_success"]),
            "steps": steps,
            "return": total_reward,
            "wall_time_s": time.perf_counter() - started,
            "image_size": int(size),
            "metrics": {
                k: _jsonable(v) for k, v in info.items() if k not in ("force_true", "is_success")
            },
        }
        if frames is not None and video_dir is not None:
            from fdvla_gym.video import write_episode_video

            path = Path(video_dir) / f"{Path(task).name}_seed{seed}.mp4"
            write_episode_video(path, frames, np.asarray(force_trace))
            record["video"] = str(path)
        records.append(record)
    if env is not None:
        env.close()
    return records


def _jsonable(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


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
    agent: str, task: str, seeds: list[int], workers: int, kwargs: dict[str, Any]
) -> list[dict[str, Any]]:
    """Episodes in this process (``workers == 1``) or in spawned worker processes.

    A worker's exception (e.g. a force agent in the sensor-free profile) is re-raised here as
    itself, once; the other shards are cancelled.
    """
    if workers == 1:
        return run_episodes(agent, task, seeds, **kwargs)
    shards = [seeds[i::workers] for i in range(workers) if seeds[i::workers]]
    with ProcessPoolExecutor(max_workers=len(shards), mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_episodes, agent, task, shard, **kwargs) for shard in shards]
        try:
            records = [r for f in futures for r in f.result()]
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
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
    """
    from fdvla_gym.envs.registration import env_id_for

    env_id_for(task)  # clear error for an unknown task before any work
    _check_counts(episodes, workers, image_size, videos, force_tracking_episodes, seed_start)
    seeds = list(range(seed_start, seed_start + episodes))
    video_seeds = seeds[:videos]
    video_dir = str(Path(out) / "videos") if (out is not None and videos) else None
    kwargs = dict(
        appearance=appearance,
        force_sensor=force_sensor,
        image_size=image_size,
        joint_torque=joint_torque,
        video_seeds=video_seeds,
        video_dir=video_dir,
        agent_overrides=agent_overrides,
        max_episode_steps=max_episode_steps,
    )
    started = time.perf_counter()
    records = _run_sharded(agent, task, seeds, workers, kwargs)
    successes = sum(r["success"] for r in records)
    low, high = wilson_interval(successes, len(records))
    report = {
        "agent": str(agent),
        "task": task,
        "appearance": appearance,
        "force_sensor": force_sensor,
        "episodes": len(records),
        "successes": successes,
        "success_rate": successes / len(records),
        "wilson_95": [low, high],
        "seed_start": seed_start,
        "image_size": records[0]["image_size"],
        "max_episode_steps": max_episode_steps,
        "protocol": {
            "episodes": episodes,
            "seed_start": seed_start,
            "appearance": appearance,
            "force_sensor": force_sensor,
            "image_size": records[0]["image_size"],
            "max_episode_steps": max_episode_steps,
        },  # fmt: skip
        "workers": workers,
        "wall_time_s": time.perf_counter() - started,
        "per_episode": records,
    }
    if force_tracking_episodes > 0:
        from fdvla_gym.force_tracking import force_token_tracking, plot_force_tracking

        try:
            tracking = force_token_tracking(
                agent,
                task,
                episodes=force_tracking_episodes,
                seed_start=seed_start,
                image_size=image_size,
                max_episode_steps=max_episode_steps,
            )
        except ValueError:
            tracking = None  # not a force-distilling agent
        if tracking is not None:
            if out is not None:
                Path(out).mkdir(parents=True, exist_ok=True)
                plot_force_tracking(tracking, Path(out) / "force_tracking.png")
            report["force_tracking"] = {k: v for k, v in tracking.items() if k != "trace"}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tmp = out / "eval.json.tmp"
        tmp.write_text(json.dumps(report, indent=2))
        tmp.replace(out / "eval.json")
    return report
