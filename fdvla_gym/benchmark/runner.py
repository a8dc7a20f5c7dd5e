"""``run_benchmark``: plan the jobs a preset needs, run them (``jobs`` processes), report."""

from __future__ import annotations

import os
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

from fdvla_gym._fs import atomic_write_text
from fdvla_gym._ray import BACKENDS, RayOptions
from fdvla_gym.benchmark import render, report
from fdvla_gym.benchmark.jobs import job_key, no_activity, reference_is_stale, run_job, run_jobs
from fdvla_gym.benchmark.protocol import (
    ABLATION,
    MAIN_AGENTS,
    PRESETS,
    REFERENCE_AGENTS,
    BenchmarkError,
    BenchmarkPreset,
    load_cells,
    protocol_of,
    read_json,
    write_json,
)
from fdvla_gym.spec import TASK_NAMES

DEFAULT_PRESET = "cpu"
# what ``fdvla-gym benchmark`` with no --preset and no --agents runs
DEFAULT_AGENTS: tuple[str, ...] = ("reference",)
AGENT_GROUPS: dict[str, tuple[str, ...]] = {
    "reference": tuple(a for _, a in REFERENCE_AGENTS),
    "learned": (*MAIN_AGENTS, *(a for _, a in ABLATION if a not in MAIN_AGENTS)),
}
AGENT_GROUPS["all"] = (*AGENT_GROUPS["reference"], *AGENT_GROUPS["learned"])

# measured on this 2-core machine in the benchmark's own cells (cpu preset, one core per job,
# the other core running a job too; medians of the trainings run without a third process):
# minutes per training, seconds per evaluation episode. Training: smolvla / smolvla_force
# 7.4-7.6 min, fdvla 9.8-12.0, fdvla_force_token 8.0-12.8 with a 6-wide FDM (the cpu preset's
# FDM is now 64 wide: 1.57x the 6-wide one's minutes in the lever runs, 25.2 vs 16.1 min for
# 12000 eager steps on PressButton, so fdvla 17, fdvla_force_token 16), pi0 (1.2 M parameters) 19.2-20.0,
# pi0_force 20.2-25.9, DP3 44.5-52.2. A VLA episode replanning every step with 5 flow steps
# (the lever runs, docs/results/levers: 100 episodes on one core, the other busy): InsertPlug
# 2.3 s, PressButton 2.1 s, CleanWhiteboard 6.1 s (its 300-step episodes are mostly simulation),
# mean 3.5 s (replanning every 5 steps: 0.7-3.5 s in the earlier benchmark's cells, median ~1.5);
# 2.6-8.2 s for DP3, the experts and random 0.03-0.4 s; each evaluation cell also starts its
# worker processes and envs (~10 s).
# compiled / eager training samples/s per core at the cpu preset (benchmarks/train_compile.py,
# docs/results/throughput/train_compile_agents.json: medians of 2 rounds of 200 steps, the
# machine busy with two other trainings); DP3's compiled step was slower (0.92x), so it stays eager
COMPILE_SPEEDUP = {"smolvla": 1.42, "smolvla_force": 1.12, "fdvla": 1.23,
                   "fdvla_force_token": 1.13, "pi0": 1.09, "pi0_force": 1.09}  # fmt: skip
CPU_COST = {"train_min": {"dp3": 48.0, "pi0": 20.0, "pi0_force": 22.0, "smolvla": 8.0,
                          "smolvla_force": 8.0, "fdvla": 17.0, "fdvla_force_token": 16.0},
            "train_min_vla": 10.0,
            "episode_s": {"dp3": 4.7, "scripted": 0.15, "scripted_proprioceptive": 0.2,
                          "scripted_blind": 0.2, "random": 0.2},
            "episode_s_vla": 3.5, "cell_s": 10.0, "collect_min": 2.0,
            "measured_at_steps": 6000,
            "compile_speedup": COMPILE_SPEEDUP,  # the trainings above were eager
            # compiled trainings of the cpu preset's recipe measured in a benchmark run's own
            # cells (outputs/bench_cpu, 12000 steps, --jobs 2; benchmarks/benchmark_costs.py):
            # smolvla_force PressButton 11.0 min with nothing else running, fdvla InsertPlug
            # and CleanWhiteboard 13.3 min each; the cells trained beside lever runs (3-5
            # processes on 2 cores) took up to 2.5x as long
            "compiled_train_min": {"smolvla_force": 11.0, "fdvla": 13.3},
            "compiled_at_steps": 12000,
            # compiled samples/s per core of the cpu preset's recipe (its sizes, chunks of 2,
            # fdvla's 64-wide FDM), every VLA agent in one run (benchmarks/train_compile.py
            # --mode preset=compile=true, docs/results/throughput/train_preset_agents.json,
            # medians of 2 rounds of 200 steps, the machine busy with 3 other processes);
            # the agents without a measured training above are scaled from it by the two that
            # have one (their minutes x samples/s agree within 2 %)
            "preset_samples_per_s": {"smolvla": 208.9, "smolvla_force": 199.3, "fdvla": 161.2,
                                     "fdvla_force_token": 245.2, "pi0": 83.6, "pi0_force": 71.6}}  # fmt: skip


