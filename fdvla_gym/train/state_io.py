"""Training state on disk without pickle: optimizer tensors and RNG states to safetensors,
everything else to JSON; ``train.json`` records the size and sha256 of every state file.

The files are written into a checkpoint's temporary directory, which
:func:`fdvla_gym.train.run_safety.publish_checkpoint` renames into place (the commit).
"""

from __future__ import annotations

import json
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fdvla_gym._fs import file_record, honour_umask, jsonable
from fdvla_gym.agents.base import CheckpointError, ImitationAgent, load_safetensors_checked
from fdvla_gym.train.layout import AGENT_DIR, STATE_DIR, TrainingRunError

STATE_FILES = ("optimizer.safetensors", "optimizer.json", "scheduler.json", "rng.safetensors",
               "rng.json")  # fmt: skip


def optimizer_state_to_files(
    opt_state: Mapping[str, Any],
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split ``optimizer.state_dict()`` into safetensors tensors and a JSON remainder."""
    tensors: dict[str, torch.Tensor] = {}
    meta: dict[str, Any] = {"state": {}, "param_groups": jsonable(opt_state["param_groups"])}
    for idx, st in opt_state["state"].items():
        entry: dict[str, Any] = {}
        for name, value in st.items():
            if isinstance(value, torch.Tensor):
                key = f"state.{idx}.{name}"
                tensors[key] = value.detach().cpu().contiguous()
                entry[name] = {"tensor": key}
            else:
                entry[name] = {"value": jsonable(value)}
        meta["state"][str(idx)] = entry
    return tensors, meta


def optimizer_state_from_files(
    tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]
) -> dict[str, Any]:
    """Inverse of :func:`optimizer_state_to_files`: an ``optimizer.load_state_dict`` argument."""
    state: dict[int, dict[str, Any]] = {}
    for idx, entry in meta["state"].items():
        st = {}
        for name, ref in entry.items():
            st[name] = tensors[ref["tensor"]] if "tensor" in ref else ref["value"]
        state[int(idx)] = st
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


def rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """torch (and CUDA) RNG states as tensors; numpy's and python's as JSON."""
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"cuda.{i}"] = s
    np_state = np.random.get_state()
    meta = {
        "numpy": [
            np_state[0],
            np_state[1].tolist(),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "python": jsonable(random.getstate()),
    }
    return tensors, meta


def set_rng_state(tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_state` recorded."""
    torch.set_rng_state(tensors["torch"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(k for k in tensors if k.startswith("cuda."))]
        if states:
            torch.cuda.set_rng_state_all(states)
    n = meta["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    py = meta["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def _save_tensors(tensors: Mapping[str, torch.Tensor], path: Path) -> None:
    from safetensors.torch import save_file

    save_file(dict(tensors), str(path))
    honour_umask(path)


def write_json(obj: Any, path: Path) -> None:
    """``obj`` as JSON into a file of a checkpoint's temporary directory."""
    path.write_text(json.dumps(jsonable(obj), indent=1))


def read_json(path: Path) -> Any:
    """A training-state JSON file; :class:`CheckpointError` when it is missing or corrupt."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"training state file {path} is missing or corrupt: {err}") from err


def save_training_state(state_dir: Path, optimizer: Any, scheduler: Any) -> dict[str, Any]:
    """Write optimizer, scheduler and RNG state; returns their manifest (size, sha256)."""
    opt_t, opt_meta = optimizer_state_to_files(optimizer.state_dict())
    _save_tensors(opt_t, state_dir / "optimizer.safetensors")
    write_json(opt_meta, state_dir / "optimizer.json")
    write_json(scheduler.state_dict(), state_dir / "scheduler.json")
    rng_t, rng_meta = rng_state()
    _save_tensors(rng_t, state_dir / "rng.safetensors")
    write_json(rng_meta, state_dir / "rng.json")
    return {name: file_record(state_dir / name) for name in STATE_FILES}


def verify_state_files(state_dir: Path, info: Mapping[str, Any]) -> None:
    """Every file ``train.json`` lists is present with its recorded size and sha256."""
    for name, record in sorted(info.get("files", {}).items()):
        path = state_dir / name
        if not path.is_file():
            raise CheckpointError(f"training state {state_dir} is incomplete: {name} is missing")
        if file_record(path) != record:
            raise CheckpointError(
                f"training state file {path} is corrupt: its size or sha256 differs from what "
                "train.json records"
            )


def restore(
    ckpt: Path,
    agent: ImitationAgent,
    optimizer: Any,
    scheduler: Any,
    batch_size: int,
    seed: int,
    num_processes: int = 1,
) -> tuple[int, float]:
    """Load weights, optimizer, scheduler and RNG state of ``ckpt``; (step, seconds trained).

    The global batch (``batch_size * num_processes``) and the seed must be the checkpoint's
    (:class:`TrainingRunError` else): the data order and per-sample noise follow the global
    stream, so a run may resume on another number of processes with the same global batch.
    """
    st = ckpt / STATE_DIR
    info = read_json(st / "train.json")
    was = int(info.get("batch_size", batch_size)) * int(info.get("num_processes", 1))
    if was != batch_size * num_processes or int(info.get("seed", seed)) != seed:
        raise TrainingRunError(
            f"resuming with a global batch of {batch_size} x {num_processes} process(es), "
            f"seed={seed} but the checkpoint was trained with batch_size={info.get('batch_size')}"
            f" x {info.get('num_processes', 1)}, seed={info.get('seed')}"
        )
    verify_state_files(st, info)
    agent.load_weights(ckpt / AGENT_DIR)
    opt_t = load_safetensors_checked(st / "optimizer.safetensors")
    optimizer.load_state_dict(optimizer_state_from_files(opt_t, read_json(st / "optimizer.json")))
    scheduler.load_state_dict(read_json(st / "scheduler.json"))
    set_rng_state(load_safetensors_checked(st / "rng.safetensors"), read_json(st / "rng.json"))
    return int(info["step"]), float(info.get("elapsed_s", 0.0))
