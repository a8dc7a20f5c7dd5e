"""The benchmark's training curves: how far each training run's loss fell, from its ``train_log.csv``.

    python benchmarks/training_curves.py [--results results] [--out outputs/benchmarks]

Reads ``<results>/checkpoints/<agent>/<task>/seed<k>/train_log.csv`` (nothing is run) and writes
``training_curves.json`` and ``training_curves.png`` (loss against step, one panel per task),
then prints one row per run: the median action loss (flow matching or diffusion; without the
FDM's distillation terms) over the first and the last 10 % of its logged
steps, their ratio, and for agents with a Force Distillation Module the share of the force
token's batch variance it explains over the last 10 % (``1 - loss_dist / target_var``, median).
A run still training shows the steps it has logged so far.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np


def read_log(path: Path) -> dict[str, np.ndarray]:
    """The columns of one ``train_log.csv`` as float arrays (empty cells: NaN)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    names = rows[0].keys() if rows else ()
    return {n: np.array([float(r[n]) if r[n] else np.nan for r in rows]) for n in names}


def summarise(log: dict[str, np.ndarray]) -> dict[str, Any] | None:
    """First/last-10 % median losses of one run (``None`` for a log without rows)."""
    if "step" not in log or len(log["step"]) == 0:
        return None
    n = len(log["step"])
    k = max(1, n // 10)
    # the action loss alone (the FDM agents' total adds their distillation terms)
    action = log.get("loss_flow", log["loss"])
    first, last = float(np.median(action[:k])), float(np.median(action[-k:]))
    row = {"steps": int(log["step"][-1]), "loss_first": first, "loss_last": last,
           "loss_ratio": last / first if first else None,
           "train_s": float(log["elapsed_s"][-1]) if "elapsed_s" in log else None}  # fmt: skip
    if "loss_dist" in log and "target_var" in log:
        explained = 1.0 - log["loss_dist"][-k:] / np.maximum(log["target_var"][-k:], 1e-12)
        row["fdm_explained"] = float(np.median(explained))
    return row


def collect(results: Path) -> list[dict[str, Any]]:
    """One row per training run under ``results/checkpoints`` (agent, task, seed, summary;
    ``"log"``: its columns, for the plot)."""
    rows = []
    for path in sorted((results / "checkpoints").glob("*/*/seed*/train_log.csv")):
        agent, task, seed = path.parts[-4], path.parts[-3], int(path.parts[-2][4:])
        log = read_log(path)
        summary = summarise(log)
        if summary:
            rows.append({"agent": agent, "task": task, "seed": seed, **summary, "log": log})
    return rows


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Loss (log scale) against step, one panel per task, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for r in (r for r in rows if r["task"] == task):
            log = r["log"]
            ax.plot(
                log["step"],
                log.get("loss_flow", log["loss"]),
                label=f"{r['agent']} s{r['seed']}",
                lw=0.8,
            )
        ax.set(title=task, xlabel="step", ylabel="action loss", yscale="log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt(x: float | None, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--out", type=Path, default=Path("outputs/benchmarks"))
    args = parser.parse_args()
    rows = collect(args.results)
    if not rows:
        raise SystemExit(f"no train_log.csv under {args.results / 'checkpoints'}")
    args.out.mkdir(parents=True, exist_ok=True)
    table = [{k: v for k, v in r.items() if k != "log"} for r in rows]
    (args.out / "training_curves.json").write_text(json.dumps(table, indent=1))
    plot(rows, args.out / "training_curves.png")
    print(
        "| agent | task | seed | steps | action loss first 10% | last 10% | last/first | FDM explains | train s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['agent']} | {r['task']} | {r['seed']} | {r['steps']} | {r['loss_first']:.4f} | "
              f"{r['loss_last']:.4f} | {_fmt(r['loss_ratio'], '.2f')} | "
              f"{_fmt(r.get('fdm_explained'), '.0%')} | {_fmt(r['train_s'], '.0f')} |")  # fmt: skip
    print(f"wrote {args.out / 'training_curves.json'} and {args.out / 'training_curves.png'}")


if __name__ == "__main__":
    main()
