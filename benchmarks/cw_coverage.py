"""Why does a CleanWhiteboard policy leave marks? Never reached, or reached and not rubbed off.

    python benchmarks/cw_coverage.py --run RUN [--episodes 10] [--seed-start 100000] \
        [--set n_action_steps=1] [--out outputs/cw_coverage.json]

Rolls the policy out (with the UR5e sensor when it reads force) on the evaluation seeds and, per
episode, splits the marks still on the board at the end into those the eraser's footprint
covered at some step while touching the board (> 1 N: reached, but not rubbed in the force band
for the wipe distance a mark needs) and those it never covered (never reached: the lane plan,
or where the policy thinks the marks are). ``partly_wiped``: left marks with some wipe distance.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

CONTACT_N = 1.0  # normal force above which the eraser touches the board


def episode_coverage(env: Any, agent: Any, seed: int, max_steps: int = 300) -> dict[str, Any]:
    """One rollout: success, steps and the left marks split by whether they were reached."""
    from fdvla_gym.rollout import seed_episode

    seed_episode(seed)
    obs, _ = env.reset(seed=seed)
    agent.reset(seed=seed)
    task = env.unwrapped.task
    covered = np.zeros(len(task.erased), dtype=bool)
    steps, done = 0, False
    while steps < max_steps and not done:
        obs, _, terminated, truncated, _ = env.step(agent.act(obs))
        steps, done = steps + 1, terminated or truncated
        if task.contact_normal_force() > CONTACT_N:
            covered |= task.footprint_mask()
    left = ~task.erased
    return {"seed": seed, "success": bool(task.is_success()), "steps": steps,
            "marks": int(left.size), "left": int(left.sum()),
            "left_reached": int((left & covered).sum()),
            "left_never_reached": int((left & ~covered).sum()),
            "partly_wiped": int((left & (task.wiped_m > 0)).sum())}  # fmt: skip


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    left = sum(r["left"] for r in rows)
    reached = sum(r["left_reached"] for r in rows)
    return {"episodes": len(rows), "successes": sum(r["success"] for r in rows),
            "marks_left": left, "left_reached": reached, "left_never_reached": left - reached,
            "share_reached": reached / left if left else None}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="checkpoint or training run")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="outputs/cw_coverage.json")
    args = ap.parse_args(argv)
    import torch

    from fdvla_gym.agent_env import agent_image_size, build_agent, joint_torque_for, make_env
    from fdvla_gym.cli import parse_overrides

    torch.set_num_threads(1)
    try:
        agent = build_agent(args.run, **parse_overrides(args.set))
        sensor = "ur5e" if "force" in getattr(agent, "requires", ()) else "none"
        env = make_env("CleanWhiteboard", obs_mode="rgb", image_size=agent_image_size(agent),
                       force_sensor=sensor, joint_torque=joint_torque_for(agent))  # fmt: skip
        seeds = range(args.seed_start, args.seed_start + args.episodes)
        rows = [episode_coverage(env, agent, s) for s in seeds]
        env.close()
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    report = {"run": args.run, **summarise(rows), "per_episode": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"{Path(args.run).name}: {report['successes']}/{report['episodes']} erased every mark; "
          f"{report['marks_left']} marks left, {report['left_reached']} of them reached in "
          f"contact, {report['left_never_reached']} never reached")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
