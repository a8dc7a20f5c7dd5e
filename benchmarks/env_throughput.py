"""Env throughput per task: state-only and RGB (two cameras) control steps/s, and the env's
overhead over the raw PyBullet work (stepping + rendering) it performs, measured in the same run;
plus resident-memory growth over 200 resets.

    python benchmarks/env_throughput.py [--steps 1200] [--rgb-steps 100] [--image-sizes 64 128]
        [--repeats 5] [--compare-ref main] [--out outputs/benchmarks]

``--compare-ref REF`` measures this tree against the code of a git ref in one run: the ref is
checked out in a temporary ``git worktree`` and each round runs one subprocess per tree (this
script with ``PYTHONPATH`` on that tree), alternating which goes first, so a busy machine slows
both alike; the table gives the medians over the rounds and their ratio. Runs are timed by the
process's CPU time (``--clock cpu``, steps/s per core; ``--clock wall`` for wall time), which
other load on the machine disturbs much less than wall time. Run it on an otherwise
idle machine, pinned to one core for the one-core target, e.g.
``OMP_NUM_THREADS=1 taskset -c 0 nice -n 10 python benchmarks/env_throughput.py --compare-ref main``.
Writes ``env_throughput.json`` and prints a table; every number is a median over the rounds.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

import fdvla_gym  # noqa: E402, F401
from fdvla_gym import ENV_IDS  # noqa: E402
from fdvla_gym.envs.sensors import MAIN_CAMERA, WRIST_CAMERA  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# what a run is timed with: "cpu" (this process's CPU time: steps/s per core, robust to other
# load on a shared machine) or "wall"; set by --clock
CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}
clock = CLOCKS["cpu"]


def env_steps_per_second(env_id: str, obs_mode: str, steps: int, image_size: int = 128) -> float:
    env = gym.make(env_id, obs_mode=obs_mode, image_size=image_size, max_episode_steps=None)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(steps, 7))
    start = clock()
    for action in actions:
        env.step(action)
    elapsed = clock() - start
    env.close()
    return steps / elapsed


def raw_pybullet_seconds_per_step(
    env_id: str, obs_mode: str, steps: int, image_size: int = 128
) -> float:
    """The PyBullet calls one env step cannot avoid: stepSimulation x substeps and the renders.

    Uses the env's own sim (same scene) but bypasses the env: no controller maths, no sensor
    model, no observation assembly. The arm holds its settled gravity-compensation torques so
    the scene (and so the rendering cost) matches the env's instead of the arm collapsing.
    """
    env = gym.make(env_id, obs_mode=obs_mode, image_size=image_size, max_episode_steps=None)
    env.reset(seed=0)
    inner = env.unwrapped
    sim = inner.sim
    robot = inner.robot
    sim.set_torques(robot.body, robot.arm_joints, robot.last_torques)
    start = clock()
    for _ in range(steps):
        for _ in range(inner.substeps):
            sim.step()
        if obs_mode != "state":
            for spec in (MAIN_CAMERA, WRIST_CAMERA):
                eye, target, up = inner._camera_pose(spec)
                sim.render(
                    eye, target, up, spec.fov_deg, image_size, image_size, spec.near, spec.far
                )
    elapsed = clock() - start
    env.close()
    return elapsed / steps


def reset_memory_growth_mb(env_id: str, resets: int = 200) -> float:
    env = gym.make(env_id, obs_mode="state")
    env.reset(seed=0)
    gc.collect()
    before = psutil.Process().memory_info().rss
    for seed in range(resets):
        env.reset(seed=seed)
        env.step(np.zeros(7))
    gc.collect()
    after = psutil.Process().memory_info().rss
    env.close()
    return (after - before) / 2**20


def measure_round(steps: int, rgb_steps: int, image_sizes: list[int]) -> dict[str, dict]:
    """One round over every task: steps/s of the env and of its raw PyBullet work, per mode."""
    out: dict[str, dict] = {}
    for env_id in ENV_IDS:
        r = {
            "state": env_steps_per_second(env_id, "state", steps),
            "raw_state": 1.0 / raw_pybullet_seconds_per_step(env_id, "state", steps),
        }
        for size in image_sizes:
            r[f"rgb{size}"] = env_steps_per_second(env_id, "rgb", rgb_steps, size)
            r[f"raw_rgb{size}"] = 1.0 / raw_pybullet_seconds_per_step(
                env_id, "rgb", rgb_steps, size
            )
        out[env_id] = r
    return out


def _run_worker(root: Path, args: argparse.Namespace) -> dict[str, dict]:
    """One round in a subprocess that imports ``fdvla_gym`` from ``root``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(root),
           "--steps", str(args.steps), "--rgb-steps", str(args.rgb_steps),
           "--image-sizes", *map(str, args.image_sizes), "--clock", args.clock]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"worker on {root} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _worker_main(root: str, args: argparse.Namespace) -> None:
    """``--worker ROOT``: check that the package comes from ROOT, measure one round, print it."""
    here = Path(fdvla_gym.__file__).resolve()
    if not here.is_relative_to(Path(root).resolve()):
        raise SystemExit(f"fdvla_gym imported from {here}, not from {root}")
    print(json.dumps(measure_round(args.steps, args.rgb_steps, args.image_sizes)))


