"""Training samples/s of our smolvla against LeRobot's SmolVLAPolicy, alternating, one core each.

    python benchmarks/train_throughput.py --data data/pb64 --steps 300 --rounds 2

Each round trains our ``smolvla`` (cpu preset, the current defaults) through
``benchmarks/smolvla_bisect.py`` and LeRobot 0.4.4's tiny SmolVLA through
``benchmarks/lerobot_smolvla.py`` in the peer venv (``tools/install_peer.sh``), ``--steps``
optimiser steps at batch 16 from scratch, one after the other in fresh processes with one torch
thread (``taskset -c --core`` when available), alternating which goes first. Both count the
seconds of their training steps, data loading included. Writes ``--out`` (JSON) and prints the
medians and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PEER_PYTHON = HERE.parent / ".venv-peer" / "bin" / "python"


def _run(cmd: list[str], core: int | None) -> None:
    if core is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core), *cmd]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def ours(data: str, steps: int, work: Path, core: int | None) -> float:
    out = work / "ours"
    shutil.rmtree(out, ignore_errors=True)
    _run([sys.executable, str(HERE / "smolvla_bisect.py"), "--name", "run", "--data", data,
          "--steps", str(steps), "--episodes", "1", "--out", str(out)], core)  # fmt: skip
    return float(json.loads((out / "run" / "train_summary.json").read_text())["samples_per_s"])


def lerobot(data: str, steps: int, work: Path, core: int | None) -> float:
    out = work / "lerobot"
    shutil.rmtree(out, ignore_errors=True)
    _run([str(PEER_PYTHON), str(HERE / "lerobot_smolvla.py"), "--data", data, "--steps",
          str(steps), "--episodes", "0", "--save-every", str(steps), "--out", str(out)], core)  # fmt: skip
    state = json.loads(next((out / "checkpoints").glob("*/training_state.json")).read_text())
    return state["samples"] / state["train_seconds"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/pb64")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--core", type=int, default=None, help="pin every run to this core")
    ap.add_argument("--out", default="outputs/benchmarks/train_throughput.json")
    args = ap.parse_args(argv)
    if not PEER_PYTHON.is_file():
        print(f"error: no peer venv at {PEER_PYTHON}; run tools/install_peer.sh", file=sys.stderr)
        return 2
    runs: dict[str, list[float]] = {"ours": [], "lerobot": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = ("ours", "lerobot") if r % 2 == 0 else ("lerobot", "ours")
            for name in order:
                fn = ours if name == "ours" else lerobot
                runs[name].append(fn(args.data, args.steps, Path(tmp), args.core))
                print(f"round {r + 1} {name}: {runs[name][-1]:.1f} samples/s", flush=True)
    medians = {k: statistics.median(v) for k, v in runs.items()}
    result = {"steps": args.steps, "batch_size": 16, "runs": runs, "median": medians,
              "ratio_ours_over_lerobot": medians["ours"] / medians["lerobot"]}  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print("| trainer | samples/s per run | median |\n|---|---|---|")
    for name, values in runs.items():
        print(f"| {name} | {', '.join(f'{v:.0f}' for v in values)} | {medians[name]:.0f} |")
    print(f"ours / lerobot = {result['ratio_ours_over_lerobot']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
