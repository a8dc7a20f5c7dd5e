"""From finished cells to the benchmark's numbers: seed-aggregated cells, row means over tasks
and paired differences (all JSON-able, in ``benchmark.json``), rendered by
:mod:`fdvla_gym.benchmark.render`.

Intervals: a cell of one training seed gets the 95% Wilson interval of its episodes; a cell of
several seeds the 95% hierarchical bootstrap interval over seeds and episodes
(:func:`~fdvla_gym.benchmark.stats.cell_replicates`); a difference the paired bootstrap
(:func:`~fdvla_gym.benchmark.stats.paired_replicates`) on all evaluated episodes. Every
bootstrap draws from a generator seeded by what it computes, so a report is reproducible.

Time to success (:func:`time_to_success`): the median steps of a cell's successful episodes
(pooled over its training seeds) and the share of its episodes that ended by time-out: truncated
at the step limit without success and without a protective stop.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from fdvla_gym.benchmark import stats
from fdvla_gym.benchmark.protocol import BenchmarkPreset
from fdvla_gym.evaluate import wilson_interval

Key = tuple[str, str, str]  # agent, task, mode


class Outcomes:
    """The per-episode outcomes of every (agent, task, mode) cell, by training seed.

    ``x[key]`` is an ``(S, E)`` 0/1 array (rows: training seeds in increasing order, columns:
    evaluation seeds in increasing order); ``eval_seeds[key]`` the evaluation seeds, or
    ``None`` for a cell that holds only counts (it cannot be paired).
    """

    def __init__(self, cells: list[dict[str, Any]]) -> None:
        by_key: dict[Key, list[dict[str, Any]]] = {}
        for cell in cells:
            by_key.setdefault((cell["agent"], cell["task"], cell["mode"]), []).append(cell)
        self.cells = {k: sorted(v, key=lambda c: c.get("seed", 0)) for k, v in by_key.items()}
        self.x: dict[Key, np.ndarray] = {}
        self.eval_seeds: dict[Key, list[int] | None] = {}
        # (steps, time-outs), each (S, E) like ``x``; None for a cell without its episodes
        self.timing: dict[Key, tuple[np.ndarray, np.ndarray] | None] = {}
        for key, group in self.cells.items():
            rows = [_episode_outcomes(c) for c in group]
            n = min(len(r[1]) for r in rows)
            seeds = [r[0] for r in rows]
            same = all(s is not None and s[:n] == seeds[0][:n] for s in seeds)
            self.eval_seeds[key] = seeds[0][:n] if same else None
            self.x[key] = np.array([r[1][:n] for r in rows], dtype=float)
            timing = [_episode_timing(c) for c in group]
            self.timing[key] = None if any(t is None for t in timing) else (
                np.array([t[0][:n] for t in timing], dtype=float),
                np.array([t[1][:n] for t in timing], dtype=float),
            )  # fmt: skip


def _episode_outcomes(cell: dict[str, Any]) -> tuple[list[int] | None, list[float]]:
    records = cell.get("per_episode")
    if records:
        records = sorted(records, key=lambda r: r["seed"])
        return [int(r["seed"]) for r in records], [float(r["success"]) for r in records]
    n, s = int(cell["episodes"]), int(cell["successes"])
    return None, [1.0] * s + [0.0] * (n - s)


def step_limit(cell: dict[str, Any]) -> int | None:
    """The step limit a cell's episodes ran under: its ``max_episode_steps``, else the task's
    registered limit (``None`` for a task not registered)."""
    from fdvla_gym.envs.registration import MAX_EPISODE_STEPS

    return cell.get("max_episode_steps") or MAX_EPISODE_STEPS.get(cell["task"])


def is_timeout(record: dict[str, Any], limit: int | None) -> bool:
    """An episode that ended by time-out: no success, no protective stop, and truncated at the
    step limit (``steps >= limit``; the record keeps no truncation flag, and success, a
    protective stop or a task failure end an episode by termination)."""
    stopped = bool((record.get("metrics") or {}).get("protective_stop", False))
    return limit is not None and not record["success"] and not stopped and record["steps"] >= limit


def _episode_timing(cell: dict[str, Any]) -> tuple[list[float], list[float]] | None:
    """Per episode (by evaluation seed): steps and 1.0 for a time-out; ``None`` for a cell
    without per-episode records with steps."""
    records = cell.get("per_episode")
    if not records or any("steps" not in r for r in records):
        return None
    records = sorted(records, key=lambda r: r["seed"])
    limit = step_limit(cell)
    return [float(r["steps"]) for r in records], [float(is_timeout(r, limit)) for r in records]


def time_to_success(out: Outcomes, key: Key, episodes: int) -> dict[str, Any] | None:
    """On a cell's first ``episodes`` episodes of every training seed: the median steps of the
    successful ones (pooled over seeds; ``None`` without a success) and the share that ended by
    time-out (over all of them); ``None`` for a cell without per-episode steps."""
    timing = out.timing.get(key)
    if timing is None:
        return None
    steps, timeouts = (a[:, :episodes] for a in timing)
    success = out.x[key][:, :episodes] > 0.5
    ok = steps[success]
    return {"median_steps": float(np.median(ok)) if ok.size else None,
            "successes": int(ok.size), "timeouts": int(timeouts.sum()),
            "timeout_share": float(timeouts.mean()), "episodes": int(timeouts.size)}  # fmt: skip


def _rng(*parts: Any) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32("|".join(map(str, parts)).encode()))


def aggregate(out: Outcomes, key: Key, episodes: int, n_boot: int) -> dict[str, Any]:
    """One seed-aggregated cell on its first ``episodes`` episodes: the mean over training
    seeds, its 95% interval (Wilson for one seed, hierarchical bootstrap for several), the
    per-seed rates, the training seeds and the time to success (:func:`time_to_success`)."""
    x = out.x[key][:, :episodes]
    group = out.cells[key]
    rate = stats.cell_mean(x)
    if len(x) == 1:
        low, high = wilson_interval(int(x.sum()), x.shape[1])
        method = "wilson"
    else:
        low, high = stats.interval(stats.cell_replicates(x, _rng(*key, episodes), n_boot))
        method = "bootstrap"
    return {
        "agent": key[0], "task": key[1], "mode": key[2], "episodes": int(x.shape[1]),
        "seeds": [int(c.get("seed", 0)) for c in group], "rate": rate, "ci_95": [low, high],
        "interval": method, "per_seed_rates": [float(r) for r in x.mean(axis=1)],
        "successes": int(x.sum()), "parameters": group[0].get("parameters"),
        "force_sensor": group[0].get("force_sensor"), "trained": bool(group[0].get("trained", True)),
        "time_to_success": time_to_success(out, key, episodes),
    }  # fmt: skip


def row_mean(out: Outcomes, keys: list[Key], episodes: int, n_boot: int) -> dict | None:
    """Mean over tasks of a row's cells with a 95% interval (``None`` unless every task has its
    cell): pooled Wilson when every cell has one seed, else per-task bootstrap replicates
    averaged (tasks resampled independently)."""
    if not keys or any(k not in out.x for k in keys):
        return None
    xs = [out.x[k][:, :episodes] for k in keys]
    rate = float(np.mean([stats.cell_mean(x) for x in xs]))
    if all(len(x) == 1 for x in xs) and len({x.shape[1] for x in xs}) == 1:
        low, high = wilson_interval(int(sum(x.sum() for x in xs)), sum(x.shape[1] for x in xs))
    else:
        reps = np.mean([stats.cell_replicates(x, _rng(*k, episodes), n_boot)
                        for k, x in zip(keys, xs)], axis=0)  # fmt: skip
        low, high = stats.interval(reps)
    return {"rate": rate, "ci_95": [low, high], "episodes": episodes}


def paired(out: Outcomes, a: Key, b: Key, n_boot: int) -> tuple[dict, np.ndarray] | None:
    """``rate(a) - rate(b)`` on their shared evaluation episodes with the paired bootstrap's 95%
    interval, and its replicates; ``None`` when either cell is missing or not on the same
    evaluation seeds."""
    if a not in out.x or b not in out.x:
        return None
    seeds_a, seeds_b = out.eval_seeds[a], out.eval_seeds[b]
    if seeds_a is None or seeds_b is None:
        return None
    n = min(len(seeds_a), len(seeds_b))
    if seeds_a[:n] != seeds_b[:n]:
        return None
    xa, xb = out.x[a][:, :n], out.x[b][:, :n]
    reps = stats.paired_replicates(xa, xb, _rng("paired", *a, *b), n_boot)
    low, high = stats.interval(reps)
    diff = stats.cell_mean(xa) - stats.cell_mean(xb)
    return {"diff": diff, "ci_95": [low, high], "significant": stats.excludes_zero(low, high),
            "episodes": n}, reps  # fmt: skip


def comparison(
    out: Outcomes, label: str, a: str, b: str, tasks: list[str], n_boot: int, mode: str = "default"
) -> dict[str, Any]:
    """Paired difference ``a - b`` per task and for the mean over tasks (replicates of the
    tasks averaged; only when every task is paired)."""
    per_task, reps = {}, []
    for task in tasks:
        result = paired(out, (a, task, mode), (b, task, mode), n_boot)
        per_task[task] = result[0] if result else None
        reps.append(result[1] if result else None)
    mean = None
    if reps and all(r is not None for r in reps):
        low, high = stats.interval(np.mean(reps, axis=0))
        diff = float(np.mean([per_task[t]["diff"] for t in tasks]))
        mean = {"diff": diff, "ci_95": [low, high], "significant": stats.excludes_zero(low, high)}
    return {"label": label, "a": a, "b": b, "per_task": per_task, "mean": mean}


def table_row(
    out: Outcomes, label: str, agent: str, mode: str, tasks: list[str], cfg: BenchmarkPreset
) -> dict[str, Any]:
    """One table row: the aggregated cell per task (``None`` where not finished), the mean over
    tasks on the headline episodes and, where more were evaluated, on all of them."""
    keys = [(agent, t, mode) for t in tasks]
    cells = {t: aggregate(out, k, cfg.headline, cfg.bootstrap) if k in out.x else None
             for t, k in zip(tasks, keys)}  # fmt: skip
    done = [c for c in cells.values() if c]
    row = {"label": label, "agent": agent, "mode": mode, "cells": cells,
           "seeds": sorted({len(c["seeds"]) for c in done if c["trained"]}),
           "parameters": next((c["parameters"] for c in done if c["parameters"]), None),
           "mean": row_mean(out, keys, cfg.headline, cfg.bootstrap)}  # fmt: skip
    if cfg.headline < cfg.episodes:
        row["mean_all"] = row_mean(out, keys, cfg.episodes, cfg.bootstrap)
    return row


def build_tables(out: Outcomes, tasks: list[str], cfg: BenchmarkPreset) -> dict[str, list]:
    """The rows of the reference, main, ablation and generalisation tables."""
    from fdvla_gym.benchmark.protocol import (
        ABLATION,
        GENERALISATION_MODES,
        MAIN_AGENTS,
        REFERENCE_AGENTS,
    )

    def rows(spec: list[tuple[str, str, str]]) -> list[dict[str, Any]]:
        return [table_row(out, label, agent, mode, tasks, cfg) for label, agent, mode in spec]

    return {
        "reference": rows([(label, a, "default") for label, a in REFERENCE_AGENTS]),
        "main": rows([(a, a, "default") for a in MAIN_AGENTS]),
        "ablation": rows([(label, a, "default") for label, a in ABLATION]),
        "generalisation": rows([(f"{a} ({m})", a, m) for a in cfg.generalisation_agents
                                for m in ("default", *GENERALISATION_MODES)]),
    }  # fmt: skip


def build_comparisons(out: Outcomes, tasks: list[str], cfg: BenchmarkPreset) -> dict[str, list]:
    """Paired differences: FD-VLA minus each baseline (and minus the proprioceptive and the
    vision-only expert), each ablation row minus the one above it, each rung of the reference
    ladder minus the one below it."""
    from fdvla_gym.benchmark.protocol import ABLATION, MAIN_AGENTS, REFERENCE_AGENTS

    def cmp(label: str, a: str, b: str) -> dict[str, Any]:
        return comparison(out, label, a, b, tasks, cfg.bootstrap)

    main = [cmp(f"fdvla − {b}", "fdvla", b) for b in MAIN_AGENTS if b != "fdvla"]
    main += [cmp(f"fdvla − {label}", "fdvla", a) for label, a in REFERENCE_AGENTS[1:3]]
    ablation = [cmp(f"{label} − {above}", a, b)
                for (above, b), (label, a) in zip(ABLATION, ABLATION[1:])]  # fmt: skip
    ladder = [(label.removeprefix("scripted "), a) for label, a in REFERENCE_AGENTS]
    reference = [cmp(f"{hi} − {lo}", a, b) for (hi, a), (lo, b) in zip(ladder, ladder[1:])]
    return {"main": main, "ablation": ablation, "reference": reference}


def tracking_rows(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One force-token tracking row per evaluated FDM cell, ``stale`` when its tracking was
    computed by other tracking code (see :func:`~fdvla_gym.benchmark.jobs.tracking_is_stale`)."""
    from fdvla_gym.benchmark.jobs import tracking_is_stale

    rows = []
    for c in cells:
        ft = c.get("force_tracking")
        if not ft or ft.get("cosine_mean") is None:
            continue
        rows.append({"agent": c["agent"], "task": c["task"], "seed": c.get("seed", 0),
                     "cosine": ft["cosine_mean"], "r2": ft.get("readout_r2_force_mean"),
                     "r2_fz": (ft.get("readout_r2") or {}).get("fz"),
                     "r2_state_fz": (ft.get("readout_r2_state") or {}).get("fz"),
                     "stale": tracking_is_stale(c)})  # fmt: skip
    return sorted(rows, key=lambda r: (r["agent"], r["task"], r["seed"]))


def sensitivity_rows(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One force-sensitivity row per probed cell (:mod:`fdvla_gym.force_sensitivity`): the
    policy's responses to the contact event over the expert's, ``stale`` when the probe was
    computed by other probe code (:func:`~fdvla_gym.benchmark.jobs.sensitivity_is_due`)."""
    from fdvla_gym.benchmark.jobs import sensitivity_code_version

    rows = []
    for c in cells:
        fs = c.get("force_sensitivity")
        if not fs:
            continue
        rows.append({"agent": c["agent"], "task": c["task"], "seed": c.get("seed", 0),
                     "episodes": fs["episodes"], "expert": fs["mean"]["expert"],
                     "force_only_ratio": fs.get("force_only_ratio"),
                     "full_ratio": fs.get("full_ratio"), "token_ratio": fs.get("token_ratio"),
                     "stale": fs.get("code_version") != sensitivity_code_version()})  # fmt: skip
    return sorted(rows, key=lambda r: (r["agent"], r["task"], r["seed"]))