def _compiled_minutes(agent: str, steps: int) -> float | None:
    """A compiled cpu-preset training's expected minutes for ``steps``: measured in a run's
    cells where one was, else in proportion to its preset samples/s against those measured
    trainings (the median of their minutes x samples/s); ``None`` for an agent measured in
    neither way."""
    measured, rate = CPU_COST["compiled_train_min"], CPU_COST["preset_samples_per_s"]
    scale = steps / CPU_COST["compiled_at_steps"]
    if agent in measured:
        return measured[agent] * scale
    if agent not in rate:
        return None
    anchors = [minutes * rate[a] for a, minutes in measured.items() if a in rate]
    return statistics.median(anchors) / rate[agent] * scale


def _train_minutes(agent: str, cfg: BenchmarkPreset) -> float:
    """A training's expected minutes: a compiled one as :func:`_compiled_minutes` has it; else
    the measured eager cost in proportion to the preset's steps (over the measured speed-up
    of a compiled training where the preset compiles an agent measured only eager)."""
    from fdvla_gym import agents
    from fdvla_gym.train.presets import train_preset

    steps = cfg.train_steps or train_preset(cfg.train_preset).steps
    compiled = cfg.compile_training and agents.info(agent).compiles
    if compiled and (minutes := _compiled_minutes(agent, steps)) is not None:
        return minutes
    per_run = CPU_COST["train_min"].get(agent, CPU_COST["train_min_vla"])
    minutes = per_run * steps / CPU_COST["measured_at_steps"]
    if compiled:
        minutes /= CPU_COST["compile_speedup"].get(agent, 1.0)
    return minutes


def resolve_agents(agents: list[str] | None) -> list[str]:
    """Agent names in the benchmark's order; group names (``reference``, ``learned``,
    ``all``) expand. ``None``: every agent. ``ValueError`` for a name not in the comparison."""
    names = list(AGENT_GROUPS["all"])
    if not agents:
        return names
    wanted = {n for a in agents for n in AGENT_GROUPS.get(a, (a,))}
    unknown = sorted(wanted - set(names))
    if unknown:
        raise ValueError(
            f"benchmark agents {unknown} are not part of the comparison; choose from "
            f"{names} or a group ({', '.join(AGENT_GROUPS)})"
        )
    return [n for n in names if n in wanted]


def plan_jobs(cfg: BenchmarkPreset, tasks: list[str], agents: list[str]) -> list[dict[str, Any]]:
    """The jobs of a run: reference rows first (they are quick), then the trainings, every row's
    first seed before any row's second and, within a seed, the cheapest trainings first, so an
    interrupted run has filled as much of every table as its time allowed."""
    reference = [a for a in agents if a in AGENT_GROUPS["reference"]]
    learned = [a for a in agents if a not in AGENT_GROUPS["reference"]]
    jobs = [{"kind": "reference", "agent": a, "task": t} for t in tasks for a in reference]
    trainings = [{"kind": "agent", "agent": a, "task": t, "seed": s}
                 for t in tasks for a in learned for s in cfg.seeds_for(a)]  # fmt: skip

    def order(job: dict[str, Any]) -> tuple:
        agent = job["agent"]
        return (cfg.seeds_for(agent).index(job["seed"]), _train_minutes(agent, cfg),
                tasks.index(job["task"]), learned.index(agent))  # fmt: skip

    return jobs + sorted(trainings, key=order)


