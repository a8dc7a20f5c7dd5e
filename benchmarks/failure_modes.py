"""How the benchmark's episodes end, per agent x task: from the per-episode metrics of its cells.

    python benchmarks/failure_modes.py [--results results] [--mode default] [--out outputs/benchmarks]

Reads ``results/cells/eval__*.json`` (any preset; nothing is run) and writes
``failure_modes.json``, then prints one row per agent x task (all training seeds pooled):
success rate, the share of episodes ended by the protective stop, and each task's telling
metrics at the end of the episode (median): InsertPlug the lateral error and whether the plug
went deeper than 2 mm; CleanWhiteboard the erased fraction and the normal force; PressButton
whether the cap latched and the deepest press.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

# per task: (column, metric key, how it is summarised: "median" or a threshold share)
TASK_METRICS: dict[str, tuple[tuple[str, str, Any], ...]] = {
    "InsertPlug": (
        ("lateral mm", "lateral_error_m", 1000.0),
        ("deeper than 2 mm", "max_insertion_depth_m", ("share>", 0.002)),
    ),
    "CleanWhiteboard": (
        ("erased", "erased_fraction", 1.0),
        ("normal N", "normal_force_n", 1.0),
    ),
    "PressButton": (
        ("latched", "button_latched", ("share>", 0.5)),
        ("max depth mm", "max_button_depth_m", 1000.0),
    ),
}


def summarise(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """One row for the per-episode records of ``cells`` (one agent x task x mode)."""
    episodes = [e for c in cells for e in c.get("per_episode") or []]
    metrics = [e.get("metrics") or {} for e in episodes]
    row: dict[str, Any] = {
        "episodes": len(episodes),
        "seeds": sorted({c.get("seed", 0) for c in cells}),
        "success": float(np.mean([bool(e["success"]) for e in episodes])),
        "protective_stop": float(np.mean([bool(m.get("protective_stop")) for m in metrics])),
    }
    for column, key, how in TASK_METRICS.get(cells[0]["task"], ()):
        values = np.array([float(m[key]) for m in metrics if m.get(key) is not None])
        if values.size == 0:
            row[column] = None
        elif isinstance(how, tuple):
            row[column] = float(np.mean(values > how[1]))
        else:
            row[column] = float(np.median(values) * how)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", default="results")
    parser.add_argument("--mode", default="default")
    parser.add_argument("--out", default="outputs/benchmarks")
    args = parser.parse_args()
    groups: dict[tuple[str, str], list[dict]] = {}
    for path in sorted(Path(args.results, "cells").glob("eval__*.json")):
        cell = json.loads(path.read_text())
        if cell.get("mode", "default") == args.mode and cell.get("per_episode"):
            groups.setdefault((cell["agent"], cell["task"]), []).append(cell)
    if not groups:
        raise SystemExit(
            f"error: no evaluation cells with per-episode records in {args.results}/cells"
        )
    rows = {f"{a}/{t}": summarise(cells) for (a, t), cells in sorted(groups.items())}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "failure_modes.json").write_text(json.dumps(rows, indent=2))
    print(
        f"{'agent/task':36s} {'seeds':>6s} {'success':>8s} {'stopped':>8s}  task metrics (median or share)"
    )
    for name, row in rows.items():
        extra = "  ".join(
            f"{k} {v:.2f}" if v is not None else f"{k} –"
            for k, v in row.items()
            if k not in ("episodes", "seeds", "success", "protective_stop")
        )
        print(f"{name:36s} {len(row['seeds']):>6d} {row['success']:>8.0%} "
              f"{row['protective_stop']:>8.0%}  {extra}")  # fmt: skip
    print(f"wrote {out / 'failure_modes.json'}")


if __name__ == "__main__":
    main()
