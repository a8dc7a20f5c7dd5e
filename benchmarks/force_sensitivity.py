"""Does a policy's action move with the force? A counterfactual probe on demo contact events.

    python benchmarks/force_sensitivity.py --data data/pb64 --run outputs/levers/pb_force_s0 \
        [--run RUN ...] [--episodes 20] [--lag 3] [--out outputs/force_sensitivity.json]

For each demo episode the contact event is the frame ``b`` where the noise-free push force
(``observation.force_true``, fz averaged over the last 4 samples of the window) changes the most
over the next ``lag`` frames, ``a = b + lag``: on PressButton the latch giving way, on the other
tasks the largest contact transient (touching the board, the plug seating). Then:

- **expert response**: ``|label_a - label_b|`` over ``dx, dy, dz`` (the demo's own actions);
- **force-only response** (agents that read the sensor): the same images and state of frame
  ``b``, once with frame ``b``'s force window and once with frame ``a``'s;
  ``|pi(o_b, F_a) - pi(o_b, F_b)|`` of the chunk's first action, the flow noise fixed;
- **full response** (every agent): ``|pi(o_a) - pi(o_b)|``: the whole observation after the event;
- **token response** (force-distilling agents): the change of the FDM's predicted token between
  ``o_b`` and ``o_a`` over the change of the token its force encoder makes from the true windows.

The table gives each agent's mean responses and their ratio to the expert's (``1.0``: it reacts
as much as the expert; ``0``: the action does not move with the force at all). An agent whose
force-only ratio is near 0 does not use the sensor, whatever its success rate.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FZ_TAIL = 4  # window samples averaged into one force reading
TRANSLATION = slice(0, 3)


def contact_event(force_true: np.ndarray, lag: int) -> int:
    """force_true: (T, W, 6) windows -> the frame ``b`` maximising ``|fz(b + lag) - fz(b)|``."""
    fz = np.asarray(force_true)[:, -FZ_TAIL:, 2].mean(axis=1)
    if len(fz) <= lag:
        raise ValueError(f"an episode of {len(fz)} frames is too short for lag {lag}")
    return int(np.argmax(np.abs(fz[lag:] - fz[:-lag])))


def frame_obs(episode: Mapping[str, Any], t: int, force_from: int | None = None) -> dict[str, Any]:
    """The env-format observation of frame ``t`` (force window from frame ``force_from``)."""
    cams = [
        k.removeprefix("observation.images.")
        for k in episode
        if k.startswith("observation.images.")
    ]
    obs = {  # copies: the episode's arrays are read-only views
        "images": {c: np.array(episode[f"observation.images.{c}"][t]) for c in cams},
        "state": np.array(episode["observation.state"][t]),
        "instruction": episode["task"][t],
    }
    if "observation.force" in episode:
        obs["force"] = np.array(
            episode["observation.force"][t if force_from is None else force_from]
        )
    return obs


def first_action(agent: Any, obs: Mapping[str, Any], seed: int) -> np.ndarray:
    """The first action of the agent's chunk for ``obs`` with its sampling noise seeded."""
    agent.reset(seed=seed)
    return np.asarray(agent.act_chunk(obs)[0] if hasattr(agent, "act_chunk") else agent.act(obs))


def probe_episode(agent: Any, episode: Mapping[str, Any], lag: int, seed: int) -> dict[str, float]:
    """Responses at one episode's contact event (see the module docstring)."""
    b = contact_event(episode["observation.force_true"], lag)
    a = b + lag
    labels = episode["action"]
    out = {
        "event_frame": b,
        "expert": float(np.linalg.norm(labels[a, TRANSLATION] - labels[b, TRANSLATION])),
    }
    ob, oa = frame_obs(episode, b), frame_obs(episode, a)
    act_b = first_action(agent, ob, seed)
    out["full"] = _dist(first_action(agent, oa, seed), act_b)
    if "force" in getattr(agent, "requires", ()):
        out["force_only"] = _dist(
            first_action(agent, frame_obs(episode, b, force_from=a), seed), act_b
        )
    if _distills(agent):
        from fdvla_gym.force_tracking import force_tokens

        pb, ab = force_tokens(agent, {**ob, "force": episode["observation.force_true"][b]})
        pa, aa = force_tokens(agent, {**oa, "force": episode["observation.force_true"][a]})
        out["token_pred"] = float(np.linalg.norm(pa - pb))
        out["token_true"] = float(np.linalg.norm(aa - ab))
    return out


def _dist(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(x)[TRANSLATION] - np.asarray(y)[TRANSLATION]))


def _distills(agent: Any) -> bool:
    from fdvla_gym import agents

    name = getattr(agent, "name", "")
    return name in agents.available() and agents.info(name).distills_force


def summarise(rows: Sequence[Mapping[str, float]]) -> dict[str, Any]:
    """Mean responses over the episodes and their ratios to the expert's."""
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "event_frame"}
    expert = mean["expert"]
    out: dict[str, Any] = {"episodes": len(rows), "mean": mean}
    for k in ("force_only", "full"):
        if k in mean:
            out[f"{k}_ratio"] = mean[k] / expert if expert > 0 else float("nan")
    if "token_pred" in mean:
        out["token_ratio"] = mean["token_pred"] / max(mean["token_true"], 1e-12)
    return out


def probe(run: str, episodes: Sequence[Mapping[str, Any]], lag: int) -> dict[str, Any]:
    from fdvla_gym.agent_env import build_agent

    agent = build_agent(run)
    rows = [probe_episode(agent, ep, lag, seed=i) for i, ep in enumerate(episodes)]
    return {
        "run": run,
        "agent": getattr(agent, "name", run),
        **summarise(rows),
        "per_episode": rows,
    }


def _fmt(x: float | None) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.2f}"


def table(reports: Sequence[Mapping[str, Any]]) -> str:
    lines = ["| run | agent | expert Δ | force-only Δ (ratio) | full Δ (ratio) | token ratio |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in reports:
        m = r["mean"]
        fo = (
            f"{m['force_only']:.3f} ({_fmt(r.get('force_only_ratio'))})"
            if "force_only" in m
            else "–"
        )
        lines.append(f"| {Path(r['run']).name} | {r['agent']} | {m['expert']:.3f} | {fo} | "
                     f"{m['full']:.3f} ({_fmt(r.get('full_ratio'))}) | {_fmt(r.get('token_ratio'))} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a demo dataset with observation.force_true")
    ap.add_argument("--run", action="append", required=True, help="checkpoint or training run")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--lag", type=int, default=3)
    ap.add_argument("--out", default="outputs/force_sensitivity.json")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from fdvla_gym.data.reader import LeRobotV3Dataset

    try:
        ds = LeRobotV3Dataset(args.data)
        if "observation.force_true" not in ds.features:
            raise ValueError(
                f"{args.data} has no observation.force_true (collect with the F/T sensor)"
            )
        eps = [ds.get_episode(i) for i in range(min(args.episodes, ds.total_episodes))]
        reports = [probe(run, eps, args.lag) for run in args.run]
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(
        json.dumps({"data": args.data, "lag": args.lag, "reports": reports}, indent=2)
    )
    print(table(reports))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