def expected_minutes(
    cfg: BenchmarkPreset, tasks: list[str], agents: list[str], jobs: int = 1,
    train_min: dict[str, float] | None = None, episode_s: dict[str, float] | None = None,
) -> float:  # fmt: skip
    """Wall minutes a run of ``agents`` would take on this 2-core machine with ``jobs`` (cpu-preset
    costs, :data:`CPU_COST`): training and collection on one core per job; evaluation on one
    core per job, or on the preset's ``workers`` processes when ``jobs`` is 1. ``train_min``
    (minutes per training) and ``episode_s`` (core seconds per evaluation episode), per agent,
    replace the cost model's where given (``benchmarks/benchmark_costs.py``: a run's own)."""
    train = evaluation = 0.0
    train_min, episode_s = train_min or {}, episode_s or {}
    for job in plan_jobs(cfg, tasks, agents):
        agent = job["agent"]
        per_episode = episode_s.get(
            agent, CPU_COST["episode_s"].get(agent, CPU_COST["episode_s_vla"])
        )
        modes = 1 + 2 * (agent in cfg.generalisation_agents and job["kind"] == "agent")
        evaluation += modes * (cfg.episodes * per_episode + CPU_COST["cell_s"]) / 60
        if job["kind"] == "agent":
            train += train_min.get(agent, _train_minutes(agent, cfg))
    if any(a not in AGENT_GROUPS["reference"] for a in agents):
        train += len(tasks) * CPU_COST["collect_min"]
    return train / jobs + evaluation / (jobs if jobs > 1 else min(cfg.workers, 2))


def _duration(minutes: float) -> str:
    return f"~{minutes:.0f} min" if minutes < 90 else f"~{minutes / 60:.0f} h"


def banner(preset: str, agents: list[str], tasks: list[str], jobs: int) -> str:
    """The run's first line: what this preset and agent selection is, and which command gives
    the full comparison with its expected duration on this machine."""
    cfg = PRESETS[preset]
    full_agents = list(AGENT_GROUPS["all"])
    full = _duration(expected_minutes(PRESETS["cpu"], list(TASK_NAMES), full_agents, 2))
    full_cmd = f"the full comparison is 'fdvla-gym benchmark --preset cpu --jobs 2' ({full} on this 2-core machine, resumable)"
    if preset == "smoke":
        what = (f"preset smoke: a pipeline check ({cfg.episodes} short episodes per cell, "
                "10 training steps): its rates say nothing about the methods")  # fmt: skip
    elif set(agents) <= set(AGENT_GROUPS["reference"]):
        minutes = expected_minutes(cfg, tasks, agents, jobs)
        what = (f"preset {preset}, reference rows only (scripted force, proprioceptive and "
                f"vision-only experts, random) on the {cfg.episodes} shared evaluation seeds per "
                f"task, {_duration(max(minutes, 1))} with --jobs {jobs}")  # fmt: skip
    elif preset == "cpu":
        minutes = expected_minutes(cfg, tasks, agents, jobs)
        n_ref = sum(a in AGENT_GROUPS["reference"] for a in agents)
        what = (f"preset cpu: {len(agents) - n_ref} learned agent(s) and {n_ref} reference row(s) "
                f"on {len(tasks)} task(s), {_duration(minutes)} with --jobs {jobs}")  # fmt: skip
        return f"{what} on this 2-core machine (finished cells are kept; re-run to resume)"
    else:
        return (f"preset {preset}: the paper's protocol at paper scale ({len(cfg.train_seeds)} "
                f"training seeds, {cfg.headline} + {cfg.episodes} episodes per cell; GPU); "
                "finished cells are kept, re-run to resume")  # fmt: skip
    return f"{what}; {full_cmd}"


