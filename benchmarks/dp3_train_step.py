"""DP3 training step time with and without the FPS cache, and whether the two runs are identical.

DP3 samples every training cloud (1024 points -> 512) by farthest-point sampling; the sampling is
deterministic, so :class:`~fdvla_gym.agents.dp3.DP3Agent` caches each distinct cloud's result
(``fps_cache``). This trains the cpu-preset DP3 twice on the first ``--episodes`` demos of a
dataset (so the run spans several epochs and the cache is mostly hit, as in a full cpu-preset
training: 6000 steps of 16 over ~4300 frames is ~22 epochs), once with the cache and once without,
from the same seed, and reports the median step time of each (from the train log's
``samples_per_s``, after the first epoch) and whether the logged losses are bitwise equal.

Writes ``outputs/benchmarks/dp3_train_step.json`` and prints a table.

    python benchmarks/dp3_train_step.py --data results/data/InsertPlug
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
from pathlib import Path
from statistics import median

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _train(data: Path, episodes: int, steps: int, out: Path, cache: bool) -> list[dict]:
    import torch

    from fdvla_gym.agents.dp3.policy import DP3Agent
    from fdvla_gym.train import train_agent

    torch.set_num_threads(1)
    DP3Agent.fps_cache = cache  # this process trains one agent at a time
    result = train_agent("dp3", data, preset="cpu", steps=steps, out_dir=out, seed=0,
                         episodes=list(range(episodes)), save_every=steps, log_every=10,
                         progress=False)  # fmt: skip
    with open(result["log"]) as f:
        rows = list(csv.DictReader(f))
    return [{"step": int(r["step"]), "loss": r["loss"], "samples_per_s": float(r["samples_per_s"])}
            for r in rows]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("results/data/InsertPlug"))
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("outputs/benchmarks"))
    args = ap.parse_args()
    if not (args.data / "meta" / "info.json").is_file():
        raise SystemExit(f"error: no dataset at {args.data} (run the cpu benchmark or collect one)")
    from fdvla_gym.data import LeRobotV3Dataset
    from fdvla_gym.train.presets import train_preset

    total = LeRobotV3Dataset(args.data).total_episodes
    if not 1 <= args.episodes <= total:
        raise SystemExit(f"error: --episodes must be 1..{total} (the dataset's episodes)")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for cache in (True, False):
            name = "cache" if cache else "no_cache"
            results[name] = _train(args.data, args.episodes, args.steps, Path(tmp) / name, cache)
    frames = int(LeRobotV3Dataset(args.data).episodes["length"].iloc[: args.episodes].sum())
    batch = train_preset("cpu").batch_size
    first_epoch_steps = -(-frames // batch)
    summary = {"data": str(args.data), "episodes": args.episodes, "frames": frames,
               "batch_size": batch, "steps": args.steps, "losses_identical":
               [r["loss"] for r in results["cache"]] == [r["loss"] for r in results["no_cache"]]}  # fmt: skip
    print(f"{'mode':10s} {'median step ms (after epoch 1)':>32s}")
    for name, rows in results.items():
        later = [r["samples_per_s"] for r in rows if r["step"] > first_epoch_steps]
        summary[f"{name}_step_ms"] = 1000 * batch / median(later)
        print(f"{name:10s} {summary[f'{name}_step_ms']:32.1f}")
    summary["speedup"] = summary["no_cache_step_ms"] / summary["cache_step_ms"]
    print(
        f"speed-up {summary['speedup']:.2f}x; logged losses identical: {summary['losses_identical']}"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dp3_train_step.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {args.out / 'dp3_train_step.json'}")


if __name__ == "__main__":
    main()
