"""Data-layer throughput: demo collection frames/s per task (real env), the writer alone, and
DemoDataset loader samples/s (batch 32, 2 workers; images preloaded vs decoded lazily).

    python benchmarks/data_throughput.py [--episodes 2] [--tasks InsertPlug PressButton]
        [--image-size 128] [--synthetic-episodes 10] [--out outputs/benchmarks/data_throughput.json]

Writes JSON to ``--out`` and prints a table. A task whose env cannot be built is reported with
its error; the loader then runs on a synthetic dataset written with the same writer.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from fdvla_gym import spec
from fdvla_gym.data import DemoDataset, LeRobotV3Writer, collect, default_features


def synthetic_dataset(root: Path, episodes: int, length: int, image_size: int) -> dict:
    """Frames through the writer; returns its timing. The images are gradients with pixel noise,
    which compress far worse than renders (a pessimistic case for PNG encode / decode)."""
    rng = np.random.default_rng(0)
    x = np.linspace(0, 1, image_size, dtype=np.float32)
    base = np.stack([np.add.outer(x, x) / 2, np.outer(x, 1 - x), np.add.outer(1 - x, x) / 2], -1)
    feats = default_features(image_size, spec.DEFAULT_FORCE_WINDOW)
    t0 = time.perf_counter()
    save_s = 0.0
    with LeRobotV3Writer(root, spec.CONTROL_HZ, "ur5e", feats) as w:
        for _ep in range(episodes):
            for t in range(length):
                frame = {}
                for cam in spec.CAMERA_NAMES:
                    img = (base * 200 + 30 * np.sin(t / 10) + rng.normal(0, 2, base.shape)).clip(
                        0, 255
                    )
                    frame[f"observation.images.{cam}"] = img.astype(np.uint8)
                frame["observation.state"] = rng.standard_normal(spec.STATE_DIM).astype(np.float32)
                wrench = rng.standard_normal((spec.DEFAULT_FORCE_WINDOW, 6)).astype(np.float32)
                frame["observation.force"] = wrench
                frame["observation.force_true"] = wrench
                frame["action"] = rng.uniform(-1, 1, spec.ACTION_DIM).astype(np.float32)
                frame["task"] = "insert the plug into the socket"
                w.add_frame(frame)
            ts = time.perf_counter()
            w.save_episode()
            save_s += time.perf_counter() - ts
    total = time.perf_counter() - t0
    frames = episodes * length
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    return {
        "episodes": episodes,
        "frames": frames,
        "writer_frames_per_s": frames / total,
        "save_episode_s_mean": save_s / episodes,
        "dataset_mb": size / 2**20,
    }


def bench_loader(root: Path, preload: bool, batch_size: int = 32, workers: int = 2) -> dict:
    t0 = time.perf_counter()
    ds = DemoDataset(root, chunk_size=50, preload_images=preload)
    init_s = time.perf_counter() - t0
    g = torch.Generator().manual_seed(0)
    dl = torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        generator=g,
        persistent_workers=workers > 0,
    )
    t0 = time.perf_counter()
    for _batch in dl:  # warm-up epoch: worker start-up
        pass
    first_epoch_s = time.perf_counter() - t0
    n = 0
    t0 = time.perf_counter()
    for _epoch in range(2):
        for batch in dl:
            n += batch["action"].shape[0]
    dt = time.perf_counter() - t0
    return {
        "preload_images": preload,
        "samples": len(ds),
        "init_s": init_s,
        "first_epoch_s": first_epoch_s,
        "samples_per_s": n / dt,
        "batch_size": batch_size,
        "num_workers": workers,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=2, help="episodes collected per task")
    p.add_argument("--tasks", nargs="*", default=list(spec.TASK_NAMES))
    p.add_argument("--image-size", type=int, default=spec.DEFAULT_IMAGE_SIZE)
    p.add_argument("--synthetic-episodes", type=int, default=10)
    p.add_argument("--synthetic-length", type=int, default=150)
    p.add_argument("--out", default="outputs/benchmarks/data_throughput.json")
    args = p.parse_args(argv)

    result: dict = {
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "torch_threads": torch.get_num_threads(),
        },
        "image_size": args.image_size,
        "collection": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        collected: Path | None = None
        for task in args.tasks:
            out = tmp / task
            try:
                r = collect(task, args.episodes, out, image_size=args.image_size, progress=False)
                result["collection"][task] = {
                    k: r[k]
                    for k in (
                        "episodes_saved",
                        "attempts",
                        "rejected",
                        "frames_saved",
                        "frames_stepped",
                        "elapsed_s",
                        "frames_per_s",
                        "episodes_per_s",
                    )
                }
                if collected is None and r["episodes_saved"]:
                    collected = out
            except Exception as e:  # noqa: BLE001 - a benchmark reports and goes on
                result["collection"][task] = {"error": f"{type(e).__name__}: {e}"}
                traceback.print_exc(limit=3)
        syn = tmp / "synthetic"
        result["writer_synthetic"] = synthetic_dataset(
            syn, args.synthetic_episodes, args.synthetic_length, args.image_size
        )
        result["loader"] = {
            "synthetic": [bench_loader(syn, preload=True), bench_loader(syn, preload=False)]
        }
        if collected is not None:
            result["loader"]["collected"] = [
                bench_loader(collected, preload=True),
                bench_loader(collected, preload=False),
            ]

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    print(f"\ncollection ({args.episodes} episodes/task, {args.image_size}px)")
    print(f"{'task':<18}{'saved':>6}{'tried':>6}{'frames':>8}{'frames/s':>10}{'eps/s':>8}")
    for task, r in result["collection"].items():
        if "error" in r:
            print(f"{task:<18}  error: {r['error'][:70]}")
        else:
            print(
                f"{task:<18}{r['episodes_saved']:>6}{r['attempts']:>6}{r['frames_stepped']:>8}"
                f"{r['frames_per_s']:>10.1f}{r['episodes_per_s']:>8.3f}"
            )
    w = result["writer_synthetic"]
    print(
        f"\nwriter alone: {w['writer_frames_per_s']:.0f} frames/s "
        f"({w['frames']} frames, save_episode {w['save_episode_s_mean'] * 1e3:.0f} ms, "
        f"{w['dataset_mb']:.1f} MB)"
    )
    print(
        f"\nloader (batch 32, 2 workers, chunk 50)\n{'dataset':<12}{'preload':>8}{'init s':>8}{'samples/s':>11}"
    )
    for name, rows in result["loader"].items():
        for r in rows:
            print(
                f"{name:<12}{str(r['preload_images']):>8}{r['init_s']:>8.2f}{r['samples_per_s']:>11.0f}"
            )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
