"""The benchmark's units of work and running them, in this process or one process per job.

A job is a JSON-able dict: ``{"kind": "collect", "task"}`` (the task's demos),
``{"kind": "agent", "agent", "task", "seed"}`` (train one training seed of an agent on a task,
then evaluate it in every mode) or ``{"kind": "reference", "agent", "task"}`` (evaluate a
scripted expert or random). Every finished step is a file on disk (see
:mod:`fdvla_gym.benchmark`), so a job that is run again skips what is done, and a job that
fails or whose process dies loses only its own unfinished step.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fdvla_gym.benchmark.protocol import (
    GENERALISATION_MODES,
    PRESETS,
    acting_is_stale,
    protocol_of,
    read_json,
    recipe_of,
    write_json,
)

# force-token tracking rollouts per distilling cell: the held-out linear read-out needs several
# episodes of contact (with 1, fdvla's InsertPlug cell's R^2 was None; 10 gave 0.82)
TRACKING_EPISODES = 10


def job_key(job: dict[str, Any]) -> str:
    """A job's name, unique within a run (also its failure file's name)."""
    parts = [job["kind"], job.get("agent"), job["task"]]
    if job["kind"] == "agent":
        parts.append(f"s{job['seed']}")
    return "__".join(p for p in parts if p)


def train_cell_path(out: Path, agent: str, task: str, seed: int) -> Path:
    """Where the finished training of (agent, task, training seed) is recorded."""
    return out / "cells" / f"train__{agent}__{task}__s{seed}.json"


def eval_cell_path(out: Path, agent: str, task: str, mode: str, seed: int) -> Path:
    """Where the finished evaluation of (agent, task, mode, training seed) is recorded."""
    return out / "cells" / f"eval__{agent}__{task}__{mode}__s{seed}.json"


def _source_version(*modules: Any) -> str:
    """A hash of the modules' source files: a result of other code is stale."""
    digest = hashlib.sha256()
    for module in modules:
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()[:12]


def sensitivity_code_version() -> str:
    """A hash of the force-sensitivity probe's code: a probe of other code is stale."""
    import fdvla_gym.force_sensitivity as fs

    return _source_version(fs)


def tracking_code_version() -> str:
    """A hash of the force-token tracking code: a tracking result of other code is stale."""
    import fdvla_gym.force_tracking as ft

    return _source_version(ft)


def reference_code_version(task: str) -> str:
    """A hash of what a reference row's cell depends on besides the protocol: the task's module
    (its dynamics and experts), the task base class, the env and the scripted agents."""
    import sys

    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    import fdvla_gym.agents.scripted as scripted
    import fdvla_gym.envs.env as env
    import fdvla_gym.envs.tasks.base as base
    from fdvla_gym.envs.registration import env_id_for

    env_class = load_env_creator(gym.spec(env_id_for(task)).entry_point)
    return _source_version(sys.modules[env_class.__module__], base, env, scripted)


def reference_is_stale(cell: dict[str, Any]) -> bool:
    """True for a reference cell computed by other task, env or expert code (or by a version
    that did not record it)."""
    return not cell.get("trained", True) and (
        cell.get("reference_code_version") != reference_code_version(cell["task"])
    )


def tracking_is_stale(cell: dict[str, Any]) -> bool:
    """True for a cell whose force-token tracking was computed by other tracking code."""
    tracking = cell.get("force_tracking")
    return bool(tracking) and tracking.get("code_version") != tracking_code_version()


def sensitivity_is_due(cell: dict[str, Any]) -> bool:
    """True for a default-mode cell of a trained agent that reads or distils the force (the
    probe's agents) whose force-sensitivity probe is missing or of other probe code."""
    from fdvla_gym.force_sensitivity import probed_agents

    if not cell.get("trained") or cell.get("mode") != "default":
        return False
    if cell["agent"] not in probed_agents():
        return False
    probe = cell.get("force_sensitivity")
    return not probe or probe.get("code_version") != sensitivity_code_version()


def no_activity() -> dict[str, list[str]]:
    """What a job did, by activity, before it did anything."""
    return {"collected": [], "trained": [], "evaluated": [], "evaluated_again": [],
            "retracked": [], "probed": [], "skipped": []}  # fmt: skip


