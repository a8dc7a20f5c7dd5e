"""Where a training step's time goes, in samples/s per core, and this tree against a git ref.

    python benchmarks/train_profile.py --data data/pb64 [--agent smolvla] [--steps 200]
        [--set random_shift_px=4] [--repeats 3] [--compare-ref main] [--out outputs/benchmarks]

Each round trains ``--agent`` at the ``cpu`` preset from scratch for ``--steps`` optimiser steps
(batch 16, one torch thread) in a fresh subprocess and times every phase of the step with the
process's CPU time (robust to other load on a shared machine): ``data`` (from the end of one step to
the start of the next: the loader's next batch and the loop's logging), ``loss`` (the forward pass, augmentation and noise included), ``backward``, ``clip``
(gradient norm clipping), ``optimizer`` (AdamW and the schedule). The first 20 steps are not
counted (allocator warm-up). ``--compare-ref REF`` runs the same rounds on the code of a git ref
(a temporary ``git worktree``), alternating which goes first, and prints both medians and their
ratio. Writes ``train_profile.json``; every number is a median over the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PHASES = ("data", "loss", "backward", "clip", "optimizer")
WARMUP_STEPS = 20


def measure(args: argparse.Namespace) -> dict[str, float]:
    """One round in this process: {phase: CPU seconds per step, "samples_per_s": per core}."""
    import torch

    torch.set_num_threads(1)
    import fdvla_gym.train.loop as loop
    from fdvla_gym.cli import parse_overrides
    from fdvla_gym.train import train_agent

    spent = {p: 0.0 for p in PHASES}
    counted = {"steps": 0}

    def timed_step(run, batch):  # the body of loop._optimizer_step, phase by phase
        marks = [time.process_time()]
        losses = run.agent.compute_loss(batch, run.wrapped)
        marks.append(time.process_time())
        run.optimizer.zero_grad(set_to_none=True)
        run.acc.backward(losses["loss"])
        marks.append(time.process_time())
        grad_norm = run.acc.clip_grad_norm_(run.params, float(run.cfg["grad_clip_norm"]))
        marks.append(time.process_time())
        run.optimizer.step()
        run.agent.after_optimizer_step()
        run.scheduler.step()
        marks.append(time.process_time())
        counted["steps"] += 1
        if counted["steps"] > WARMUP_STEPS:
            spent["data"] += marks[0] - counted.pop("fetched", marks[0])
            for phase, t0, t1 in zip(PHASES[1:], marks, marks[1:]):
                spent[phase] += t1 - t0
        counted["fetched"] = time.process_time()
        return losses, grad_norm

    loop._optimizer_step = timed_step
    with tempfile.TemporaryDirectory(prefix="train_profile_") as tmp:
        train_agent(args.agent, args.data, preset="cpu", steps=args.steps, out_dir=tmp,
                    seed=0, progress=False, batch_size=16, save_every=args.steps,
                    **parse_overrides(args.set))  # fmt: skip
    n = counted["steps"] - WARMUP_STEPS
    per_step = {p: s / n for p, s in spent.items()}
    return {**per_step, "samples_per_s": 16 / sum(per_step.values())}


def _run_worker(root: Path, args: argparse.Namespace) -> dict[str, float]:
    """One round in a subprocess that imports ``fdvla_gym`` from ``root``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--data", args.data,
           "--agent", args.agent, "--steps", str(args.steps)]  # fmt: skip
    for s in args.set:
        cmd += ["--set", s]
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"worker on {root} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def rounds(args: argparse.Namespace) -> dict[str, list[dict[str, float]]]:
    """``--repeats`` rounds of this tree, interleaved with ``--compare-ref``'s when given."""
    out: dict[str, list[dict[str, float]]] = {"new": []}
    with tempfile.TemporaryDirectory(prefix="train_profile_ref_") as tmp:
        trees = [("new", REPO)]
        if args.compare_ref:
            tree = Path(tmp) / "ref"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree),
                            args.compare_ref], check=True, capture_output=True)  # fmt: skip
            trees.insert(0, ("ref", tree))
            out["ref"] = []
        try:
            for i in range(args.repeats):
                for name, root in trees if i % 2 == 0 else trees[::-1]:
                    out[name].append(_run_worker(root, args))
                print(f"round {i + 1}/{args.repeats} done", file=sys.stderr, flush=True)
        finally:
            if args.compare_ref:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                                str(tree)], check=False)  # fmt: skip
    return out


def print_table(medians: dict[str, dict[str, float]]) -> None:
    names = list(medians)
    print("| phase (ms per step) | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for p in PHASES:
        print(f"| {p} | " + " | ".join(f"{medians[n][p] * 1e3:.1f}" for n in names) + " |")
    print("| **samples/s per core** | "
          + " | ".join(f"{medians[n]['samples_per_s']:.1f}" for n in names) + " |")  # fmt: skip
    if "ref" in medians:
        ratio = medians["new"]["samples_per_s"] / medians["ref"]["samples_per_s"]
        print(f"new / ref = {ratio:.2f}x")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/pb64")
    ap.add_argument("--agent", default="smolvla")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare-ref", default=None, metavar="REF")
    ap.add_argument("--out", default="outputs/benchmarks")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.steps <= WARMUP_STEPS:
        ap.error(f"--steps must be > {WARMUP_STEPS} (the uncounted warm-up)")
    if args.worker:
        print(json.dumps(measure(args)))
        return 0
    out = Path(args.out)
    try:  # before the minutes of measuring, not after
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        ap.error(f"--out {out}: {err.strerror}")
    runs = rounds(args)
    medians = {n: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for n, rs in runs.items()}
    result = {"agent": args.agent, "data": args.data, "steps": args.steps, "set": args.set,
              "compare_ref": args.compare_ref, "rounds": runs, "median": medians}  # fmt: skip
    (out / "train_profile.json").write_text(json.dumps(result, indent=2))
    print_table(medians)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
