"""What a benchmark run's own cells cost, against the cost model behind its banner's estimate.

    python benchmarks/benchmark_costs.py --run outputs/bench_cpu [--preset cpu] [--jobs 2] \
        [--out outputs/benchmark_costs.json]

Reads the run's finished cells (``cells/train__*.json``: ``train_wall_time_s``;
``cells/eval__*.json``: ``wall_time_s`` over ``episodes`` on ``workers`` processes) and gives,
per agent, the median training minutes and the median evaluation core seconds per episode
(wall x workers / episodes, every mode) beside the cost model's
(:data:`fdvla_gym.benchmark.runner.CPU_COST`, the preset's steps and compile speed-ups), then
the full run's wall time both ways: the model's, and the model's with each measured agent's
medians in its place (``expected_minutes(train_min=, episode_s=)``). The cells' times are what
the machine gave them: a cell that shared its cores with other work (a lever run beside the
benchmark's two jobs) reads slower, so the JSON keeps every cell's own time.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np


def read_cells(run: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(train cells, eval cells) of a benchmark output directory, as ``{"agent", ...}`` rows."""
    cells = run / "cells"
    if not cells.is_dir():
        raise ValueError(f"{run} has no cells/ directory (not a benchmark output)")
    train, evals = [], []
    for path in sorted(cells.glob("train__*.json")):
        c = json.loads(path.read_text())
        train.append({"agent": c["agent"], "task": c["task"], "seed": c["seed"],
                      "minutes": c["train_wall_time_s"] / 60})  # fmt: skip
    for path in sorted(cells.glob("eval__*.json")):
        c = json.loads(path.read_text())
        if not c.get("trained", True):
            continue  # the reference rows: seconds in all, the model's constants are theirs
        core_s = c["wall_time_s"] * c.get("workers", 1) / c["episodes"]
        evals.append({"agent": c["agent"], "task": c["task"], "mode": c["mode"],
                      "seed": c.get("seed", 0), "core_s_per_episode": core_s})  # fmt: skip
    return train, evals


def per_agent(train: list[dict], evals: list[dict], preset: str) -> dict[str, dict[str, Any]]:
    """Per agent: measured medians (and counts) beside the cost model's numbers."""
    from fdvla_gym.benchmark.protocol import PRESETS
    from fdvla_gym.benchmark.runner import CPU_COST, _train_minutes

    cfg = PRESETS[preset]
    out: dict[str, dict[str, Any]] = {}
    for agent in sorted({r["agent"] for r in train} | {r["agent"] for r in evals}):
        mins = [r["minutes"] for r in train if r["agent"] == agent]
        eps = [r["core_s_per_episode"] for r in evals if r["agent"] == agent]
        out[agent] = {
            "train_min_measured": float(np.median(mins)) if mins else None,
            "trainings": len(mins),
            "train_min_model": _train_minutes(agent, cfg),
            "episode_s_measured": float(np.median(eps)) if eps else None,
            "eval_cells": len(eps),
            "episode_s_model": CPU_COST["episode_s"].get(agent, CPU_COST["episode_s_vla"]),
        }
    return out


def projection(agents_costs: dict[str, dict[str, Any]], preset: str, jobs: int) -> dict:
    """The full run's wall hours: the cost model's, and with the measured medians in it."""
    from fdvla_gym.benchmark.protocol import PRESETS
    from fdvla_gym.benchmark.runner import AGENT_GROUPS, expected_minutes
    from fdvla_gym.spec import TASK_NAMES

    cfg, every = PRESETS[preset], list(AGENT_GROUPS["all"])
    train = {a: c["train_min_measured"] for a, c in agents_costs.items()
             if c["train_min_measured"] is not None}  # fmt: skip
    episode = {a: c["episode_s_measured"] for a, c in agents_costs.items()
               if c["episode_s_measured"] is not None}  # fmt: skip
    model = expected_minutes(cfg, list(TASK_NAMES), every, jobs)
    measured = expected_minutes(cfg, list(TASK_NAMES), every, jobs, train, episode)
    return {"jobs": jobs, "model_h": model / 60, "with_measured_h": measured / 60,
            "measured_agents": sorted(set(train) | set(episode))}  # fmt: skip


def _f(x: float | None, fmt: str = ".1f") -> str:
    return "–" if x is None else format(x, fmt)


def table(costs: dict[str, dict[str, Any]], proj: dict[str, Any]) -> str:
    lines = ["| agent | train min measured (n) | model | s/episode measured (n) | model |",
             "|---|---|---|---|---|"]  # fmt: skip
    for agent, c in costs.items():
        lines.append(f"| {agent} | {_f(c['train_min_measured'])} ({c['trainings']}) | "
                     f"{c['train_min_model']:.1f} | {_f(c['episode_s_measured'], '.2f')} "
                     f"({c['eval_cells']}) | {c['episode_s_model']:.2f} |")  # fmt: skip
    lines.append(f"\nfull run with --jobs {proj['jobs']}: model {proj['model_h']:.1f} h, "
                 f"with the measured medians {proj['with_measured_h']:.1f} h")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a benchmark output directory")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="outputs/benchmark_costs.json")
    args = ap.parse_args(argv)
    from fdvla_gym.benchmark.protocol import PRESETS

    try:
        if args.preset not in PRESETS:
            raise ValueError(f"unknown preset {args.preset!r}; choose one of {sorted(PRESETS)}")
        train, evals = read_cells(Path(args.run))
        costs = per_agent(train, evals, args.preset)
        proj = projection(costs, args.preset, args.jobs)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    report = {"run": args.run, "preset": args.preset, "agents": costs, "projection": proj,
              "train_cells": train, "eval_cells": evals}  # fmt: skip
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(table(costs, proj))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
