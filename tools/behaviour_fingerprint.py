"""Fingerprint of what the package computes, to check that a refactor changes no behaviour.

Collects 2 PressButton demos, smoke-trains one agent of each family on them with a fixed
seed (VLA: fdvla, smolvla_force, pi0; DP3; an SB3 PPO for a few hundred env steps), evaluates
the fdvla checkpoint and the scripted expert on fixed seeds, and tracks fdvla's force token.
Prints (and writes to ``--out``) one JSON object: sha256 of the dataset's parquet files and of
each trained ``model.safetensors``, and the per-episode evaluation records. Two revisions
behave the same when their fingerprints are equal::

    python tools/behaviour_fingerprint.py --out outputs/fingerprint_before.json
    # refactor ...
    python tools/behaviour_fingerprint.py --out outputs/fingerprint_after.json
    cmp outputs/fingerprint_before.json outputs/fingerprint_after.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

IMITATION_FAMILIES = ("fdvla", "smolvla_force", "pi0", "dp3")
EPISODE_KEYS = ("seed", "success", "steps", "return", "metrics")  # not the wall time


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _episodes(result: dict) -> list[dict]:
    return [{k: ep[k] for k in EPISODE_KEYS} for ep in result["per_episode"]]


def fingerprint(root: Path) -> dict:
    from fdvla_gym.agents.rl import train_rl
    from fdvla_gym.data.collect import collect
    from fdvla_gym.evaluate import evaluate
    from fdvla_gym.force_tracking import force_token_tracking
    from fdvla_gym.train import train_agent

    data = root / "data"
    collect("PressButton", 2, data, image_size=32, obs_mode="pointcloud", progress=False)
    out: dict = {
        "dataset": {p.name: _sha256(p) for p in sorted(data.rglob("*.parquet"))},
        "weights": {},
    }
    for name in IMITATION_FAMILIES:
        result = train_agent(name, data, preset="smoke", steps=3, out_dir=root / name,
                             seed=0, progress=False)  # fmt: skip
        out["weights"][name] = _sha256(Path(result["checkpoint"]) / "model.safetensors")
    ppo = train_rl("ppo", "PressButton", 256, root / "ppo", seed=0, progress=False,
                   save_every=None, n_steps=128, batch_size=64)  # fmt: skip
    out["weights"]["ppo"] = _sha256(root / "ppo" / "model.safetensors")
    del ppo
    checkpoint = str(root / "fdvla" / "checkpoints" / "000003" / "agent")
    out["eval_fdvla"] = _episodes(
        evaluate(checkpoint, "PressButton", episodes=2, max_episode_steps=20)
    )
    out["eval_scripted"] = _episodes(evaluate("scripted", "PressButton", episodes=2))
    tracking = force_token_tracking(checkpoint, "PressButton", episodes=1, max_episode_steps=20)
    out["force_tracking"] = {k: v for k, v in tracking.items() if k != "agent"}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/fingerprint.json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        result = fingerprint(Path(tmp))
    text = json.dumps(result, indent=2, sort_keys=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
