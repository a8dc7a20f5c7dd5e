"""How often does a PressButton policy's sampled action lift before the latch has given?

    python benchmarks/premature_lift.py --data data/pb64_dartA20 --run RUN [--run RUN ...] \
        [--episodes 10] [--samples 8] [--set sample_noise_scale=0.5] [--out outputs/lift.json]

On each demo episode the latch is the contact event ``b`` of :mod:`fdvla_gym.force_sensitivity`
(the frame before the largest change of the noise-free push force over 3 frames). Every contact
frame (true push force above ``--contact-n``) up to ``b`` is a *press* frame, the 6 frames after
it are *release* frames. The policy predicts ``--samples`` chunks per frame with its flow noise seeded
0..K-1 (the dataset's own images, state and force); a sample lifts when its first action's z
is positive. The table gives the mean lift probability per press frame, the share of press
frames with any lifting sample, and the release frames' lift probability beside the expert's.
A policy that replans every step queries ~50 press frames per press, so a per-query lift
probability of 1 % already lets go early in about 40 % of presses.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.force_sensitivity import FZ_TAIL, contact_event, first_action, frame_obs

Z = 2  # the action's z, the press / lift axis
RELEASE_FRAMES = 6  # frames after the latch event counted as release frames


def lift_rates(
    agent: Any, episodes: Sequence[Mapping[str, Any]], samples: int, contact_n: float = 3.0
) -> dict[str, Any]:
    """Lift probabilities on press and release frames (see the module docstring)."""
    press, release, expert_press, expert_release = [], [], [], []
    for ep in episodes:
        force = np.asarray(ep["observation.force_true"])
        event = contact_event(force, lag=3)
        push = np.abs(force[:, -FZ_TAIL:, 2].mean(axis=1))
        pressing = [t for t in range(event + 1) if push[t] > contact_n]
        after = list(range(event + 1, min(event + 1 + RELEASE_FRAMES, len(push))))
        for t in pressing + after:
            obs = frame_obs(ep, t)
            lifts = [first_action(agent, obs, seed=s)[Z] > 0 for s in range(samples)]
            expert = float(ep["action"][t][Z] > 0)
            if t <= event:
                press.append(float(np.mean(lifts)))
                expert_press.append(expert)
            else:
                release.append(float(np.mean(lifts)))
                expert_release.append(expert)
    return {
        "press_frames": len(press),
        "press_lift_probability": float(np.mean(press)) if press else None,
        "press_frames_with_a_lift": float(np.mean(np.array(press) > 0)) if press else None,
        "expert_press_lifts": float(np.mean(expert_press)) if press else None,
        "release_frames": len(release),
        "release_lift_probability": float(np.mean(release)) if release else None,
        "expert_release_lifts": float(np.mean(expert_release)) if release else None,
    }


def _f(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def table(reports: Sequence[Mapping[str, Any]]) -> str:
    lines = ["| run | acting | press frames | lift p per press frame | press frames with a lift | "
             "release lift p (expert) |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in reports:
        lines.append(f"| {Path(r['run']).name} | {r['acting'] or '–'} | {r['press_frames']} | "
                     f"{_f(r['press_lift_probability'])} | {_f(r['press_frames_with_a_lift'])} | "
                     f"{_f(r['release_lift_probability'])} ({_f(r['expert_release_lifts'])}) |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="PressButton demos with observation.force_true")
    ap.add_argument("--run", action="append", required=True, help="checkpoint or training run")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--contact-n", type=float, default=3.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an acting setting over the checkpoints' (e.g. sample_noise_scale=0.5)")  # fmt: skip
    ap.add_argument("--out", default="outputs/premature_lift.json")
    args = ap.parse_args(argv)
    import torch

    from fdvla_gym.agent_env import build_agent
    from fdvla_gym.cli import parse_overrides
    from fdvla_gym.force_sensitivity import demo_episodes

    torch.set_num_threads(1)
    try:
        acting = parse_overrides(args.set)
        eps = demo_episodes(args.data, args.episodes)
        reports = [{"run": run, "acting": acting,
                    **lift_rates(build_agent(run, **acting), eps, args.samples, args.contact_n)}
                   for run in args.run]  # fmt: skip
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"data": args.data, "reports": reports}, indent=2))
    print(table(reports))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
