"""Does a policy's action move with the force? A counterfactual probe on demo contact events.

    python benchmarks/force_sensitivity.py --data data/pb64 --run outputs/levers/pb_force_s0 \
        [--run RUN ...] [--episodes 20] [--lag 3] [--set KEY=VALUE] \
        [--out outputs/force_sensitivity.json]

The probe is :mod:`fdvla_gym.force_sensitivity` (its docstring says what each response is); this
script runs it for each ``--run`` (a checkpoint or training run, acting with the ``--set``
acting settings) on the first ``--episodes`` demos of ``--data``, writes the reports as JSON
and prints a table: each agent's mean responses and their ratios to the expert's (``1.0``: it
reacts as much as the expert; ``0``: the action does not move with the force at all).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.force_sensitivity import (  # noqa: F401 - the probe's parts, re-exported
    contact_event,
    demo_episodes,
    force_sensitivity,
    probe_episode,
    summarise,
)


def _fmt(x: float | None) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.2f}"


def table(reports: Sequence[Mapping[str, Any]]) -> str:
    lines = ["| run | agent | expert Δ | force-only Δ (ratio) | full Δ (ratio) | token ratio |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in reports:
        m = r["mean"]
        fo = (
            f"{m['force_only']:.3f} ({_fmt(r.get('force_only_ratio'))})"
            if "force_only" in m
            else "–"
        )
        lines.append(f"| {Path(r['run']).name} | {r['agent']} | {m['expert']:.3f} | {fo} | "
                     f"{m['full']:.3f} ({_fmt(r.get('full_ratio'))}) | {_fmt(r.get('token_ratio'))} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a demo dataset with observation.force_true")
    ap.add_argument("--run", action="append", required=True, help="checkpoint or training run")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--lag", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an acting setting over the checkpoints' (e.g. num_steps=5)")  # fmt: skip
    ap.add_argument("--out", default="outputs/force_sensitivity.json")
    args = ap.parse_args(argv)
    import torch

    from fdvla_gym.cli import parse_overrides

    torch.set_num_threads(1)
    try:
        acting = parse_overrides(args.set)
        eps = demo_episodes(args.data, args.episodes)
        reports = [{"run": run, **force_sensitivity(run, eps, args.lag, acting)}
                   for run in args.run]  # fmt: skip
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(
        json.dumps({"data": args.data, "lag": args.lag, "reports": reports}, indent=2)
    )
    print(table(reports))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