def run_job(job: dict[str, Any], ctx: dict[str, Any]) -> dict[str, list[str]]:
    """Do one job (skipping its finished steps); returns what it did, by activity.

    ``ctx``: ``{"preset", "out", "workers", "progress"}`` (``workers``: evaluation worker
    processes). A trained agent's job may name its ``"phase"``: ``"train"`` (the training cell
    only) or ``"evaluate"`` (its evaluations, from the finished training cell; the Ray backend's
    split); without one it does both. Raises whatever the step raises; the cells finished before
    stay on disk.
    """
    activity = no_activity()
    if job["kind"] == "collect":
        if _collect(job["task"], ctx):
            activity["collected"].append(job["task"])
        return activity
    if job["kind"] == "reference":
        train = {"checkpoint": job["agent"], "train_wall_time_s": 0.0, "seed": 0,
                 "parameters": {"total": 0, "trainable": 0}}  # fmt: skip
        modes = ["default"]
    else:
        phase = job.get("phase", "all")
        train = _train(job, ctx, activity if phase != "evaluate" else no_activity())
        if phase == "train":
            return activity
        cfg = PRESETS[ctx["preset"]]
        extra = list(GENERALISATION_MODES) if job["agent"] in cfg.generalisation_agents else []
        modes = ["default", *extra]
    for mode in modes:
        _evaluate(job, mode, train, ctx, activity)
    return activity


def _collect(task: str, ctx: dict[str, Any]) -> bool:
    from fdvla_gym.data import collect

    cfg = PRESETS[ctx["preset"]]
    report = collect(task, cfg.demos, Path(ctx["out"]) / "data" / task, seed_start=0,
                     image_size=cfg.image_size, obs_mode="pointcloud", noise=cfg.demo_noise,
                     teacher=cfg.demo_teacher, progress=ctx["progress"])  # fmt: skip
    return bool(report["episodes_saved"])


def _train(job: dict[str, Any], ctx: dict[str, Any], activity: dict) -> dict[str, Any]:
    """The job's finished training cell, training first if there is none."""
    from fdvla_gym import agents
    from fdvla_gym.train import latest_checkpoint, train_agent

    out, agent, task, seed = Path(ctx["out"]), job["agent"], job["task"], job["seed"]
    path = train_cell_path(out, agent, task, seed)
    trained = read_json(path)
    if trained is not None:
        activity["skipped"].append(f"train {agent}/{task}/s{seed}")
        return trained
    cfg = PRESETS[ctx["preset"]]
    t0 = time.perf_counter()
    run_dir = out / "checkpoints" / agent / task / f"seed{seed}"
    resume = latest_checkpoint(run_dir) is not None
    result = train_agent(agent, out / "data" / task, preset=cfg.train_preset,
                         steps=cfg.train_steps, out_dir=run_dir, resume=resume,
                         overwrite=not resume,  # a run stopped before its first checkpoint restarts
                         seed=seed, progress=ctx["progress"],
                         compile=cfg.compile_training and agents.info(agent).compiles)  # fmt: skip
    # a resumed run counts the training time of the runs before it
    wall_s = time.perf_counter() - t0 + result.get("resumed_elapsed_s", 0.0)
    trained = {"agent": agent, "task": task, "seed": seed, "checkpoint": str(result["checkpoint"]),
               "train_wall_time_s": wall_s, "parameters": _parameters(result["checkpoint"]),
               "summary": {k: v for k, v in result.items() if k != "agent"},
               "preset": ctx["preset"], "benchmark_protocol": protocol_of(ctx["preset"]),
               "train_recipe": recipe_of(agent, ctx["preset"])}  # fmt: skip
    write_json(path, trained)
    activity["trained"].append(f"{agent}/{task}/s{seed}")
    return trained


def _parameters(checkpoint: str | Path) -> dict[str, int]:
    from fdvla_gym import agents

    agent = agents.load(Path(checkpoint))
    try:
        from fdvla_gym.agents.base import parameter_count
    except ImportError:  # an fdvla-gym without it: the trainable parameters
        params = agent.trainable_parameters()
        return {"total": sum(p.numel() for p in params)}
    return parameter_count(agent)