def run_benchmark(
    preset: str | None = None,
    out: str | Path = "results",
    tasks: list[str] | None = None,
    agents: list[str] | None = None,
    progress: bool = True,
    report_only: bool = False,
    jobs: int = 1,
    backend: str = "local",
    ray: RayOptions | None = None,
) -> dict[str, Any]:
    """Run (or resume) the benchmark; returns the summary that ``benchmark.json`` holds.

    ``preset=None`` is :data:`DEFAULT_PRESET` and, unless ``agents`` are given, only the
    reference rows (:data:`DEFAULT_AGENTS`): real numbers in minutes, and the first cells of a
    full ``preset="cpu"`` run in the same ``out``. ``agents``: names or groups (``reference``,
    ``learned``, ``all``; ``None``: all). ``jobs``: cells run in that many processes (one torch
    thread each); a failing cell is reported in ``summary["failures"]`` (and the tables) and
    does not stop the others. ``backend="ray"`` runs every cell as a Ray task instead
    (:mod:`fdvla_gym.benchmark.ray_jobs`; ``ray``: the cluster, shared storage, GPUs per
    training, retries); the tasks write demos, checkpoints and cells under ``ray.storage``
    (default ``out``), and this process copies the cells into ``out`` as each job ends and writes
    the failures, tables, JSON and chart there, so ``out`` has the same layout as a local run.
    ``report_only`` writes the tables, JSON and chart from the cells finished so far and runs
    nothing. :class:`BenchmarkError` for an ``out`` holding cells of
    another preset or protocol, or (``report_only``) no finished cells.
    """
    if preset is None:
        preset, agents = DEFAULT_PRESET, agents or list(DEFAULT_AGENTS)
    if preset not in PRESETS:
        raise ValueError(f"unknown benchmark preset {preset!r}; choose one of {sorted(PRESETS)}")
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    _check_backend(backend, jobs, ray)
    from fdvla_gym.envs.registration import task_name_for

    cfg, out = PRESETS[preset], Path(out)
    task_names = [task_name_for(t) for t in (tasks or TASK_NAMES)]
    agent_names = resolve_agents(agents)
    protocol = protocol_of(preset)
    storage = Path(ray.storage) if backend == "ray" and ray and ray.storage else out
    for root in {out, storage}:  # refuse foreign cells before any work
        load_cells(root / "cells", protocol, "train")
    finished = load_cells(out / "cells", protocol, "eval")
    if not report_only:
        _check_compiler(preset, agent_names)
    if not finished and report_only:
        raise BenchmarkError(
            f"{out / 'cells'} holds no finished evaluation cells, nothing to report; run "
            f"'fdvla-gym benchmark --preset {preset} --out {out}' first"
        )
    if progress:
        line = (f"preset {preset}, report only: the tables from the {len(finished)} finished "
                f"evaluation cell(s) in {out / 'cells'}; nothing is trained or evaluated"
                if report_only else banner(preset, agent_names, task_names, jobs))  # fmt: skip
        print(line, flush=True)
    started = time.perf_counter()
    run = {"jobs": jobs, "backend": backend, "ray": ray or RayOptions(), "storage": storage}
    activity = {} if report_only else _execute(cfg, preset, out, task_names, agent_names, run,
                                               progress)  # fmt: skip
    summary = _summarise(preset, out, task_names, agent_names, activity)
    summary["wall_time_s"] = time.perf_counter() - started
    _write_outputs(out, summary, progress)
    return summary


def _check_compiler(preset: str, agent_names: list[str]) -> None:
    """A preset that compiles its trainings needs the C++ compiler torch.compile's CPU backend
    builds with: refuse before any work, in one line, rather than fail every training cell."""
    from fdvla_gym import agents

    if not PRESETS[preset].compile_training or not any(
        agents.info(a).compiles for a in agent_names
    ):
        return
    names = [os.environ.get("CXX") or "g++", "c++", "clang++"]
    if not any(shutil.which(n) for n in names):
        raise BenchmarkError(
            f"preset {preset!r} trains the VLA agents through torch.compile, which needs a C++ "
            f"compiler (none of {names} found): install one (e.g. 'apt install g++'), or set CXX"
        )


def _check_backend(backend: str, jobs: int, ray: RayOptions | None) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {list(BACKENDS)}")
    if backend == "ray" and jobs != 1:
        raise ValueError("--jobs is the local backend's; with --backend ray the cluster's resources "
                         "decide how many cells run at once")  # fmt: skip
    if backend == "local" and ray is not None and ray != RayOptions():
        raise ValueError("--address, --storage and --gpus-per-training need --backend ray")


def _write_outputs(out: Path, summary: dict[str, Any], progress: bool) -> None:
    """``benchmark.json``, ``benchmark.md`` (both atomically) and the chart ``benchmark.png``."""
    write_json(out / "benchmark.json", summary)
    markdown = render.render_markdown(summary)
    atomic_write_text(out / "benchmark.md", markdown)
    render.plot_results(summary, out / "benchmark.png")
    if progress:
        print(markdown)


ACTIVITIES = tuple(no_activity())  # what a run reports it did, by activity


def _execute(
    cfg: BenchmarkPreset, preset: str, out: Path, tasks: list[str], agents: list[str],
    run: dict[str, Any], progress: bool,
) -> dict[str, list[str]]:  # fmt: skip
    """Collect the demos the trained agents need, then run every other job; a job that needs
    a task whose collection failed fails with that reason. ``run``: ``{"jobs", "backend",
    "ray", "storage"}``."""
    serial = run["jobs"] == 1 and run["backend"] == "local"
    ctx = {"preset": preset, "out": str(run["storage"]),
           "workers": cfg.workers if serial or run["backend"] == "ray" else 1,
           "progress": progress and serial}  # fmt: skip
    planned = plan_jobs(cfg, tasks, agents)
    collect = [{"kind": "collect", "task": t} for t in tasks
               if any(j["kind"] == "agent" and j["task"] == t for j in planned)]  # fmt: skip
    activity: dict[str, list[str]] = {k: [] for k in ACTIVITIES}
    done = _run_and_record(collect, ctx, run, out, activity, progress)
    missing = {j["task"]: o["error"] for j, o in zip(collect, done) if not o["ok"]}
    runnable = [j for j in planned if j["kind"] == "reference" or j["task"] not in missing]
    for job in planned:
        if job not in runnable:
            _record_failure(out, job, f"no demos for {job['task']}: {missing[job['task']]}")
    _run_and_record(runnable, ctx, run, out, activity, progress)
    return activity


