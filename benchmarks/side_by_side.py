"""The side-by-side table of policies evaluated on the same seeds, with paired differences.

    python benchmarks/side_by_side.py --ref lerobot=outputs/peer/pb/eval.json \\
        ours=outputs/bisect/pad/bisect.json base=outputs/bisect/base/bisect.json \\
        [--out outputs/benchmarks/side_by_side_pb.json]

Each ``label=path`` names a JSON with ``success_by_seed`` ({seed: bool}) and, where known,
``protective_stops``, ``trainable`` / ``trainable_params`` and ``samples_per_s`` /
``train_samples_per_s`` (what ``benchmarks/smolvla_bisect.py`` and
``benchmarks/lerobot_smolvla.py`` write). Prints a markdown table: successes with the Wilson
95 % interval, protective stops, trainable parameters, training samples/s and the paired
difference to ``--ref`` in percentage points (a bootstrap over the shared seeds, 95 %; ``*``: the
interval excludes 0), and writes it as JSON. Rows must share the same seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.benchmark.stats import excludes_zero, interval, paired_replicates
from fdvla_gym.evaluate import wilson_interval


def load_row(label: str, path: Path) -> dict[str, Any]:
    """One row's facts from its JSON (ValueError naming the file when it has no seeds)."""
    data = json.loads(path.read_text())
    if "success_by_seed" not in data:
        raise ValueError(f"{path} has no success_by_seed")
    by_seed = {int(k): bool(v) for k, v in data["success_by_seed"].items()}
    return {
        "label": label, "path": str(path), "by_seed": by_seed,
        "successes": sum(by_seed.values()), "episodes": len(by_seed),
        "protective_stops": data.get("protective_stops"),
        "trainable": data.get("trainable", data.get("trainable_params")),
        "samples_per_s": data.get("samples_per_s", data.get("train_samples_per_s")),
    }  # fmt: skip


def paired(row: dict[str, Any], ref: dict[str, Any], seed: int = 0) -> tuple[float, float, float]:
    """(difference, low, high) in percentage points of ``row`` minus ``ref`` over their seeds."""
    if sorted(row["by_seed"]) != sorted(ref["by_seed"]):
        raise ValueError(f"{row['label']} and {ref['label']} were evaluated on different seeds")
    seeds = sorted(ref["by_seed"])
    a = np.array([[row["by_seed"][s] for s in seeds]], dtype=float)
    b = np.array([[ref["by_seed"][s] for s in seeds]], dtype=float)
    low, high = interval(paired_replicates(a, b, np.random.default_rng(seed)))
    return 100 * float(a.mean() - b.mean()), 100 * low, 100 * high


def table(rows: list[dict[str, Any]], ref: dict[str, Any]) -> str:
    lines = [
        f"| policy | trainable params | train samples/s | success | protective stops "
        f"| minus {ref['label']} (pp, 95 %) |",
        "|---|---|---|---|---|---|",
    ]
    for row in [ref, *rows]:
        low, high = wilson_interval(row["successes"], row["episodes"])
        params = f"{row['trainable'] / 1e6:.3f} M" if row["trainable"] else "?"
        sps = f"{row['samples_per_s']:.0f}" if row["samples_per_s"] else "?"
        diff = "–"
        if row is not ref:
            d, lo, hi = row["paired"]
            diff = f"{d:+.0f} ({lo:+.0f}, {hi:+.0f}){' *' if excludes_zero(lo, hi) else ''}"
        lines.append(
            f"| {row['label']} | {params} | {sps} | {row['successes']}/{row['episodes']} "
            f"({100 * low:.0f}-{100 * high:.0f} %) | {row['protective_stops']} | {diff} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", required=True, metavar="LABEL=PATH")
    ap.add_argument("rows", nargs="+", metavar="LABEL=PATH")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    try:
        pairs = [s.split("=", 1) for s in [args.ref, *args.rows]]
        if any(len(p) != 2 for p in pairs):
            raise ValueError("each row is LABEL=PATH")
        ref, *rows = [load_row(label, Path(path)) for label, path in pairs]
        for row in rows:
            row["paired"] = paired(row, ref)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(table(rows, ref))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        for row in [ref, *rows]:
            row["by_seed"] = {str(k): v for k, v in row["by_seed"].items()}
        Path(args.out).write_text(json.dumps({"ref": ref, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