def _evaluate(
    job: dict[str, Any], mode: str, train: dict[str, Any], ctx: dict[str, Any], activity: dict
) -> None:
    """Evaluate one (agent, task, mode, seed) cell, or refresh its stale force tracking."""
    from fdvla_gym import agents
    from fdvla_gym.evaluate import evaluate

    cfg, out = PRESETS[ctx["preset"]], Path(ctx["out"])
    agent, task, seed = job["agent"], job["task"], train["seed"]
    path = eval_cell_path(out, agent, task, mode, seed)
    name = f"{agent}/{task}/{mode}/s{seed}"
    cell = read_json(path)
    if cell is not None and (reference_is_stale(cell) or acting_is_stale(cell, ctx["preset"])):
        cell = None  # the experts, the task or the acting settings changed: evaluate it again
        activity["evaluated_again"].append(name)
    if cell is not None:
        if tracking_is_stale(cell):
            acting = recipe_of(agent, ctx["preset"]).get("acting", {})
            cell["force_tracking"] = _tracking(train["checkpoint"], task, cfg, acting)
            write_json(path, cell)
            activity["retracked"].append(name)
        elif not sensitivity_is_due(cell):
            activity["skipped"].append(f"eval {name}")
        _probe_if_due(path, cell, train["checkpoint"], ctx, activity)
        return
    info = agents.info(agent)
    tracked = mode == "default" and info.distills_force
    acting = recipe_of(agent, ctx["preset"]).get("acting", {}) if job["kind"] == "agent" else {}
    result = evaluate(train["checkpoint"], task, episodes=cfg.episodes, agent_overrides=acting,
                      seed_start=cfg.eval_seed_start, workers=ctx["workers"], appearance=mode,
                      force_sensor="none" if info.sensor_free else "ur5e",
                      image_size=cfg.image_size, max_episode_steps=cfg.max_episode_steps,
                      force_tracking_episodes=_tracking_episodes(cfg) if tracked else 0)  # fmt: skip
    if result.get("force_tracking"):
        result["force_tracking"]["code_version"] = tracking_code_version()
    if job["kind"] == "reference":
        result["reference_code_version"] = reference_code_version(task)
    elif train.get("train_recipe") is not None:
        result["train_recipe"], result["acting"] = train["train_recipe"], acting
    result.update(agent=agent, mode=mode, seed=seed, trained=job["kind"] == "agent",
                  train_wall_time_s=train["train_wall_time_s"], parameters=train.get("parameters"),
                  preset=ctx["preset"], benchmark_protocol=protocol_of(ctx["preset"]))  # fmt: skip
    write_json(path, result)
    activity["evaluated"].append(name)
    _probe_if_due(path, result, train["checkpoint"], ctx, activity)


def _probe_if_due(
    path: Path, cell: dict[str, Any], checkpoint: str, ctx: dict[str, Any], activity: dict
) -> None:
    """Add the force-sensitivity probe to a written cell that is due one
    (:func:`sensitivity_is_due`), on the run's demos of the cell's task, the agent acting with
    its recipe's acting settings. The evaluation is on disk first: a failing probe loses
    nothing but itself."""
    if not sensitivity_is_due(cell):
        return
    from fdvla_gym.force_sensitivity import demo_episodes, force_sensitivity

    episodes = demo_episodes(Path(ctx["out"]) / "data" / cell["task"])
    acting = recipe_of(cell["agent"], ctx["preset"]).get("acting", {})
    probe = force_sensitivity(checkpoint, episodes, agent_overrides=acting)
    cell["force_sensitivity"] = {**probe, "code_version": sensitivity_code_version()}
    write_json(path, cell)
    activity["probed"].append(f"{cell['agent']}/{cell['task']}/{cell['mode']}/s{cell['seed']}")


def _tracking_episodes(cfg: Any) -> int:
    """The preset's tracking rollouts: :data:`TRACKING_EPISODES`, at most its evaluation's."""
    return min(TRACKING_EPISODES, cfg.episodes)


