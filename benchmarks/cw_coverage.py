"""Why does a CleanWhiteboard policy leave marks? Never reached, or reached and not rubbed off.

    python benchmarks/cw_coverage.py --run RUN [--episodes 10] [--seed-start 100000] \
        [--set n_action_steps=1] [--out outputs/cw_coverage.json]

Rolls the policy out (with the UR5e sensor when it reads force) on the evaluation seeds and, per
episode, splits the marks still on the board at the end into those the eraser's footprint
covered at some step while touching the board (> 1 N: reached, but not rubbed in the force band
for the wipe distance a mark needs) and those it never covered (never reached: the lane plan,
or where the policy thinks the marks are; how far beside the felt's closest pass in contact, across
the stroke or along it). ``partly_wiped``: left marks with some wipe distance.
Where the steps go: ``contact_steps`` (the felt on the board), ``in_band_share`` (of those, the
normal force inside the erase band) and ``median_slide_speed_mps`` (the TCP's lateral speed
while touching). ``--run scripted`` rolls the scripted force expert out on the same seeds, the
yardstick for all three. ``--plot PNG`` draws the first episodes' paths beside the expert's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

CONTACT_N = 1.0  # normal force above which the eraser touches the board
EXPERT = "scripted"  # --run: the scripted force expert instead of a checkpoint


def footprint_gaps(task: Any) -> np.ndarray:
    """(N_MARKS, 2) m: how far each mark centre lies outside the felt face, across the stroke
    (the felt's 80 mm side: world y, a lane spacing) and along it (its 50 mm side: world x, a
    stroke's end); (0, 0) under the felt. The geometry of ``task.footprint_mask``."""
    from fdvla_gym.envs.tasks.clean_whiteboard import ERASER_HALF

    tcp, quat = task.robot.tcp_pose()
    rot = task.sim.quat_to_matrix(quat)
    d = task.mark_pos - np.array([0.0, 0.0, task.board_deflection]) - tcp
    local = np.abs(np.stack([d @ rot[:, 0], d @ rot[:, 1]], axis=1))
    return np.maximum(local - np.asarray(ERASER_HALF), 0.0)


def episode_coverage(env: Any, agent: Any, seed: int, max_steps: int = 300) -> dict[str, Any]:
    """One rollout: success, steps and the left marks split by whether they were reached; for
    the never reached ones the felt's closest pass in contact (``miss_across_mm`` /
    ``miss_along_mm``: the gap across / along the stroke at the pass with the smallest gap).
    ``"trace"`` (for :func:`plot_paths`, not saved): the TCP (x, y) and normal force per step,
    the marks' (x, y) and which were erased, the board's centre."""
    from fdvla_gym.envs.tasks.clean_whiteboard import ERASE_FORCE_RANGE
    from fdvla_gym.rollout import seed_episode
    from fdvla_gym.spec import CONTROL_HZ

    seed_episode(seed)
    obs, _ = env.reset(seed=seed)
    agent.reset(seed=seed)
    task = env.unwrapped.task
    covered = np.zeros(len(task.erased), dtype=bool)
    closest = np.full((len(task.erased), 2), np.inf)  # the gaps of the closest pass in contact
    steps, done, in_band, speeds, path = 0, False, 0, [], []
    while steps < max_steps and not done:
        before = task.robot.tcp_pose()[0][:2].copy()
        obs, _, terminated, truncated, _ = env.step(agent.act(obs))
        steps, done = steps + 1, terminated or truncated
        force = task.contact_normal_force()
        path.append((*task.robot.tcp_pose()[0][:2], force))
        if force > CONTACT_N:
            covered |= task.footprint_mask()
            gaps = footprint_gaps(task)
            nearer = np.linalg.norm(gaps, axis=1) < np.linalg.norm(closest, axis=1)
            closest[nearer] = gaps[nearer]
            in_band += ERASE_FORCE_RANGE[0] <= force <= ERASE_FORCE_RANGE[1]
            speeds.append(float(np.linalg.norm(task.robot.tcp_pose()[0][:2] - before)) * CONTROL_HZ)
    left = ~task.erased
    missed = closest[left & ~covered] * 1000.0
    return {"seed": seed, "success": bool(task.is_success()), "steps": steps,
            "marks": int(left.size), "left": int(left.sum()),
            "left_reached": int((left & covered).sum()),
            "left_never_reached": int((left & ~covered).sum()),
            "partly_wiped": int((left & (task.wiped_m > 0)).sum()),
            "contact_steps": len(speeds),
            "in_band_share": in_band / len(speeds) if speeds else None,
            "median_slide_speed_mps": float(np.median(speeds)) if speeds else None,
            "miss_across_mm": _finite_or_none(missed[:, 0]),
            "miss_along_mm": _finite_or_none(missed[:, 1]),
            "trace": {"path": np.array(path), "marks": task.mark_pos[:, :2].copy(),
                      "erased": task.erased.copy(), "board": task.board_xy.copy()}}  # fmt: skip


def plot_paths(rows: list[dict[str, Any]], expert_rows: list[dict[str, Any]], out: Path) -> None:
    """One row per episode: the policy's path beside the expert's on the same seed (world y
    across, x up; the felt in contact coloured by time), marks erased (open) and left (red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(8, 3.6 * len(rows)), squeeze=False)
    for ax_row, pair in zip(axes, zip(rows, expert_rows)):
        for ax, row, who in zip(ax_row, pair, ("policy", "expert")):
            tr = row["trace"]
            path, marks, erased, board = tr["path"], tr["marks"], tr["erased"], tr["board"]
            touch = path[:, 2] > CONTACT_N
            ax.plot(path[:, 1], path[:, 0], color="0.8", lw=0.8)
            ax.scatter(path[touch, 1], path[touch, 0], c=np.flatnonzero(touch), s=4)
            ax.scatter(marks[erased, 1], marks[erased, 0], marker="s", s=16,
                       facecolors="none", edgecolors="g")  # fmt: skip
            ax.scatter(marks[~erased, 1], marks[~erased, 0], marker="s", s=16, color="r")
            ax.set_xlim(board[1] - 0.2, board[1] + 0.2)
            ax.set_ylim(board[0] - 0.15, board[0] + 0.15)
            ax.set_aspect("equal")
            ax.set_title(f"{who}, seed {row['seed']}: {row['steps']} steps, {row['left']} left",
                         fontsize=8)  # fmt: skip
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=72)
    plt.close(fig)


def _finite_or_none(values: np.ndarray) -> list[float | None]:
    """JSON-safe: ``None`` for a mark the felt never passed in contact (no gap measured)."""
    return [float(v) if np.isfinite(v) else None for v in values]


def _gaps(rows: list[dict[str, Any]], key: str) -> np.ndarray:
    return np.array([np.inf if g is None else g for r in rows for g in r.get(key, [])])


def _mm(value: float | None) -> str:
    return "–" if value is None else f"{value:.0f} mm"


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    left = sum(r["left"] for r in rows)
    reached = sum(r["left_reached"] for r in rows)
    touching = [r for r in rows if r.get("contact_steps")]
    across, along = _gaps(rows, "miss_across_mm"), _gaps(rows, "miss_along_mm")
    gap = np.hypot(across, along)  # inf: never touched the board at all
    median_gap = float(np.median(gap)) if len(gap) else None
    return {"episodes": len(rows), "successes": sum(r["success"] for r in rows),
            "marks_left": left, "left_reached": reached, "left_never_reached": left - reached,
            "share_reached": reached / left if left else None,
            "median_steps": _median([r["steps"] for r in rows]),
            "median_contact_share": _median([r["contact_steps"] / r["steps"] for r in touching]),
            "median_in_band_share": _median([r["in_band_share"] for r in touching]),
            "median_slide_speed_mps": _median([r["median_slide_speed_mps"] for r in touching]),
            "never_reached_median_gap_mm": median_gap if np.isfinite(median_gap or 0) else None,
            "never_reached_within_10mm": int((gap <= 10).sum()),
            "never_reached_within_30mm": int((gap <= 30).sum()),
            "never_reached_mostly_across": int((across > along).sum())}  # fmt: skip


def _env_and_agent(run: str, overrides: dict[str, Any]) -> tuple[Any, Any]:
    """The evaluation env (the UR5e sensor for an agent that reads force) and the agent."""
    from fdvla_gym.agent_env import agent_image_size, build_agent, joint_torque_for, make_env
    from fdvla_gym.rollout import ExpertPolicy

    if run == EXPERT:
        env = make_env("CleanWhiteboard", obs_mode="state", force_sensor="ur5e")
        return env, ExpertPolicy(env)
    if not Path(run).is_dir():
        raise ValueError(f"--run {run!r}: no such checkpoint or training run (or {EXPERT!r})")
    agent = build_agent(run, **overrides)
    sensor = "ur5e" if "force" in getattr(agent, "requires", ()) else "none"
    env = make_env("CleanWhiteboard", obs_mode="rgb", image_size=agent_image_size(agent),
                   force_sensor=sensor, joint_torque=joint_torque_for(agent))  # fmt: skip
    return env, agent


def _plot(rows: list[dict[str, Any]], out: Path) -> None:
    """:func:`plot_paths` of ``rows`` beside the scripted force expert on their seeds."""
    env, expert = _env_and_agent(EXPERT, {})
    expert_rows = [episode_coverage(env, expert, r["seed"]) for r in rows]
    env.close()
    plot_paths(rows, expert_rows, out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True,
                    help=f"checkpoint or training run; {EXPERT!r}: the scripted force expert")  # fmt: skip
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed-start", type=int, default=100000)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="outputs/cw_coverage.json")
    ap.add_argument("--plot", type=Path, help="a PNG of the first --plot-episodes episodes' paths, "
                    "each beside the scripted force expert's on the same seed")  # fmt: skip
    ap.add_argument("--plot-episodes", type=int, default=4)
    args = ap.parse_args(argv)
    import torch

    from fdvla_gym.cli import parse_overrides

    torch.set_num_threads(1)
    try:
        env, agent = _env_and_agent(args.run, parse_overrides(args.set))
        seeds = range(args.seed_start, args.seed_start + args.episodes)
        rows = [episode_coverage(env, agent, s) for s in seeds]
        env.close()
        if args.plot:
            _plot(rows[: args.plot_episodes], args.plot)
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for row in rows:
        del row["trace"]
    report = {"run": args.run, **summarise(rows), "per_episode": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"{Path(args.run).name}: {report['successes']}/{report['episodes']} erased every mark; "
          f"{report['marks_left']} marks left, {report['left_reached']} of them reached in "
          f"contact, {report['left_never_reached']} never reached; median {report['median_steps']} "
          f"steps, {report['median_contact_share']:.0%} of them touching, "
          f"{report['median_in_band_share']:.0%} of those in the erase band, sliding at "
          f"{report['median_slide_speed_mps']:.3f} m/s; the never reached ones a median "
          f"{_mm(report['never_reached_median_gap_mm'])} beside the felt's closest pass, "
          f"{report['never_reached_within_10mm']} within 10 mm, "
          f"{report['never_reached_mostly_across']} of them off across the stroke (a lane) "
          f"rather than along it (a stroke's end)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
