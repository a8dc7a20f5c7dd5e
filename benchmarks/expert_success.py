"""Success rates of the scripted experts (force expert, strongest force-blind) and of random.

    python benchmarks/expert_success.py [--seeds 100] [--random-seeds 20] [--out outputs/benchmarks]

Writes ``expert_success.json`` and prints a table (success rate, 95% Wilson interval).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402

import fdvla_gym  # noqa: E402, F401
from fdvla_gym import ENV_IDS  # noqa: E402
from fdvla_gym.evaluate import wilson_interval  # noqa: E402


def rollout(env, seed: int, policy: str) -> bool:
    obs, _ = env.reset(seed=seed)
    expert = (
        env.unwrapped.make_expert(seed=seed, use_force=(policy == "force"))
        if policy != "random"
        else None
    )
    env.action_space.seed(seed)
    while True:
        action = env.action_space.sample() if expert is None else expert.act(obs)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return bool(info["is_success"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--random-seeds", type=int, default=20)
    parser.add_argument("--out", default="outputs/benchmarks")
    args = parser.parse_args()
    results = {}
    for env_id in ENV_IDS:
        env = gym.make(env_id, obs_mode="state")
        row = {}
        for policy, count in (
            ("force", args.seeds),
            ("blind", args.seeds),
            ("random", args.random_seeds),
        ):
            start = time.perf_counter()
            wins = sum(rollout(env, seed, policy) for seed in range(count))
            low, high = wilson_interval(wins, count)
            row[policy] = {"successes": wins, "episodes": count, "rate": wins / count, "wilson_95": [low, high],
                           "wall_time_s": time.perf_counter() - start}  # fmt: skip
        results[env_id] = row
        env.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "expert_success.json").write_text(json.dumps(results, indent=2))
    print(f"{'env':30s} {'force expert':>14s} {'strongest blind':>16s} {'random':>8s}")
    for env_id, row in results.items():
        cells = [
            f"{row[p]['successes']}/{row[p]['episodes']}" for p in ("force", "blind", "random")
        ]
        print(f"{env_id:30s} {cells[0]:>14s} {cells[1]:>16s} {cells[2]:>8s}")
    print(f"wrote {out / 'expert_success.json'}")


if __name__ == "__main__":
    main()