def _tracking(checkpoint: str, task: str, cfg: Any, acting: dict[str, Any]) -> dict[str, Any]:
    from fdvla_gym.force_tracking import force_token_tracking

    tracking = force_token_tracking(checkpoint, task, episodes=_tracking_episodes(cfg),
                                    seed_start=cfg.eval_seed_start, image_size=cfg.image_size,
                                    max_episode_steps=cfg.max_episode_steps,
                                    agent_overrides=acting)  # fmt: skip
    summary = {k: v for k, v in tracking.items() if k != "trace"}
    return {**summary, "code_version": tracking_code_version()}


# ----------------------------------------------------------------------------- running jobs

JobFn = Callable[[dict[str, Any], dict[str, Any]], Any]


def _error_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}".splitlines()[0]


def _child(fn: JobFn, job: dict[str, Any], ctx: dict[str, Any], conn: Any) -> None:
    """A job's process: one torch thread, the outcome sent back as one JSON string."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    try:
        outcome = {"ok": True, "result": fn(job, ctx)}
    except BaseException as err:  # noqa: BLE001 - every failure is reported as its cell's
        outcome = {"ok": False, "error": _error_line(err), "traceback": traceback.format_exc()}
    conn.send(json.dumps(outcome, default=str))
    conn.close()


def run_jobs(
    fn: JobFn, jobs: list[dict[str, Any]], ctx: dict[str, Any], n_jobs: int = 1,
    on_done: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """Run ``fn(job, ctx)`` for every job; one outcome per job, in the jobs' order.

    An outcome is ``{"ok": True, "result": ...}`` or ``{"ok": False, "error": "<one line>"}``,
    with ``"wall_s"``:
    an exception (or, with ``n_jobs > 1``, a process that dies, e.g. killed or out of memory)
    fails only its own job. ``n_jobs == 1`` runs in this process; more run each job in its own
    spawned process (at most ``n_jobs`` at once, one torch thread each). ``on_done(job,
    outcome)`` is called as each job ends. ``KeyboardInterrupt`` stops every process.
    """
    if n_jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {n_jobs}")
    if n_jobs == 1:
        outcomes = []
        for job in jobs:
            t0 = time.perf_counter()
            try:
                outcome = {"ok": True, "result": fn(job, ctx)}
            except Exception as err:  # noqa: BLE001 - reported per job; Ctrl-C still stops
                outcome = {"ok": False, "error": _error_line(err),
                           "traceback": traceback.format_exc()}  # fmt: skip
            outcome["wall_s"] = time.perf_counter() - t0
            outcomes.append(outcome)
            if on_done:
                on_done(job, outcome)
        return outcomes
    return _run_in_processes(fn, jobs, ctx, n_jobs, on_done)


def _run_in_processes(
    fn: JobFn, jobs: list[dict[str, Any]], ctx: dict[str, Any], n_jobs: int,
    on_done: Callable[[dict[str, Any], dict[str, Any]], None] | None,
) -> list[dict[str, Any]]:  # fmt: skip
    from multiprocessing import get_context
    from multiprocessing.connection import wait

    mp = get_context("spawn")
    outcomes: list[dict[str, Any] | None] = [None] * len(jobs)
    pending, running = list(range(len(jobs))), {}
    try:
        while pending or running:
            while pending and len(running) < n_jobs:
                i = pending.pop(0)
                reader, writer = mp.Pipe(duplex=False)
                proc = mp.Process(target=_child, args=(fn, jobs[i], ctx, writer), daemon=False)
                proc.start()
                writer.close()  # the child holds the only writer: EOF when it dies
                running[reader] = (i, proc, time.perf_counter())
            for reader in wait(list(running)):
                i, proc, t0 = running.pop(reader)
                outcomes[i] = {**_receive(reader, proc), "wall_s": time.perf_counter() - t0}
                if on_done:
                    on_done(jobs[i], outcomes[i])
    except BaseException:
        for _, proc, _ in running.values():
            proc.terminate()
        for _, proc, _ in running.values():
            proc.join()
        raise
    return [o for o in outcomes if o is not None]


def _receive(reader: Any, proc: Any) -> dict[str, Any]:
    try:
        outcome = json.loads(reader.recv())
    except (EOFError, OSError, json.JSONDecodeError):
        outcome = None
    reader.close()
    proc.join()
    if outcome is None:
        return {"ok": False, "error": f"the job's process died (exit code {proc.exitcode})"}
    return outcome
