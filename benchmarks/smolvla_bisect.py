"""One bisection step of our SmolVLA against LeRobot's: train with config overrides, evaluate.

    python benchmarks/smolvla_bisect.py --name base --data data/pb64 --task PressButton
    python benchmarks/smolvla_bisect.py --name pad --set loss_on_padding=true --data data/pb64

Trains ``--agent`` (default ``smolvla``) at the ``cpu`` preset with the ``--set`` config
overrides (JSON values: ``--set expert_intermediate=256 --set causal_actions=true``), one torch
thread, into ``--out/<name>`` (an interrupted run resumes from its last checkpoint; a finished
one is not trained again), then evaluates it on ``--episodes`` seeds from 100000 with
``--force-sensor`` (default ``none``: the sensor-free profile). Writes ``<name>/bisect.json``
(overrides, trainable parameters, train samples/s, successes, protective stops, the per-seed
successes for paired comparisons) and prints one line. The same name and overrides give the
same numbers (the training is seeded; evaluation seeds are fixed). ``--weights-from RUN``
trains nothing: the run evaluates RUN's final weights with acting-only overrides (replanning:
``--set n_action_steps=2``, ``--set n_action_steps=1 --set temporal_ensemble_coeff=0.01``;
sampling: ``--set sample_noise_scale=0``).

The lever table's ``base`` is the earlier cpu recipe, so a run trains with :data:`BASE_RECIPE`
under its ``--set`` overrides: the settings the cpu preset has gained since (the 4-px random
shift, replanning every step, 5 flow steps, chunks of 2) are off unless a lever sets them
(``--set random_shift_px=4`` is ``shift4``, ``--set chunk_size=2`` ``ch2``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from fdvla_gym.agents.vla.config import ACTING_FIELDS
from fdvla_gym.cli import parse_overrides


def train_run(args: argparse.Namespace, overrides: dict[str, Any], run: Path) -> dict[str, Any]:
    """Train (or resume, or skip when finished); returns {"samples_per_s", "trainable"}."""
    from fdvla_gym.train import train_agent
    from fdvla_gym.train.layout import latest_checkpoint

    done = run / "train_summary.json"
    if done.is_file():
        return json.loads(done.read_text())
    resume = latest_checkpoint(run) is not None
    result = train_agent(args.agent, args.data, preset="cpu", steps=args.steps, out_dir=run,
                         resume=resume, seed=args.seed, progress=False, **overrides)  # fmt: skip
    counts = result["agent"].parameter_counts()
    summary = {
        "step": result["step"],
        "trainable": counts["trainable"],
        "elapsed_s": result["elapsed_s"],
        # over the whole run, resumed parts included (each part's own seconds are summed)
        "samples_per_s": result["step"] * args.batch_size / result["elapsed_s"],
    }
    done.write_text(json.dumps(summary, indent=2))
    return summary


# what the cpu preset changed since the lever table's base recipe, undone for every run
BASE_RECIPE: dict[str, Any] = {
    "random_shift_px": 0,
    "random_shift_cameras": None,
    "n_action_steps": 5,
    "num_steps": 10,
    "chunk_size": 16,  # the preset's chunk of 2 is the lever ch2
}
ACTING_KEYS = ACTING_FIELDS  # what --weights-from may change


def copy_weights(src: Path, run: Path, overrides: dict[str, Any]) -> None:
    """``--weights-from``: ``run`` gets ``src``'s final checkpoint and training summary with the
    acting-only ``overrides`` written into the checkpoint's config (the same weights, another
    replanning rule; training never reads these keys)."""
    from fdvla_gym.agents.base import write_checkpoint_config
    from fdvla_gym.train.layout import latest_checkpoint

    if (run / "train_summary.json").is_file():
        return
    bad = sorted(set(overrides) - set(ACTING_KEYS))
    if bad:
        raise ValueError(f"--weights-from takes only acting overrides {ACTING_KEYS}, not {bad}")
    last = latest_checkpoint(src)
    if last is None or not (src / "train_summary.json").is_file():
        raise ValueError(f"--weights-from {src}: not a finished run")
    shutil.copytree(last, run / "checkpoints" / last.name, dirs_exist_ok=True)
    link = run / "checkpoints" / "last"
    if not link.is_symlink():
        link.symlink_to(last.name)
    agent_dir = run / "checkpoints" / last.name / "agent"
    cfg = json.loads((agent_dir / "config.json").read_text())
    write_checkpoint_config(agent_dir, cfg["agent"], {**cfg["config"], **overrides},
                            files=list(cfg["files"]))  # fmt: skip
    shutil.copy(src / "train_summary.json", run / "train_summary.json")


def dagger_run(args: argparse.Namespace, overrides: dict[str, Any], run: Path) -> dict[str, Any]:
    """``--dagger-rounds``: DAgger rounds from the trained run (fdvla_gym.train.dagger); the
    evaluated policy is the last round's. Returns {"policy", "dagger_train_s"}."""
    from fdvla_gym.train.dagger import dagger

    state = dagger(str(run), args.data, args.task, run / "dagger", rounds=args.dagger_rounds,
                   episodes=args.dagger_episodes, preset="cpu", steps=args.steps, seed=args.seed,
                   overrides=overrides, progress=False)  # fmt: skip
    train_s = sum(r["train"]["elapsed_s"] for r in state["rounds"].values())
    return {"policy": state["last_round"], "dagger_train_s": train_s}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", required=True)
    ap.add_argument("--agent", default="smolvla")
    ap.add_argument("--data", default="data/pb64")
    ap.add_argument("--task", default="PressButton")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--force-sensor", default="none")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="outputs/bisect")
    ap.add_argument(
        "--dagger-rounds",
        type=int,
        default=0,
        help="then this many DAgger rounds (--data must be a 'collect --noise' set)",
    )
    ap.add_argument("--dagger-episodes", type=int, default=20, help="learner episodes per round")
    ap.add_argument(
        "--weights-from",
        type=Path,
        default=None,
        metavar="RUN",
        help="no training: evaluate RUN's final weights with acting-only --set overrides "
        f"({', '.join(ACTING_KEYS)})",
    )
    args = ap.parse_args(argv)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    from fdvla_gym.data.errors import DatasetError
    from fdvla_gym.evaluate import evaluate

    run = Path(args.out) / args.name
    try:
        if args.weights_from is not None:
            copy_weights(args.weights_from, run, overrides)
        recipe = {**BASE_RECIPE, **overrides, "batch_size": args.batch_size}
        summary = train_run(args, recipe, run)
        policy = str(run)
        if args.dagger_rounds:
            extra = dagger_run(args, recipe, run)
            policy = extra.pop("policy")
            summary = {
                **summary,
                **extra,
                "elapsed_s": summary["elapsed_s"] + extra["dagger_train_s"],
            }
        t0 = time.perf_counter()
        report = evaluate(policy, args.task, episodes=args.episodes,
                          force_sensor=args.force_sensor, out=run / "eval")  # fmt: skip
        eval_s = time.perf_counter() - t0
    except (OSError, ValueError, KeyError, TypeError, DatasetError) as err:  # bad input
        print(f"error: {err}", file=sys.stderr)
        return 2
    episodes = report["per_episode"]
    result = {
        "name": args.name, "agent": args.agent, "task": args.task, "overrides": overrides,
        "seed": args.seed, "data": str(args.data), "steps": args.steps, "eval_s": eval_s,
        "weights_from": None if args.weights_from is None else str(args.weights_from),
        **summary, "successes": report["successes"], "episodes": report["episodes"],
        "wilson_95": report["wilson_95"],
        "protective_stops": sum(bool(e["metrics"].get("protective_stop")) for e in episodes),
        "success_by_seed": {str(e["seed"]): bool(e["success"]) for e in episodes},
    }  # fmt: skip
    (run / "bisect.json").write_text(json.dumps(result, indent=2))
    print(f"{args.name}: {result['successes']}/{result['episodes']} success, "
          f"{result['protective_stops']} protective stops, "
          f"{summary.get('samples_per_s') or float('nan'):.0f} samples/s, "
          f"{summary['trainable'] / 1e6:.3f} M trainable, overrides {overrides}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
