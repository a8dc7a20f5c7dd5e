"""What trained policies predict on the same demo frames: do they let go once the button latched?

    .venv-peer/bin/python benchmarks/chunk_probe.py --data data/pb64 \\
        --ours base=outputs/bisect/base pad=outputs/bisect/pad --lerobot outputs/peer/pb

For every demo episode two frames are probed: the *release* frame (the first whose expert action
lifts the tool, z > ``--lift``: the latch has given) and the *press* frame ``--before`` steps
earlier. Each policy predicts a chunk from the frame's images, state and instruction (the
dataset's own sample, so every policy sees identical inputs; sampling noise seeded per frame),
and the table gives the mean z of the ``n_action_steps`` actions it would execute, against the
expert's, and the share of episodes where that mean lifts (z > 0). An agent whose release-frame
z stays negative pushes on past the latch into the protective stop.

``--ours LABEL=RUN`` (fdvla-gym checkpoints or training runs, any number) needs only the system
python; ``--lerobot OUT`` (a run of ``benchmarks/lerobot_smolvla.py``) needs the peer venv
(``tools/install_peer.sh``). Writes ``--out`` (JSON) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

Z = 2  # the action's z (base frame), the press / lift axis
Predictor = Callable[[dict[str, Any]], np.ndarray]  # a batch of one -> executed actions (n, 7)


def probe_frames(data: str, lift: float, before: int) -> dict[str, list[int]]:
    """Per kind ("press", "release"), the global frame indices probed (one per episode)."""
    from fdvla_gym.data.reader import LeRobotV3Dataset

    meta = LeRobotV3Dataset(data)
    z = np.asarray(meta.column("action"))[:, Z]
    frames: dict[str, list[int]] = {"press": [], "release": []}
    for episode in range(meta.total_episodes):
        start, end = meta.episode_range(episode)
        lifting = np.flatnonzero(z[start:end] > lift)
        if len(lifting) and lifting[0] >= before:
            frames["release"].append(start + int(lifting[0]))
            frames["press"].append(start + int(lifting[0]) - before)
    return frames


def ours(run: str) -> tuple[Predictor, int]:
    """A predictor of an fdvla-gym checkpoint (or training run) and its executed actions."""
    import torch

    from fdvla_gym.agents import load
    from fdvla_gym.train.layout import latest_checkpoint

    path = latest_checkpoint(run) or Path(run)
    agent = load(path / "agent" if (path / "agent").is_dir() else path)
    n = agent.actions_per_call

    def predict(batch: dict[str, Any]) -> np.ndarray:
        inputs = agent.prepare_batch(batch, training=False)
        noise = torch.Generator().manual_seed(int(batch["index"]))
        with torch.no_grad():
            chunk = agent.core.eval().sample_actions(**inputs, generator=noise)
        return agent.normalizer.unnormalize("action", chunk)[0, :n].numpy()

    return predict, n


def lerobot(out: str) -> tuple[Predictor, int]:
    """A predictor of a ``benchmarks/lerobot_smolvla.py`` run (its last checkpoint)."""
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import lerobot_smolvla as peer

    peer.require_lerobot()
    run = json.loads((Path(out) / "run.json").read_text())
    trained = peer.train(Path(out), run, resume=True, log_every=10**9)
    policy, pre, post = trained["policy"], trained["pre"], trained["post"]
    n = int(run["n_action_steps"])

    def predict(batch: dict[str, Any]) -> np.ndarray:
        torch.manual_seed(int(batch["index"]))
        lerobot_batch = {k: v for k, v in batch.items() if k.startswith("observation.")}
        lerobot_batch.pop("observation.force", None)
        lerobot_batch.pop("observation.force_true", None)
        lerobot_batch["task"] = batch["task"]
        with torch.no_grad():
            chunk = policy.predict_action_chunk(pre(lerobot_batch))
        return post(chunk[:, :n]).reshape(n, -1).numpy()

    return predict, n


def batch_of_one(dataset: Any, index: int) -> dict[str, Any]:
    sample = dataset[index]
    batch = {k: v[None] for k, v in sample.items() if hasattr(v, "shape") and k != "task"}
    batch["task"] = [sample["task"]]
    batch["index"] = index
    return batch


def summarise(z: np.ndarray) -> dict[str, float]:
    return {"mean_z": float(z.mean()), "lifts": float((z > 0).mean()), "episodes": len(z)}


def probe(dataset: Any, frames: dict[str, list[int]], predictors: dict[str, tuple]) -> dict:
    """{label: {kind: summary}}, "expert" included (its executed actions from the dataset)."""
    out: dict[str, dict[str, Any]] = {}
    n_exec = {label: n for label, (_, n) in predictors.items()}
    for kind, indices in frames.items():
        n = max(n_exec.values())
        # the demo's own chunk (past the episode end: its last action, as in training)
        expert = [float(dataset[i]["action"][:n, Z].mean()) for i in indices]
        out.setdefault("expert", {})[kind] = summarise(np.array(expert))
        for label, (predict, _) in predictors.items():
            z = [predict(batch_of_one(dataset, i))[:, Z].mean() for i in indices]
            out.setdefault(label, {})[kind] = summarise(np.array(z))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/pb64")
    ap.add_argument("--ours", nargs="*", default=[], metavar="LABEL=RUN")
    ap.add_argument("--lerobot", default=None, metavar="OUT")
    ap.add_argument("--lift", type=float, default=0.3)
    ap.add_argument("--before", type=int, default=10)
    ap.add_argument("--out", default="outputs/benchmarks/chunk_probe.json")
    args = ap.parse_args(argv)
    import torch

    from fdvla_gym.data import DemoDataset

    torch.set_num_threads(1)
    predictors = {}
    if args.lerobot:  # first: it installs the torchvision shim transformers needs in the venv
        predictors["lerobot"] = lerobot(args.lerobot)
    predictors.update({label: ours(run) for label, run in (s.split("=", 1) for s in args.ours)})
    chunk = max(16, *(n for _, n in predictors.values()))
    dataset = DemoDataset(args.data, chunk_size=chunk)
    frames = probe_frames(args.data, args.lift, args.before)  # frame index == sample index
    result = probe(dataset, frames, predictors)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"frames": frames, "result": result}, indent=2))
    print("| policy | press frame: mean z (lifts) | release frame: mean z (lifts) |")
    print("|---|---|---|")
    for label, kinds in result.items():
        cells = [f"{kinds[k]['mean_z']:+.3f} ({kinds[k]['lifts']:.0%})" for k in frames]
        print(f"| {label} | {' | '.join(cells)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