def compare_rounds(ref: str, args: argparse.Namespace) -> dict[str, list[dict]]:
    """Interleaved rounds of ``ref`` (a temporary git worktree) and this tree."""
    rounds: dict[str, list[dict]] = {"ref": [], "new": []}
    with tempfile.TemporaryDirectory(prefix="env_throughput_ref_") as tmp:
        tree = Path(tmp) / "ref"
        git = ["git", "-C", str(REPO)]
        subprocess.run([*git, "worktree", "add", "--detach", str(tree), ref], check=True,
                       capture_output=True)  # fmt: skip
        try:
            for i in range(args.repeats):
                order = [("ref", tree), ("new", REPO)]
                for name, root in order if i % 2 == 0 else order[::-1]:
                    rounds[name].append(_run_worker(root, args))
                print(f"round {i + 1}/{args.repeats} done", file=sys.stderr, flush=True)
        finally:
            subprocess.run([*git, "worktree", "remove", "--force", str(tree)], check=False)
    return rounds


def _medians(rounds: list[dict]) -> dict[str, dict[str, float]]:
    """Per task and quantity, the median over rounds."""
    return {
        env_id: {k: statistics.median(r[env_id][k] for r in rounds) for k in rounds[0][env_id]}
        for env_id in rounds[0]
    }


def _overheads(m: dict[str, float], image_sizes: list[int]) -> dict[str, float]:
    """Extra time per step the env spends beyond the raw PyBullet work, as a fraction of it."""
    out = {"state_overhead": m["raw_state"] / m["state"] - 1.0}
    for size in image_sizes:
        out[f"rgb{size}_overhead"] = m[f"raw_rgb{size}"] / m[f"rgb{size}"] - 1.0
    return out


def print_comparison(ref: dict, new: dict, image_sizes: list[int]) -> dict:
    """Table of ref / new steps/s and their ratio per task and mode; returns the summary."""
    modes = ["state", *(f"rgb{s}" for s in image_sizes)]
    header = f"{'env':30s} {'mode':>7s} {'ref st/s':>9s} {'new st/s':>9s} {'ratio':>6s} " \
             f"{'raw st/s':>9s} {'ref ovh':>8s} {'new ovh':>8s}"  # fmt: skip
    print(header)
    print("-" * len(header))
    summary: dict = {}
    for env_id in new:
        ref_ovh, new_ovh = (
            _overheads(ref[env_id], image_sizes),
            _overheads(new[env_id], image_sizes),
        )
        for mode in modes:
            a, b = ref[env_id][mode], new[env_id][mode]
            row = {"ref_steps_per_s": a, "new_steps_per_s": b, "ratio": b / a,
                   "raw_steps_per_s": new[env_id][f"raw_{mode}"],
                   "ref_overhead": ref_ovh[f"{mode}_overhead"],
                   "new_overhead": new_ovh[f"{mode}_overhead"]}  # fmt: skip
            summary.setdefault(env_id, {})[mode] = row
            print(f"{env_id:30s} {mode:>7s} {a:9.1f} {b:9.1f} {b / a:6.2f} "
                  f"{row['raw_steps_per_s']:9.1f} {row['ref_overhead']:8.1%} "
                  f"{row['new_overhead']:8.1%}")  # fmt: skip
    return summary


def print_single(medians: dict, image_sizes: list[int], resets: int) -> dict:
    """Table of one tree's steps/s, raw PyBullet steps/s and overheads; returns the summary."""
    header = f"{'env':30s} {'mode':>7s} {'st/s':>9s} {'raw st/s':>9s} {'overhead':>9s}"
    print(header)
    print("-" * len(header))
    summary: dict = {}
    for env_id, m in medians.items():
        ovh = _overheads(m, image_sizes)
        summary[env_id] = {"reset_rss_growth_mb": reset_memory_growth_mb(env_id, resets)}
        for mode in ["state", *(f"rgb{s}" for s in image_sizes)]:
            summary[env_id][mode] = {"steps_per_s": m[mode], "raw_steps_per_s": m[f"raw_{mode}"],
                                     "overhead": ovh[f"{mode}_overhead"]}  # fmt: skip
            print(f"{env_id:30s} {mode:>7s} {m[mode]:9.1f} {m[f'raw_{mode}']:9.1f} "
                  f"{ovh[f'{mode}_overhead']:9.1%}")  # fmt: skip
        print(f"{env_id:30s} {resets} resets: {summary[env_id]['reset_rss_growth_mb']:.1f} MB RSS")
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1200, help="state-only steps per run")
    parser.add_argument("--rgb-steps", type=int, default=100, help="rgb steps per run")
    parser.add_argument("--image-sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--repeats", type=int, default=5, help="rounds (per tree)")
    parser.add_argument("--resets", type=int, default=200)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="cpu",
                        help="time runs by process CPU time (default) or wall time")  # fmt: skip
    parser.add_argument("--compare-ref", default=None, metavar="REF",
                        help="git ref to measure against, in interleaved rounds")  # fmt: skip
    parser.add_argument("--out", default="outputs/benchmarks")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    global clock
    clock = CLOCKS[args.clock]
    if args.worker is not None:
        _worker_main(args.worker, args)
        return
    meta = {"cpu_count": os.cpu_count(), "affinity": sorted(os.sched_getaffinity(0)),
            "steps": args.steps, "rgb_steps": args.rgb_steps, "image_sizes": args.image_sizes,
            "repeats": args.repeats, "compare_ref": args.compare_ref, "clock": args.clock}  # fmt: skip
    if args.compare_ref:
        rounds = compare_rounds(args.compare_ref, args)
        summary = print_comparison(_medians(rounds["ref"]), _medians(rounds["new"]),
                                   args.image_sizes)  # fmt: skip
    else:
        rounds = {"new": [measure_round(args.steps, args.rgb_steps, args.image_sizes)
                          for _ in range(args.repeats)]}  # fmt: skip
        summary = print_single(_medians(rounds["new"]), args.image_sizes, args.resets)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    payload = {"meta": meta, "results": summary, "rounds": rounds}
    (out / "env_throughput.json").write_text(json.dumps(payload, indent=2))
    print(f"wrote {out / 'env_throughput.json'}")


if __name__ == "__main__":
    main()