def _copy_cells(storage: Path, out: Path) -> None:
    """The finished cells of the shared storage, copied (atomically) into ``out/cells``."""
    for path in sorted((storage / "cells").glob("*.json")):
        target = out / "cells" / path.name
        text = path.read_text()
        if not target.is_file() or target.read_text() != text:
            atomic_write_text(target, text)


def _run_and_record(
    jobs_list: list[dict], ctx: dict, run: dict, out: Path, activity: dict, progress: bool
) -> list[dict[str, Any]]:
    def on_done(job: dict[str, Any], outcome: dict[str, Any]) -> None:
        if run["storage"] != out:  # a Ray run's shared storage: its cells into out as they end
            _copy_cells(run["storage"], out)
        if progress:
            state = "done" if outcome["ok"] else f"FAILED: {outcome['error']}"
            print(f"[{job_key(job)}] {state} ({outcome['wall_s']:.0f} s)", flush=True)

    if run["backend"] == "ray":
        from fdvla_gym.benchmark.ray_jobs import run_jobs_ray

        outcomes = run_jobs_ray(run_job, jobs_list, ctx, run["ray"], on_done)
    else:
        outcomes = run_jobs(run_job, jobs_list, ctx, run["jobs"], on_done)
    for job, outcome in zip(jobs_list, outcomes):
        if outcome["ok"]:
            (out / "failures" / f"{job_key(job)}.json").unlink(missing_ok=True)
            for kind, names in outcome["result"].items():
                activity.setdefault(kind, []).extend(names)
        else:
            _record_failure(out, job, outcome["error"], outcome.get("traceback"))
    return outcomes


def _record_failure(out: Path, job: dict, error: str, trace: str | None = None) -> None:
    write_json(out / "failures" / f"{job_key(job)}.json",
               {"job": job_key(job), **job, "error": error, "traceback": trace})  # fmt: skip


def _without_episodes(cell: dict[str, Any]) -> dict[str, Any]:
    """A cell for ``benchmark.json``: its per-episode records (evaluation and probe) left in
    its own file."""
    out = {k: v for k, v in cell.items() if k != "per_episode"}
    if "force_sensitivity" in out:
        out["force_sensitivity"] = {
            k: v for k, v in out["force_sensitivity"].items() if k != "per_episode"
        }
    return out


def _summarise(
    preset: str, out: Path, tasks: list[str], agents: list[str], activity: dict
) -> dict[str, Any]:
    cfg = PRESETS[preset]
    cells = [c for c in load_cells(out / "cells", protocol_of(preset), "eval")
             if c.get("seed", 0) in cfg.seeds_for(c["agent"])]  # the preset's seeds only  # fmt: skip
    # a reference cell of older task, env or expert code is not this code's number
    is_stale = [reference_is_stale(c) for c in cells]
    stale = sorted(f"{c['agent']}/{c['task']}" for c, s in zip(cells, is_stale) if s)
    cells = [c for c, s in zip(cells, is_stale) if not s]
    outcomes = report.Outcomes(cells)
    failures = [read_json(p) for p in sorted((out / "failures").glob("*.json"))]
    return {
        "preset": preset, "protocol": protocol_of(preset), "config": protocol_of(preset) | {
            "workers": cfg.workers, "generalisation_agents": list(cfg.generalisation_agents),
            "headline_episodes": cfg.headline, "bootstrap": cfg.bootstrap},
        "tasks": tasks, "agents": agents,
        "cells": [_without_episodes(c) for c in cells],
        "tables": report.build_tables(outcomes, tasks, cfg),
        "comparisons": report.build_comparisons(outcomes, tasks, cfg),
        "force_tracking": report.tracking_rows(cells),
        "force_sensitivity": report.sensitivity_rows(cells),
        "stale_reference": stale,
        "failures": [{k: f[k] for k in ("job", "error")} for f in failures if f],
        "activity": activity,
    }  # fmt: skip
