"""Training samples/s per core of each VLA-family agent, eager against ``torch.compile``.

    python benchmarks/train_compile.py --data data/pb64 [--agents smolvla pi0 ...] [--steps 200]
        [--repeats 2] [--mode NAME=KEY=VALUE,KEY=VALUE ...] [--name train_compile_agents]
        [--out docs/results/throughput]

Each round trains the agent at the ``cpu`` preset from scratch for ``--steps`` optimiser steps
(batch 16, one torch thread) in a fresh subprocess, once per mode, rotating which goes first;
every step is timed phase by phase with the process's CPU time by ``benchmarks/train_profile.py``'s
worker (a compile falls in the uncounted warm-up). The modes are, unless ``--mode`` names others,
``eager`` and ``compile`` (the trainer's ``--compile``); ``--mode ch2c=chunk_size=2,compile=true``
adds config overrides under a name. Writes ``<name>.json`` (every round, each mode's median and
its ratio to the first mode's, per agent) and prints a table. The benchmark's cost model
(``fdvla_gym.benchmark.runner.CPU_COST``) scales its measured training minutes by these ratios.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_profile  # noqa: E402  (the worker and its phase timing)

VLA_AGENTS = ("smolvla", "smolvla_force", "fdvla", "fdvla_force_token", "pi0", "pi0_force")

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--data", default="data/pb64")
ap.add_argument("--agents", nargs="+", default=list(VLA_AGENTS))
ap.add_argument("--steps", type=int, default=200)
ap.add_argument("--repeats", type=int, default=2)
ap.add_argument("--out", default="outputs/benchmarks")
ap.add_argument(
    "--mode",
    action="append",
    default=[],
    metavar="NAME=KEY=VALUE,...",
    help="a mode: a name and its config overrides (repeatable; the first is the "
    "baseline of the ratios); default: eager=compile=false compile=compile=true",
)
ap.add_argument("--name", default="train_compile_agents", help="the JSON file's stem")
DEFAULT_MODES = ("eager=compile=false", "compile=compile=true")


def parse_modes(specs: list[str]) -> list[tuple[str, list[str]]]:
    """``["ch2=chunk_size=2,compile=true"]`` -> ``[("ch2", ["chunk_size=2", "compile=true"])]``."""
    modes = []
    for spec in specs or DEFAULT_MODES:
        name, _, sets = spec.partition("=")
        if not name or not sets or any("=" not in s for s in sets.split(",")):
            ap.error(f"--mode {spec!r}: expected NAME=KEY=VALUE[,KEY=VALUE...]")
        modes.append((name, sets.split(",")))
    if len({n for n, _ in modes}) != len(modes):
        ap.error("--mode: two modes share a name")
    return modes


def measure_agent(
    agent: str, modes: list[tuple[str, list[str]]], args: argparse.Namespace
) -> dict[str, list[dict[str, float]]]:
    """``--repeats`` rounds of every mode of ``agent``, rotating which goes first."""
    runs: dict[str, list[dict[str, float]]] = {name: [] for name, _ in modes}
    for i in range(args.repeats):
        k = i % len(modes)
        for name, sets in modes[k:] + modes[:k]:
            worker_args = argparse.Namespace(
                data=args.data, agent=agent, steps=args.steps, set=sets
            )
            runs[name].append(train_profile._run_worker(train_profile.REPO, worker_args))
        print(f"{agent}: round {i + 1}/{args.repeats} done", file=sys.stderr, flush=True)
    return runs


def summarise(runs: dict[str, list[dict[str, float]]]) -> dict[str, float]:
    """Median samples/s per core of each mode and its ratio to the first mode's."""
    medians = {m: statistics.median(r["samples_per_s"] for r in rs) for m, rs in runs.items()}
    base = next(iter(medians.values()))
    out = {f"{m}_samples_per_s": v for m, v in medians.items()}
    ratios = {f"{m}_ratio": v / base for m, v in list(medians.items())[1:]}
    if list(medians) == ["eager", "compile"]:  # the default modes: the earlier file's key
        ratios = {"ratio": medians["compile"] / base}
    return {**out, **ratios}


def main(argv: list[str] | None = None) -> int:
    args = ap.parse_args(argv)
    if args.steps <= train_profile.WARMUP_STEPS:
        ap.error(f"--steps must be > {train_profile.WARMUP_STEPS} (the uncounted warm-up)")
    out = Path(args.out)
    try:  # before the minutes of measuring, not after
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        ap.error(f"--out {out}: {err.strerror}")
    modes = parse_modes(args.mode)
    result: dict[str, Any] = {"data": args.data, "steps": args.steps, "preset": "cpu",
                              "repeats": args.repeats, "modes": dict(modes), "agents": {}}  # fmt: skip
    for agent in args.agents:
        runs = measure_agent(agent, modes, args)
        result["agents"][agent] = {"rounds": runs, **summarise(runs)}
        (out / f"{args.name}.json").write_text(json.dumps(result, indent=2))
    print_table(result, [m for m, _ in modes])
    return 0


def print_table(result: dict[str, Any], names: list[str]) -> None:
    """Each agent's median samples/s per mode and each later mode's ratio to the first."""
    print("| agent | " + " | ".join(f"{m} samples/s" for m in names)
          + "".join(f" | {m} / {names[0]}" for m in names[1:]) + " |")  # fmt: skip
    print("|---" * (2 * len(names)) + "|")
    for agent, r in result["agents"].items():
        speeds = [r[f"{m}_samples_per_s"] for m in names]
        cells = [f"{v:.1f}" for v in speeds] + [f"{v / speeds[0]:.2f}x" for v in speeds[1:]]
        print(f"| {agent} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    raise SystemExit(main())
