"""Can the VLA family's vision tower localise the part? A supervised probe, image size by measurement.

    python benchmarks/localisation_probe.py --data data/ip64_dartA20 --image-size 64 --name p64
    python benchmarks/localisation_probe.py --data data/ip64_dartA20 --image-size 128 \
        --set vision_stem=conv --name c128
    python benchmarks/localisation_probe.py --table outputs/loc_probe

The policy must bring the tool over the part from what its cameras see: InsertPlug's hole has
1.5 mm of clearance per side, and a learned agent's first contact is 6-31 mm beside it. This
probe asks the vision tower alone: from the two camera images of a demo frame, regress the part's
lateral offset from the TCP, ``part_xy - tcp_xy`` (mm), the quantity an approach needs.

Frames: the dataset's episodes are replayed in the env (their seeds and executed actions; the
env is deterministic, the replay is checked against the recorded states) and rendered at
``--image-size``, so one dataset gives the same trajectories at every size. The last
``--test-episodes`` episodes are held out. Model: the agent's vision tower and connector
(:class:`~fdvla_gym.agents.vla.backbone.VLMBackbone` at the ``cpu`` preset of ``--agent``, with
the ``--set`` config overrides), then one learned query attending over the image tokens and a
linear read-out; AdamW, ``--steps`` x ``--batch-size``, DrQ's random shift when
``random_shift_px`` is set (training only). ``--tower-from RUN`` probes a trained policy's
tower instead, frozen (only the query and the read-out learn): does that policy see it?
``--target nearest_mark`` (CleanWhiteboard) regresses the offset of the unerased mark nearest
the TCP instead of the board's: can the tower find the ink left? ``--target ink_centroid``: the
mean position of the unerased marks (where the ink left lies as a whole). Writes ``--out/<name>.json`` and prints one line:
the held-out error (mm, the distance between predicted and true offset) as RMSE on the "near"
frames (the part within :data:`NEAR_MM` of the TCP: the end of the approach and all contact,
where millimetres decide) and the "far" ones (the approach), each beside its floor (predicting
the training mean offset), the median over all, samples/s. ``--table`` prints the table of
every JSON in a folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.cli import parse_overrides

# the part whose position the approach needs, as the task's params name it
# "near": frames with the part within this lateral distance of the TCP (the end of the approach
# and everything after it, where millimetres decide); "far": the approach from its start
NEAR_MM = 10.0
PART_KEYS: dict[str, tuple[str, str]] = {
    "InsertPlug": ("socket_x", "socket_y"),
    "PressButton": ("button_x", "button_y"),
    "CleanWhiteboard": ("board_x", "board_y"),
}
TARGETS = ("part", "nearest_mark", "ink_centroid")


def part_target(part_keys: tuple[str, str]) -> Callable[[Any], np.ndarray | None]:
    """The target "part": the part's position (xy, m) as the task's params name it."""
    return lambda task: np.array([task.params[k] for k in part_keys])


def nearest_mark(task: Any) -> np.ndarray | None:
    """The target "nearest_mark" (CleanWhiteboard): the unerased mark nearest the TCP (xy, m),
    what a revisit of the ink left needs; ``None`` once the board is clean (frame dropped)."""
    remaining = task.mark_pos[~task.erased, :2]
    if len(remaining) == 0:
        return None
    tcp = task.robot.tcp_pose()[0][:2]
    return remaining[np.argmin(np.linalg.norm(remaining - tcp, axis=1))]


def ink_centroid(task: Any) -> np.ndarray | None:
    """The target "ink_centroid" (CleanWhiteboard): the mean position of the unerased marks
    (xy, m), where the ink left lies as a whole (the route's scale); ``None`` once clean."""
    remaining = task.mark_pos[~task.erased, :2]
    return remaining.mean(axis=0) if len(remaining) else None


def replay_episode(env: Any, seed: int, actions: np.ndarray, states: np.ndarray,
                   target: Callable[[Any], np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Replay one recorded episode: (images (T', 2, H, W, 3) uint8, offsets (T', 2) mm), the
    frames where ``target(task)`` (xy, m) is defined; offset = target - TCP.

    actions: (T, 7) the executed actions; states: (T, S) the recorded ``observation.state``.
    ValueError when the replayed state leaves the recording (not the same env or version)."""
    obs, _ = env.reset(seed=seed)
    task, robot = env.unwrapped.task, env.unwrapped.robot
    images, offsets = [], []
    for t, action in enumerate(actions):
        if not np.allclose(obs["state"], states[t], atol=1e-4):
            raise ValueError(f"episode seed {seed}: the replay left the recording at frame {t}")
        xy = target(task)
        if xy is not None:
            images.append(np.stack([obs["images"]["main"], obs["images"]["wrist"]]))
            offsets.append((xy - robot.tcp_pose()[0][:2]) * 1000.0)
        obs, *_ = env.step(action)
    size = obs["images"]["main"].shape
    return (np.stack(images) if images else np.zeros((0, 2, *size), np.uint8),
            np.asarray(offsets, dtype=np.float32).reshape(-1, 2))  # fmt: skip


def target_for(task: str, name: str) -> Callable[[Any], np.ndarray | None]:
    """The probe's target of ``task``: "part" (:data:`PART_KEYS`), "nearest_mark" or
    "ink_centroid" (CleanWhiteboard)."""
    ink = {"nearest_mark": nearest_mark, "ink_centroid": ink_centroid}
    if name in ink and task == "CleanWhiteboard":
        return ink[name]
    if name in ink:
        raise ValueError(f"--target {name} is CleanWhiteboard's, not {task!r}'s")
    if name != "part":
        raise ValueError(f"unknown --target {name!r}; choose one of {list(TARGETS)}")
    if task not in PART_KEYS:
        raise ValueError(f"no part position known for task {task!r}; known: {sorted(PART_KEYS)}")
    return part_target(PART_KEYS[task])


def load_frames(root: str, image_size: int, target: str = "part") -> dict[str, Any]:
    """Every frame of the dataset at ``root`` re-rendered at ``image_size`` (those where the
    ``target`` is defined): "images" (N, 2, H, W, 3) uint8, "offsets" (N, 2) mm, "episode"
    (N,), "task"."""
    from fdvla_gym.agent_env import make_env
    from fdvla_gym.data.reader import LeRobotV3Dataset

    ds = LeRobotV3Dataset(root)
    meta = ds.info["fdvla_gym"]
    task = meta["task"]
    target_fn = target_for(task, target)
    env = make_env(task, obs_mode="rgb", image_size=image_size, appearance=meta["appearance"],
                   force_sensor=meta["force_sensor"], joint_torque=meta["joint_torque"])  # fmt: skip
    key = "complementary_info.executed_action"
    actions = ds.column(key if key in ds.info["features"] else "action")
    states, seeds = ds.column("observation.state"), [int(s) for s in ds.episodes["seed"]]
    images, offsets, episode = [], [], []
    try:
        for ep, seed in enumerate(seeds):
            lo, hi = ds.episode_range(ep)
            im, off = replay_episode(env, seed, actions[lo:hi], states[lo:hi], target_fn)
            images.append(im)
            offsets.append(off)
            episode.append(np.full(len(off), ep))
    finally:
        env.close()
    return {"images": np.concatenate(images), "offsets": np.concatenate(offsets),
            "episode": np.concatenate(episode), "task": task}  # fmt: skip


def build_probe(agent: str, image_size: int, overrides: dict[str, Any],
                tower_from: str | None = None) -> Any:  # fmt: skip
    """The agent's vision tower + connector, one learned query, a linear (x, y) read-out.

    ``tower_from``: a trained VLA agent's checkpoint or training run: its tower, frozen (only
    the query and the read-out learn), so the probe asks what that policy's tower sees."""
    import torch
    from torch import nn

    from fdvla_gym.agents.vla.backbone import VLMBackbone
    from fdvla_gym.agents.vla.config import VLAConfig, make_config
    from fdvla_gym.train.presets import train_preset

    if tower_from is not None:
        from fdvla_gym.agent_env import build_agent

        trained = build_agent(tower_from)
        if not hasattr(trained, "model") or trained.config.image_size != image_size:
            raise ValueError(f"--tower-from {tower_from}: not a VLA agent trained at "
                             f"--image-size {image_size}")  # fmt: skip
        backbone, cfg = trained.model.backbone, trained.config
        backbone.requires_grad_(False)
    else:
        kw = {**VLAConfig.for_train_preset(train_preset("cpu")), "image_size": image_size}
        cfg = make_config(agent, **{**kw, **overrides})
        backbone = VLMBackbone(cfg)

    class Probe(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone = backbone
            d = cfg.vlm_hidden
            self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
            self.pool = nn.MultiheadAttention(d, num_heads=1, batch_first=True)
            self.head = nn.Linear(d, 2)

        def forward(self, images: torch.Tensor) -> torch.Tensor:
            """images: (B, N_cam, 3, S, S) in [-1, 1] -> (B, 2) normalised offsets."""
            tokens = self.backbone.embed_images(images)
            pooled, _ = self.pool(self.query.expand(len(tokens), -1, -1), tokens, tokens)
            return self.head(pooled[:, 0])

    return Probe(), cfg


def to_input(images: np.ndarray) -> Any:
    """(B, N_cam, H, W, 3) uint8 -> (B, N_cam, 3, H, W) float in [-1, 1]."""
    import torch

    return torch.from_numpy(images).permute(0, 1, 4, 2, 3).float() / 127.5 - 1.0


def train_probe(
    frames: dict[str, Any], args: argparse.Namespace, overrides: dict[str, Any]
) -> dict[str, Any]:
    """Train on all but the last ``test_episodes`` episodes; held-out errors in mm."""
    import torch

    from fdvla_gym.agents.vla.policy import random_shift

    torch.manual_seed(args.seed)
    model, cfg = build_probe(
        args.agent, args.image_size, overrides, getattr(args, "tower_from", None)
    )
    n_ep = int(frames["episode"].max()) + 1
    if not 1 <= args.test_episodes < n_ep:
        raise ValueError(f"--test-episodes must be 1..{n_ep - 1} for a dataset of {n_ep} "
                         f"episodes, got {args.test_episodes}")  # fmt: skip
    test = frames["episode"] >= n_ep - args.test_episodes
    x_tr, y_tr = frames["images"][~test], frames["offsets"][~test]
    mean, std = y_tr.mean(0), y_tr.std(0) + 1e-6
    y_norm = torch.from_numpy((y_tr - mean) / std)
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=args.lr, weight_decay=1e-4)
    rng = np.random.default_rng(args.seed)
    start = time.process_time()
    for _ in range(args.steps):
        idx = rng.integers(0, len(x_tr), args.batch_size)
        images = to_input(x_tr[idx])
        if cfg.random_shift_px:
            images = random_shift(images, cfg.random_shift_px)
        loss = torch.nn.functional.mse_loss(model(images), y_norm[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    train_s = time.process_time() - start
    model.eval()
    with torch.no_grad():
        pred = np.concatenate([model(to_input(frames["images"][test][i : i + 256])).numpy()
                               for i in range(0, int(test.sum()), 256)])  # fmt: skip
    truth = frames["offsets"][test]
    err = np.linalg.norm(pred * std + mean - truth, axis=1)
    floor = np.linalg.norm(truth - mean, axis=1)
    near = np.linalg.norm(truth, axis=1) < NEAR_MM
    return {
        "rmse_mm": _rms(err),
        "median_mm": float(np.median(err)),
        "p90_mm": float(np.percentile(err, 90)),
        "floor_rmse_mm": _rms(floor),
        "near_rmse_mm": _rms(err[near]),
        "near_floor_rmse_mm": _rms(floor[near]),
        "far_rmse_mm": _rms(err[~near]),
        "far_floor_rmse_mm": _rms(floor[~near]),
        "near_frames": int(near.sum()),
        "train_frames": int((~test).sum()),
        "test_frames": int(test.sum()),
        "samples_per_s": args.steps * args.batch_size / train_s,
        "parameters": sum(p.numel() for p in model.parameters()),
        "trainable_parameters": sum(p.numel() for p in trainable),
    }


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt((x**2).mean())) if len(x) else float("nan")


def table(folder: Path) -> str:
    rows = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    lines = ["| name | task | demos | target | image | tower / overrides | steps | "
             "near RMSE mm (floor) | far RMSE mm (floor) | median mm | samples/s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in sorted(rows, key=lambda r: (r["task"], r["image_size"], r["name"])):
        sets = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "–"
        if r.get("tower_from"):
            sets = f"frozen tower of {Path(r['tower_from']).name}"
        lines.append(f"| {r['name']} | {r['task']} | {Path(r.get('data', '?')).name} | "
                     f"{r.get('target', 'part')} | "
                     f"{r['image_size']} | {sets} | {r['steps']} | "
                     f"{r['near_rmse_mm']:.1f} ({r['near_floor_rmse_mm']:.1f}) | "
                     f"{r['far_rmse_mm']:.1f} ({r['far_floor_rmse_mm']:.1f}) | "
                     f"{r['median_mm']:.1f} | {r['samples_per_s']:.0f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", help="a demo dataset (LeRobot v3, recorded by collect)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--target", choices=TARGETS, default="part",
                   help="what to regress: the part's offset from the TCP, or (CleanWhiteboard) "
                        "the nearest unerased mark's, or the unerased marks' mean's")  # fmt: skip
    p.add_argument("--agent", default="smolvla")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--tower-from", help="a trained VLA agent's run: probe its tower, frozen")
    p.add_argument("--steps", type=int, default=10000)  # 3000 left the tower undertrained
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--test-episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name")
    p.add_argument("--out", type=Path, default=Path("outputs/loc_probe"))
    p.add_argument("--table", type=Path, help="print the table of the JSONs in this folder")
    args = p.parse_args(argv)
    if args.table:
        print(table(args.table))
        return 0
    if not args.data or not args.name:
        p.error("--data and --name are required (or --table)")
    try:
        import torch

        torch.set_num_threads(1)
        overrides = parse_overrides(args.set)
        frames = load_frames(args.data, args.image_size, args.target)
        result = train_probe(frames, args, overrides)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"localisation_probe: {exc}", file=sys.stderr)
        return 2
    record = {"name": args.name, "task": frames["task"], "target": args.target, "data": args.data,
              "image_size": args.image_size, "agent": args.agent, "overrides": overrides,
              "tower_from": args.tower_from,
              "steps": args.steps, "seed": args.seed, **result}  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(record, indent=2))
    print(
        f"{args.name}: near RMSE {result['near_rmse_mm']:.1f} mm (floor "
        f"{result['near_floor_rmse_mm']:.1f}), far {result['far_rmse_mm']:.1f} mm (floor "
        f"{result['far_floor_rmse_mm']:.1f}), {result['samples_per_s']:.0f} samples/s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
