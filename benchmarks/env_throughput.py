"""Env throughput per task: control steps/s with two 128^2 RGB cameras, state-only steps/s, and
the env's overhead over the raw PyBullet work (stepping + rendering) it performs, measured in
the same run; plus resident-memory growth over 200 resets.

    python benchmarks/env_throughput.py [--steps 300] [--repeats 3] [--out outputs/benchmarks]

Run it on an otherwise idle machine, pinned to one core for the one-core target:
``taskset -c 0 python benchmarks/env_throughput.py``. Writes ``env_throughput.json`` and prints a
table; every number is a median over ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

import fdvla_gym  # noqa: E402, F401
from fdvla_gym import ENV_IDS  # noqa: E402
from fdvla_gym.envs.sensors import MAIN_CAMERA, WRIST_CAMERA  # noqa: E402


def env_steps_per_second(env_id: str, obs_mode: str, steps: int, image_size: int = 128) -> float:
    env = gym.make(env_id, obs_mode=obs_mode, image_size=image_size, max_episode_steps=None)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(steps, 7))
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    elapsed = time.perf_counter() - start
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
    start = time.perf_counter()
    for _ in range(steps):
        for _ in range(inner.substeps):
            sim.step()
        if obs_mode != "state":
            for spec in (MAIN_CAMERA, WRIST_CAMERA):
                eye, target, up = inner._camera_pose(spec)
                sim.render(
                    eye, target, up, spec.fov_deg, image_size, image_size, spec.near, spec.far
                )
    elapsed = time.perf_counter() - start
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--resets", type=int, default=200)
    parser.add_argument("--out", default="outputs/benchmarks")
    args = parser.parse_args()

    results = {}
    for env_id in ENV_IDS:
        rgb, state, raw_rgb, raw_state = [], [], [], []
        for _ in range(args.repeats):
            rgb.append(env_steps_per_second(env_id, "rgb", args.steps))
            state.append(env_steps_per_second(env_id, "state", args.steps * 4))
            raw_rgb.append(raw_pybullet_seconds_per_step(env_id, "rgb", args.steps))
            raw_state.append(raw_pybullet_seconds_per_step(env_id, "state", args.steps * 4))
        rgb_sps, state_sps = statistics.median(rgb), statistics.median(state)
        raw_rgb_s, raw_state_s = statistics.median(raw_rgb), statistics.median(raw_state)
        results[env_id] = {
            "rgb_2cam_128_steps_per_s": rgb_sps,
            "state_only_steps_per_s": state_sps,
            "raw_pybullet_rgb_steps_per_s": 1.0 / raw_rgb_s,
            "raw_pybullet_state_steps_per_s": 1.0 / raw_state_s,
            # overhead = extra time per step the env spends beyond the raw PyBullet work
            "rgb_overhead_fraction": (1.0 / rgb_sps - raw_rgb_s) / raw_rgb_s,
            "state_overhead_fraction": (1.0 / state_sps - raw_state_s) / raw_state_s,
            "reset_rss_growth_mb": reset_memory_growth_mb(env_id, args.resets),
            "repeats": args.repeats,
        }

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "cpu_count": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "steps": args.steps,
    }
    (out / "env_throughput.json").write_text(
        json.dumps({"meta": meta, "results": results}, indent=2)
    )
    header = f"{'env':30s} {'rgb st/s':>9s} {'state st/s':>10s} {'raw rgb':>8s} {'rgb ovh':>8s} {'state ovh':>9s} {'200 resets MB':>13s}"
    print(header)
    print("-" * len(header))
    for env_id, r in results.items():
        print(
            f"{env_id:30s} {r['rgb_2cam_128_steps_per_s']:9.1f} {r['state_only_steps_per_s']:10.1f} "
            f"{r['raw_pybullet_rgb_steps_per_s']:8.1f} {r['rgb_overhead_fraction']:8.1%} "
            f"{r['state_overhead_fraction']:9.1%} {r['reset_rss_growth_mb']:13.1f}"
        )
    print(f"wrote {out / 'env_throughput.json'}")


if __name__ == "__main__":
    main()
