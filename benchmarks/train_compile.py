"""Training samples/s per core of each VLA-family agent, eager against ``torch.compile``.

    python benchmarks/train_compile.py --data data/pb64 [--agents smolvla pi0 ...] [--steps 200]
        [--repeats 2] [--out docs/results/throughput]

Each round trains the agent at the ``cpu`` preset from scratch for ``--steps`` optimiser steps
(batch 16, one torch thread) in a fresh subprocess, once eager and once with ``compile=True``
(the trainer's ``--compile``), alternating which goes first; every step is timed phase by phase
with the process's CPU time by ``benchmarks/train_profile.py``'s worker (the compile itself falls
in the uncounted warm-up). Writes ``train_compile_agents.json`` (every round, the medians and
the compiled / eager ratio per agent) and prints a table. The benchmark's cost model
(``fdvla_gym.benchmark.runner.CPU_COST``) scales its measured training minutes by these ratios.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_profile  # noqa: E402  (the worker and its phase timing)

VLA_AGENTS = ("smolvla", "smolvla_force", "fdvla", "fdvla_force_token", "pi0", "pi0_force")

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--data", default="data/pb64")
ap.add_argument("--agents", nargs="+", default=list(VLA_AGENTS))
ap.add_argument("--steps", type=int, default=200)
ap.add_argument("--repeats", type=int, default=2)
ap.add_argument("--out", default="outputs/benchmarks")


def measure_agent(agent: str, args: argparse.Namespace) -> dict[str, list[dict[str, float]]]:
    """``--repeats`` eager and compiled rounds of ``agent``, alternating which goes first."""
    runs: dict[str, list[dict[str, float]]] = {"eager": [], "compile": []}
    modes = [("eager", "compile=false"), ("compile", "compile=true")]
    for i in range(args.repeats):
        for name, setting in modes if i % 2 == 0 else modes[::-1]:
            worker_args = argparse.Namespace(
                data=args.data, agent=agent, steps=args.steps, set=[setting]
            )
            runs[name].append(train_profile._run_worker(train_profile.REPO, worker_args))
        print(f"{agent}: round {i + 1}/{args.repeats} done", file=sys.stderr, flush=True)
    return runs


def summarise(runs: dict[str, list[dict[str, float]]]) -> dict[str, float]:
    """Median samples/s per core of each mode and their ratio."""
    eager = statistics.median(r["samples_per_s"] for r in runs["eager"])
    compiled = statistics.median(r["samples_per_s"] for r in runs["compile"])
    return {"eager_samples_per_s": eager, "compile_samples_per_s": compiled,
            "ratio": compiled / eager}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = ap.parse_args(argv)
    if args.steps <= train_profile.WARMUP_STEPS:
        ap.error(f"--steps must be > {train_profile.WARMUP_STEPS} (the uncounted warm-up)")
    out = Path(args.out)
    try:  # before the minutes of measuring, not after
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        ap.error(f"--out {out}: {err.strerror}")
    result: dict[str, dict] = {"data": args.data, "steps": args.steps, "preset": "cpu",
                               "repeats": args.repeats, "agents": {}}  # fmt: skip
    for agent in args.agents:
        runs = measure_agent(agent, args)
        result["agents"][agent] = {"rounds": runs, **summarise(runs)}
        (out / "train_compile_agents.json").write_text(json.dumps(result, indent=2))
    print("| agent | eager samples/s | compiled samples/s | compiled / eager |")
    print("|---|---|---|---|")
    for agent, r in result["agents"].items():
        print(f"| {agent} | {r['eager_samples_per_s']:.1f} | {r['compile_samples_per_s']:.1f} "
              f"| {r['ratio']:.2f}x |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
