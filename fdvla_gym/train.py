"""Generic training loop for any agent with ``compute_loss`` / ``trainable_parameters`` / ``save``.

::

    from fdvla_gym.train import train, train_agent
    train(agent, dataset, steps=1000, batch_size=16, out_dir="outputs/train/fdvla")
    train_agent("fdvla", "data/insert_plug", preset="cpu", out_dir="outputs/train/fdvla")

Contract with the agent:

- ``compute_loss(batch) -> dict[str, Tensor]`` with a scalar ``"loss"`` (other scalar entries
  are logged, e.g. ``loss_flow``, ``loss_dist``, ``target_var``);
- ``trainable_parameters()`` -> iterable of parameters; ``save(dir)`` writes a checkpoint;
- ``model``: the ``nn.Module`` whose ``state_dict`` ``save`` writes to ``model.safetensors``
  (used to resume), or a ``load_weights(dir)`` method;
- optional ``optimizer_settings()`` (lr, betas, weight_decay, grad_clip_norm, warmup_steps,
  decay_steps, decay_lr) or the same names on ``agent.config``; optional ``to(device)``.

Optimiser AdamW, cosine schedule with linear warm-up (LeRobot's ``CosineDecayWithWarmup``: when
neither ``warmup_steps`` nor ``decay_steps`` is given and training is shorter than the agent's
``decay_steps``, warm-up and decay are scaled down proportionally; pass both explicitly to plan a
run that will be interrupted and resumed),
gradient clipping, an ``accelerate.Accelerator`` (single process on CPU, or ``accelerate
launch``), a tqdm bar with loss and samples/s, ``train_log.csv`` with every logged loss, and
periodic atomic checkpoints::

    out_dir/checkpoints/<step:06d>/agent/            the agent checkpoint (agent.save)
    out_dir/checkpoints/<step:06d>/training_state/   optimizer.safetensors + optimizer.json,
                                                     scheduler.json, rng.safetensors + rng.json,
                                                     train.json (step, seed, batch size, seconds trained, ...)
    out_dir/checkpoints/last -> <step:06d>

No pickle: optimizer tensors go to safetensors, everything else to JSON. ``resume=True``
continues from ``checkpoints/last`` exactly (same data order, RNG streams, optimizer and
scheduler state), so N straight steps and k + resume + (N - k) steps give identical weights.

A run directory is never overwritten implicitly: training into a directory that already holds a
run raises :class:`TrainingRunError` unless ``resume=True`` (which checks that the agent, its
config and the dataset match the run's and names what differs) or ``overwrite=True``.
``train.json`` records the dataset's fingerprint and the size and sha256 of every training-state
file; a missing or altered one is a :class:`CheckpointError` on resume. ``keep_last`` /
``keep_every`` prune old checkpoints (the presets set them). :func:`train_agent` seeds every RNG
before it builds the agent, so identical commands give bitwise identical checkpoints.
"""

from __future__ import annotations

import csv
import json
import math
import os
import random
import shutil
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from fdvla_gym._fs import file_record, honour_umask
from fdvla_gym.agents.base import (
    WEIGHTS_FILE,
    CheckpointError,
    load_safetensors_checked,
    read_checkpoint_config,
)

CHECKPOINTS_DIR = "checkpoints"
LAST_LINK = "last"
AGENT_DIR = "agent"
STATE_DIR = "training_state"
LOG_FILE = "train_log.csv"

# Training presets: model size (agent preset; ``<agent>_preset`` where one agent's sizes differ),
# image size, chunk length, batch size, steps.
# keep_last / keep_every: checkpoint retention (the last N, and every M-th step; 0: none).
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(agent_preset="tiny", image_size=32, chunk_size=10, batch_size=4, steps=10,
                  save_every=5, log_every=1, keep_last=2, keep_every=0),
    # measured on PressButton, 50 demos (fdvla, 30 eval episodes): frozen random VLM, lr 1e-4,
    # 3000 steps 3.3%; trained VLM 23.3%; + lr 3e-4, 6000 steps 36.7%; + 64 image tokens per
    # camera (scale_factor 1) 63.3%
    # DP3 at its "cpu" size: DESIGN's small U-Net (128/256/384) and 512 points; measured (50
    # demos, 30 eval episodes, ~40 min per task on a core): PressButton 30%, InsertPlug 3%,
    # CleanWhiteboard 40%
    # VLA replanning: execute 5 actions (0.25 s at 20 Hz) of each chunk, then query again.
    # pi0 at its "cpu" size: 6.8x SmolVLA's parameters (paper: 8.0x), 1.23 M vs 0.18 M
    "cpu": dict(agent_preset="tiny", dp3_preset="cpu", pi0_preset="cpu", pi0_force_preset="cpu",
                image_size=64, chunk_size=16, batch_size=16, steps=6000, save_every=1000,
                log_every=10, vla_lr=3e-4, vla_overrides={"scale_factor": 1, "n_action_steps": 5},
                keep_last=2, keep_every=2000),
    "paper": dict(agent_preset="paper", image_size=None, chunk_size=50, batch_size=64, steps=30000,
                  save_every=5000, log_every=100, vla_overrides={"n_action_steps": 5},
                  keep_last=2, keep_every=10000),
}  # fmt: skip

_DEFAULT_OPTIM = dict(
    lr=1e-4, betas=(0.9, 0.95), weight_decay=1e-10, grad_clip_norm=10.0,
    warmup_steps=1000, decay_steps=30000, decay_lr=2.5e-6,
)  # fmt: skip


class TrainingRunError(ValueError):
    """A training run directory cannot be used as asked (it would be overwritten, or a resume
    does not match the run it continues)."""


# ----------------------------------------------------------------------------- schedule
class CosineWithWarmup:
    """LR factor: linear warm-up to 1, cosine decay to ``decay_lr / lr`` at ``decay_steps``.

    A plain object (not a closure) so that ``LambdaLR.state_dict`` stores it as JSON-able data.
    """

    def __init__(
        self, warmup_steps: int, decay_steps: int, peak_lr: float, decay_lr: float
    ) -> None:
        self.warmup_steps = int(warmup_steps)
        self.decay_steps = int(max(decay_steps, warmup_steps + 1))
        self.final = float(decay_lr / peak_lr)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / (self.warmup_steps + 1)
        progress = min(
            1.0, (step - self.warmup_steps) / max(1, self.decay_steps - self.warmup_steps)
        )
        return self.final + (1 - self.final) * 0.5 * (1 + math.cos(math.pi * progress))


def scaled_schedule(steps: int, warmup_steps: int, decay_steps: int) -> tuple[int, int]:
    """Shrink warm-up/decay proportionally when training is shorter than ``decay_steps``."""
    if steps < decay_steps:
        factor = steps / decay_steps
        return int(warmup_steps * factor), max(1, steps)
    return warmup_steps, decay_steps


# ----------------------------------------------------------------------------- data order
class StreamSampler(Sampler[int]):
    """Infinite, seeded index stream (a fresh permutation per epoch) starting at ``start``.

    Global position k of the stream is element ``k % n`` of epoch ``k // n``'s permutation, so
    resuming at position ``step * global_batch`` reproduces the uninterrupted order exactly. With
    several processes, process ``rank`` takes its slice of every global batch.
    """

    def __init__(
        self, n: int, seed: int, start: int, batch_size: int, rank: int = 0, world: int = 1
    ) -> None:
        if n <= 0:
            raise ValueError("the dataset is empty")
        self.n, self.seed, self.start = n, seed, start
        self.batch_size, self.rank, self.world = batch_size, rank, world

    def _perm(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.n, generator=g)

    def __iter__(self) -> Iterator[int]:
        k = self.start
        perm_epoch, perm = -1, None
        gb = self.batch_size * self.world
        while True:
            # positions of this process inside the current global batch
            for j in range(self.batch_size):
                pos = k + self.rank * self.batch_size + j
                epoch = pos // self.n
                if epoch != perm_epoch:
                    perm_epoch, perm = epoch, self._perm(epoch)
                yield int(perm[pos % self.n])
            k += gb


# ----------------------------------------------------------------------------- state io
def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if hasattr(x, "__dict__"):
        return _jsonable(vars(x))
    raise TypeError(f"cannot store {type(x)} in the JSON training state")


def optimizer_state_to_files(
    opt_state: Mapping[str, Any],
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split ``optimizer.state_dict()`` into safetensors tensors and a JSON remainder."""
    tensors: dict[str, torch.Tensor] = {}
    meta: dict[str, Any] = {"state": {}, "param_groups": _jsonable(opt_state["param_groups"])}
    for idx, st in opt_state["state"].items():
        entry: dict[str, Any] = {}
        for name, value in st.items():
            if isinstance(value, torch.Tensor):
                key = f"state.{idx}.{name}"
                tensors[key] = value.detach().cpu().contiguous()
                entry[name] = {"tensor": key}
            else:
                entry[name] = {"value": _jsonable(value)}
        meta["state"][str(idx)] = entry
    return tensors, meta


def optimizer_state_from_files(
    tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]
) -> dict[str, Any]:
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


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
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
        "python": _jsonable(random.getstate()),
    }
    return tensors, meta


def _set_rng_state(tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]) -> None:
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


def _write_json(obj: Any, path: Path) -> None:
    path.write_text(json.dumps(_jsonable(obj), indent=1))


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"training state file {path} is missing or corrupt: {err}") from err


# ----------------------------------------------------------------------------- helpers
def _settings(agent: Any) -> dict[str, Any]:
    if hasattr(agent, "optimizer_settings"):
        base = dict(agent.optimizer_settings())
    else:
        cfg = getattr(agent, "config", None)
        base = {
            k: getattr(cfg, k)
            for k in _DEFAULT_OPTIM
            if cfg is not None and getattr(cfg, k, None) is not None
        }
    return {**_DEFAULT_OPTIM, **{k: v for k, v in base.items() if v is not None}}


def _module(agent: Any) -> torch.nn.Module:
    model = getattr(agent, "model", None)
    if not isinstance(model, torch.nn.Module):
        raise TypeError(
            f"agent {getattr(agent, 'name', agent)!r} has no nn.Module `model` to train"
        )
    return getattr(model, "module", model)


def _load_weights(agent: Any, agent_dir: Path) -> None:
    if hasattr(agent, "load_weights"):
        agent.load_weights(agent_dir)
        return
    state = load_safetensors_checked(agent_dir / WEIGHTS_FILE)
    _module(agent).load_state_dict(state, strict=True)


def _collate(samples: list[Mapping[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if isinstance(values[0], torch.Tensor):
            out[key] = torch.stack(values)
        elif isinstance(values[0], np.ndarray):
            out[key] = torch.as_tensor(np.stack(values))
        elif isinstance(values[0], (bool, int, float, np.number)):
            out[key] = torch.as_tensor(values)
        else:
            out[key] = values
    return out


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The ``checkpoints/last`` directory of a training run, or None."""
    link = Path(out_dir) / CHECKPOINTS_DIR / LAST_LINK
    return link.resolve() if link.exists() else None


# ----------------------------------------------------------------------------- run safety
def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's global RNGs (call before building anything random)."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _holds_run(out_dir: Path) -> bool:
    return (out_dir / CHECKPOINTS_DIR).exists() or (out_dir / LOG_FILE).exists()


def check_run_dir(out_dir: str | Path, resume: bool = False, overwrite: bool = False) -> None:
    """Refuse to use ``out_dir`` in a way that would silently destroy a run (writes nothing).

    Raises :class:`TrainingRunError` when ``out_dir`` is a file, when it already holds a run and
    neither ``resume`` nor ``overwrite`` is set, or when both are; :class:`CheckpointError` when
    ``resume`` is set but there is no checkpoint to resume.
    """
    out_dir = Path(out_dir)
    if resume and overwrite:
        raise TrainingRunError("--resume and --overwrite exclude each other; pass one of them")
    if out_dir.exists() and not out_dir.is_dir():
        raise TrainingRunError(f"--out {out_dir} is a file, not a training run directory")
    if resume:
        if latest_checkpoint(out_dir) is None:
            raise CheckpointError(
                f"resume=True but {out_dir / CHECKPOINTS_DIR / LAST_LINK} does not exist"
            )
    elif _holds_run(out_dir) and not overwrite:
        last = latest_checkpoint(out_dir)
        where = f" (last checkpoint: step {int(last.name)})" if last is not None else ""
        raise TrainingRunError(
            f"{out_dir} already holds a training run{where}; pass --resume to continue it, "
            "or choose a new --out, or pass --overwrite to replace it"
        )


def _clear_run(out_dir: Path) -> None:
    """``overwrite=True``: remove the earlier run's checkpoints and log (nothing else)."""
    shutil.rmtree(out_dir / CHECKPOINTS_DIR, ignore_errors=True)
    (out_dir / LOG_FILE).unlink(missing_ok=True)


def dataset_fingerprint(dataset: Any) -> dict[str, Any]:
    """What identifies a training dataset for resume checks (``dataset.fingerprint()`` if any)."""
    if hasattr(dataset, "fingerprint"):
        return dict(dataset.fingerprint())
    return {"type": type(dataset).__name__, "samples": len(dataset)}


def _agent_config(agent: Any) -> dict[str, Any] | None:
    cfg = getattr(agent, "config", None)
    if cfg is None:
        return None
    if hasattr(cfg, "to_dict"):
        return json.loads(json.dumps(_jsonable(cfg.to_dict())))
    return json.loads(json.dumps(_jsonable(cfg)))


def _differences(run: Mapping[str, Any], now: Mapping[str, Any], limit: int = 4) -> str:
    keys = sorted(k for k in set(run) | set(now) if run.get(k) != now.get(k))
    parts = [f"{k}={now.get(k)!r} (run: {run.get(k)!r})" for k in keys[:limit]]
    return ", ".join(parts) + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def check_resume_match(ckpt: Path, agent: Any, dataset_id: Mapping[str, Any]) -> None:
    """Refuse to resume ``ckpt`` with another agent, agent config or dataset (names which)."""
    payload = read_checkpoint_config(ckpt / AGENT_DIR)
    info = _read_json(ckpt / STATE_DIR / "train.json")
    name = getattr(agent, "name", None)
    if payload["agent"] != name:
        raise TrainingRunError(
            f"cannot resume {ckpt.parent.parent}: the run trains agent {payload['agent']!r}, "
            f"not {name!r}; use another --out for a new run"
        )
    config = _agent_config(agent)
    if config is not None and config != payload["config"]:
        raise TrainingRunError(
            f"cannot resume {ckpt.parent.parent}: the agent config differs from the run's: "
            f"{_differences(payload['config'], config)}"
        )
    run_data = info.get("dataset")
    compare = [k for k in dataset_id if k != "root"]
    if run_data is not None and any(run_data.get(k) != dataset_id[k] for k in compare):
        raise TrainingRunError(
            f"cannot resume {ckpt.parent.parent}: the dataset differs from the run's: "
            f"{_differences({k: run_data.get(k) for k in dataset_id}, dict(dataset_id))}"
        )


def _verify_state_files(state_dir: Path, info: Mapping[str, Any]) -> None:
    for name, record in sorted(info.get("files", {}).items()):
        path = state_dir / name
        if not path.is_file():
            raise CheckpointError(f"training state {state_dir} is incomplete: {name} is missing")
        if file_record(path) != record:
            raise CheckpointError(
                f"training state file {path} is corrupt: its size or sha256 differs from what "
                "train.json records"
            )


def prune_checkpoints(
    ckpt_root: Path, keep_last: int | None, keep_every: int | None, protect: Path
) -> list[int]:
    """Delete step checkpoints outside the last ``keep_last`` and the multiples of ``keep_every``.

    ``None`` / 0 keeps all (``keep_last``) or none extra (``keep_every``); ``protect`` (what
    ``last`` points to) is always kept. Returns the steps removed.
    """
    if not keep_last:
        return []
    steps = sorted(int(p.name) for p in ckpt_root.iterdir() if p.name.isdigit() and p.is_dir())
    keep = set(steps[-keep_last:]) | {int(protect.name)}
    if keep_every:
        keep |= {s for s in steps if s % keep_every == 0}
    removed = [s for s in steps if s not in keep]
    for s in removed:
        shutil.rmtree(ckpt_root / f"{s:06d}", ignore_errors=True)
    return removed


def _check_retention(keep_last: int | None, keep_every: int | None) -> None:
    if keep_last is not None and keep_last < 1:
        raise ValueError(f"keep_last must be >= 1 (or None to keep all), got {keep_last}")
    if keep_every is not None and keep_every < 0:
        raise ValueError(f"keep_every must be >= 0, got {keep_every}")


def _optim_config(
    agent: Any, steps: int, overrides: Mapping[str, Any]
) -> tuple[dict[str, Any], int, int]:
    """Optimiser settings (agent's, then non-None ``overrides``), warm-up and decay steps."""
    cfg = _settings(agent)
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    if overrides.get("warmup_steps") is None and overrides.get("decay_steps") is None:
        # agent defaults: fit them to this run
        warm, decay = scaled_schedule(steps, int(cfg["warmup_steps"]), int(cfg["decay_steps"]))
    else:
        warm, decay = int(cfg["warmup_steps"]), int(cfg["decay_steps"])
    return cfg, warm, decay


def _make_optimizer(
    agent: Any, cfg: Mapping[str, Any], warm: int, decay: int
) -> tuple[list[torch.nn.Parameter], torch.optim.Optimizer, Any]:
    """AdamW over the agent's trainable parameters and its cosine-with-warm-up scheduler."""
    params = list(agent.trainable_parameters())
    if not params:
        raise ValueError("the agent has no trainable parameters")
    optimizer = torch.optim.AdamW(params, lr=float(cfg["lr"]), betas=tuple(cfg["betas"]),
                                  weight_decay=float(cfg["weight_decay"]))  # fmt: skip
    schedule = CosineWithWarmup(warm, decay, float(cfg["lr"]), float(cfg["decay_lr"]))
    return params, optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)


def _write_log(log_path: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite the CSV loss log atomically (columns: union of the rows' keys, in order)."""
    if not rows:
        return
    fields: list[str] = []
    for r in rows:
        fields.extend(k for k in r if k not in fields)
    tmp = log_path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(log_path)


def _publish_checkpoint(tmp: Path, final: Path) -> None:
    """Rename a complete checkpoint into place and point ``last`` at it (atomic swaps)."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link_tmp = final.parent / f".last-{final.name}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(final.name, link_tmp)
    os.replace(link_tmp, final.parent / LAST_LINK)


def _save_training_state(state_dir: Path, optimizer: Any, scheduler: Any) -> dict[str, Any]:
    """Write optimizer, scheduler and RNG state; returns their manifest (size, sha256)."""
    opt_t, opt_meta = optimizer_state_to_files(optimizer.state_dict())
    _save_tensors(opt_t, state_dir / "optimizer.safetensors")
    _write_json(opt_meta, state_dir / "optimizer.json")
    _write_json(scheduler.state_dict(), state_dir / "scheduler.json")
    rng_t, rng_meta = _rng_state()
    _save_tensors(rng_t, state_dir / "rng.safetensors")
    _write_json(rng_meta, state_dir / "rng.json")
    names = ("optimizer.safetensors", "optimizer.json", "scheduler.json", "rng.safetensors",
             "rng.json")  # fmt: skip
    return {name: file_record(state_dir / name) for name in names}


def _restore(
    ckpt: Path, agent: Any, optimizer: Any, scheduler: Any, batch_size: int, seed: int
) -> tuple[int, float]:
    """Load weights, optimizer, scheduler and RNG state of ``ckpt``; (step, seconds trained)."""
    st = ckpt / STATE_DIR
    info = _read_json(st / "train.json")
    if int(info.get("batch_size", batch_size)) != batch_size or int(info.get("seed", seed)) != seed:
        raise TrainingRunError(
            f"resuming with batch_size={batch_size}, seed={seed} but the checkpoint was trained "
            f"with batch_size={info.get('batch_size')}, seed={info.get('seed')}"
        )
    _verify_state_files(st, info)
    _load_weights(agent, ckpt / AGENT_DIR)
    opt_t = load_safetensors_checked(st / "optimizer.safetensors")
    optimizer.load_state_dict(optimizer_state_from_files(opt_t, _read_json(st / "optimizer.json")))
    scheduler.load_state_dict(_read_json(st / "scheduler.json"))
    _set_rng_state(load_safetensors_checked(st / "rng.safetensors"), _read_json(st / "rng.json"))
    return int(info["step"]), float(info.get("elapsed_s", 0.0))


# ----------------------------------------------------------------------------- train
def train(
    agent: Any,
    dataset: Dataset,
    steps: int,
    batch_size: int,
    lr: float | None = None,
    *,
    out_dir: str | Path = "outputs/train/run",
    resume: bool = False,
    seed: int = 0,
    save_every: int | None = None,
    log_every: int = 1,
    num_workers: int = 0,
    warmup_steps: int | None = None,
    decay_steps: int | None = None,
    decay_lr: float | None = None,
    weight_decay: float | None = None,
    betas: tuple[float, float] | None = None,
    grad_clip_norm: float | None = None,
    progress: bool = True,
    accelerator: Any = None,
    overwrite: bool = False,
    keep_last: int | None = None,
    keep_every: int | None = None,
) -> dict[str, Any]:
    """Train ``agent`` on ``dataset`` for ``steps`` optimiser steps; returns a summary dict.

    An ``out_dir`` that already holds a run needs ``resume=True`` (same agent, config and
    dataset, else :class:`TrainingRunError`) or ``overwrite=True``. ``keep_last`` /
    ``keep_every``: checkpoint retention (default: keep every checkpoint).

    ``dataset`` yields dicts in the :mod:`fdvla_gym.spec` training format (images (3, H, W) in
    [0, 1], "observation.state" (26,), "action" (chunk, 7), "action_is_pad" (chunk,), "task" str).
    ``None`` optimiser arguments come from the agent's settings. Returns {"step", "last_losses",
    "checkpoint" (the last agent checkpoint dir), "log" (CSV path)}.
    """
    from accelerate import Accelerator
    from tqdm.auto import tqdm

    if steps <= 0 or batch_size <= 0:
        raise ValueError(
            f"steps and batch_size must be positive, got steps={steps}, batch_size={batch_size}"
        )
    out_dir = Path(out_dir)
    _check_retention(keep_last, keep_every)
    check_run_dir(out_dir, resume=resume, overwrite=overwrite)
    dataset_id = dataset_fingerprint(dataset)
    if resume:
        check_resume_match(latest_checkpoint(out_dir), agent, dataset_id)
    acc = accelerator or Accelerator(cpu=not torch.cuda.is_available())
    if acc.device.type == "cpu" and "OMP_NUM_THREADS" not in os.environ:
        # small models on a 2-core machine: an OpenMP pool that waits on a core busy with the
        # data loader or the simulator makes tiny ops up to ~100x slower; set OMP_NUM_THREADS
        # to use more threads on an idle many-core machine
        torch.set_num_threads(1)
    cfg, warm, decay = _optim_config(agent, steps, dict(lr=lr, weight_decay=weight_decay, betas=betas,
                                     grad_clip_norm=grad_clip_norm, warmup_steps=warmup_steps,
                                     decay_steps=decay_steps, decay_lr=decay_lr))  # fmt: skip
    save_every = save_every or max(1, steps)

    torch.manual_seed(seed + acc.process_index)
    np.random.seed((seed + acc.process_index) % 2**32)
    random.seed(seed + acc.process_index)

    if hasattr(agent, "to"):
        agent.to(acc.device)
    module = _module(agent)
    params, optimizer, scheduler = _make_optimizer(agent, cfg, warm, decay)

    start = 0
    elapsed_before_s = 0.0  # training time of the runs this one resumes
    if resume:
        start, elapsed_before_s = _restore(
            latest_checkpoint(out_dir), agent, optimizer, scheduler, batch_size, seed
        )

    wrapped, optimizer = acc.prepare(agent.model, optimizer)
    original_model = agent.model
    agent.model = wrapped  # DDP under `accelerate launch`; the same module on one process

    sampler = StreamSampler(len(dataset), seed, start * batch_size * acc.num_processes, batch_size,
                            acc.process_index, acc.num_processes)  # fmt: skip
    loader = DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                        collate_fn=_collate, persistent_workers=False,
                        generator=torch.Generator().manual_seed(seed))  # fmt: skip

    log_path = out_dir / LOG_FILE
    log_rows: list[dict[str, Any]] = []
    if acc.is_main_process:
        if overwrite:
            _clear_run(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        if resume and log_path.exists():  # drop rows logged after the checkpoint
            with log_path.open() as f:
                log_rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start]

    def write_log() -> None:
        if acc.is_main_process:
            _write_log(log_path, log_rows)

    def checkpoint(step: int) -> Path:
        ckpt_root = out_dir / CHECKPOINTS_DIR
        final = ckpt_root / f"{step:06d}"
        if acc.is_main_process:
            tmp = ckpt_root / f".tmp-{step:06d}"
            shutil.rmtree(tmp, ignore_errors=True)
            (tmp / STATE_DIR).mkdir(parents=True)
            agent.model = original_model
            try:
                agent.save(tmp / AGENT_DIR)
            finally:
                agent.model = wrapped
            files = _save_training_state(tmp / STATE_DIR, optimizer, scheduler)
            _write_json(dict(step=step, seed=seed, batch_size=batch_size, steps=steps, settings=cfg,
                             warmup_steps=warm, decay_steps=decay, elapsed_s=elapsed(),
                             dataset=dataset_id, files=files),
                        tmp / STATE_DIR / "train.json")  # fmt: skip
            _publish_checkpoint(tmp, final)
            prune_checkpoints(ckpt_root, keep_last, keep_every, protect=final)
            write_log()
        acc.wait_for_everyone()
        return final

    module.train()
    bar = tqdm(
        total=steps, initial=start, disable=not (progress and acc.is_main_process), desc="train"
    )
    last: dict[str, float] = {}
    last_ckpt: Path | None = latest_checkpoint(out_dir) if resume else None
    step = start
    t_last, n_last = time.perf_counter(), 0
    t0 = time.perf_counter()

    def elapsed() -> float:
        return elapsed_before_s + time.perf_counter() - t0

    try:
        data = iter(loader)
        while step < steps:
            batch = next(data)
            losses = agent.compute_loss(batch)
            loss = losses["loss"]
            optimizer.zero_grad(set_to_none=True)
            acc.backward(loss)
            grad_norm = acc.clip_grad_norm_(params, float(cfg["grad_clip_norm"]))
            optimizer.step()
            if hasattr(agent, "after_optimizer_step"):  # e.g. DP3's EMA of the weights
                agent.after_optimizer_step()
            scheduler.step()
            step += 1
            n_last += batch_size * acc.num_processes
            last = {k: float(v.detach()) for k, v in losses.items() if v.dim() == 0}
            if step % log_every == 0 or step == steps:
                now = time.perf_counter()
                sps = n_last / max(now - t_last, 1e-9)
                t_last, n_last = now, 0
                row = {"step": step, "lr": scheduler.get_last_lr()[0], **last,
                       "grad_norm": float(grad_norm), "samples_per_s": sps, "elapsed_s": elapsed()}  # fmt: skip
                log_rows.append(row)
                bar.set_postfix(loss=f"{last['loss']:.4f}", sps=f"{sps:.1f}")
            bar.update(1)
            if step % save_every == 0 or step == steps:
                last_ckpt = checkpoint(step)
    finally:
        bar.close()
        agent.model = original_model
        module.eval()
    write_log()
    return {"step": step, "last_losses": last, "checkpoint": None if last_ckpt is None else last_ckpt / AGENT_DIR,
            "log": log_path, "elapsed_s": elapsed(), "resumed_elapsed_s": elapsed_before_s}  # fmt: skip


# ----------------------------------------------------------------------------- CLI entry
_TRAIN_KEYS = {
    "batch_size", "lr", "save_every", "log_every", "num_workers", "warmup_steps", "decay_steps",
    "decay_lr", "weight_decay", "betas", "grad_clip_norm", "progress", "overwrite", "keep_last",
    "keep_every",
}  # fmt: skip


# agents trained otherwise: by RL (``train_rl``) or not at all
NOT_IMITATION_AGENTS = frozenset({"random", "scripted", "sac", "ppo"})


def _agent_kwargs(
    agent_name: str, p: Mapping[str, Any], overrides: dict[str, Any], train_kw: dict[str, Any]
) -> dict[str, Any]:
    """The agent's config overrides for preset ``p`` (may set the VLA learning rate)."""
    default_size = p.get(f"{agent_name}_preset", p["agent_preset"])
    agent_kw: dict[str, Any] = {"preset": overrides.pop("agent_preset", default_size)}
    try:
        from fdvla_gym.agents.vla.config import AGENT_VARIANTS

        is_vla = agent_name in AGENT_VARIANTS
    except ImportError:  # pragma: no cover
        is_vla = False
    if is_vla:
        agent_kw["chunk_size"] = p["chunk_size"]
        if p["image_size"] is not None:
            agent_kw["image_size"] = p["image_size"]
        agent_kw.update(p.get("vla_overrides", {}))
        if "vla_lr" in p:
            train_kw.setdefault("lr", p["vla_lr"])
    agent_kw.update(overrides)
    return agent_kw


def check_trainable(agent_name: str, agent: Any = None) -> None:
    """Raise ``ValueError`` unless ``agent_name`` (or the built ``agent``) learns from demos."""
    if agent_name in NOT_IMITATION_AGENTS or (
        agent is not None and not hasattr(agent, "compute_loss")
    ):
        rl = " (train it by RL: --task instead of --data)" if agent_name in ("sac", "ppo") else ""
        raise ValueError(
            f"agent {agent_name!r} cannot be trained on demonstrations{rl}; imitation agents: "
            "the VLA family (fdvla, smolvla, ...) and dp3"
        )


def _check_dataset_has_force(agent: Any, dataset: Any, data_dir: str | Path) -> None:
    from fdvla_gym import spec

    features = getattr(getattr(dataset, "meta", None), "features", None)
    needs = bool(getattr(getattr(agent, "config", None), "has_force_token", False))
    if needs and features is not None and spec.FORCE_FEATURE not in features:
        raise ValueError(
            f"agent {agent.name!r} learns from the force window but dataset {data_dir} has no "
            f"{spec.FORCE_FEATURE} (recorded with force_sensor='none')"
        )


def dataset_state_names(data_dir: str | Path) -> tuple[str, ...] | None:
    """Names of a dataset's ``observation.state`` (older datasets: the layout of that length);
    ``None`` when ``data_dir`` has no ``meta/info.json`` (the dataset loader reports that)."""
    from fdvla_gym import spec
    from fdvla_gym.data.reader import LeRobotV3Dataset

    if not (Path(data_dir) / "meta" / "info.json").is_file():
        return None
    feature = LeRobotV3Dataset(data_dir, load_data=False).info["features"][spec.STATE_FEATURE]
    names = feature.get("names")
    if names:
        return tuple(names)
    dim = int(feature["shape"][0])
    for profile in spec.JOINT_TORQUE_PROFILES:
        if len(spec.state_names(profile)) == dim:
            return spec.state_names(profile)
    raise ValueError(f"{data_dir}: observation.state has {dim} entries and no names")


def train_agent(
    agent_name: str,
    data_dir: str | Path,
    preset: str = "cpu",
    steps: int | None = None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    seed: int = 0,
    **overrides: Any,
) -> dict[str, Any]:
    """Build the dataset (``fdvla_gym.data.DemoDataset``) and the agent for a training preset and
    train. ``overrides``: training arguments (batch_size, lr, save_every, overwrite, keep_last,
    keep_every, ...) or agent config fields (e.g. ``chunk_size``, ``image_size``,
    ``agent_preset`` for the model size). Every RNG is seeded with ``seed`` before the agent is
    built, so the same call gives bitwise identical checkpoints."""
    from fdvla_gym import agents
    from fdvla_gym.data import DemoDataset

    if preset not in PRESETS:
        raise ValueError(f"unknown training preset {preset!r}; choose one of {sorted(PRESETS)}")
    check_trainable(agent_name)
    p = dict(PRESETS[preset])
    out_dir = (
        Path(out_dir) if out_dir is not None else Path("outputs/train") / f"{agent_name}_{preset}"
    )
    train_kw = {k: overrides.pop(k) for k in list(overrides) if k in _TRAIN_KEYS}
    check_run_dir(out_dir, resume=resume, overwrite=bool(train_kw.get("overwrite", False)))
    agent_kw = _agent_kwargs(agent_name, p, overrides, train_kw)
    names = dataset_state_names(data_dir)
    if names is not None:  # the agent learns the dataset's state layout
        agent_kw.setdefault("state_dim", len(names))
        agent_kw.setdefault("state_names", names)
    seed_everything(seed)  # before anything random is built
    agent = agents.make(agent_name, **agent_kw)
    check_trainable(agent_name, agent)
    cfg = getattr(agent, "config", None)
    chunk = int(getattr(cfg, "chunk_size", p["chunk_size"]))
    n_obs = int(getattr(cfg, "n_obs_steps", 1) or 1)
    wants_points = "point_cloud" in getattr(agent, "requires", ())
    dataset = DemoDataset(
        data_dir, chunk_size=chunk, n_obs_steps=n_obs, include_point_cloud=wants_points
    )
    _check_dataset_has_force(agent, dataset, data_dir)
    if hasattr(agent, "set_stats"):
        agent.set_stats(dataset.stats)
    for key in ("batch_size", "save_every", "log_every", "keep_last", "keep_every"):
        train_kw.setdefault(key, p.get(key))
    result = train(agent, dataset, steps=int(steps if steps is not None else p["steps"]),
                   out_dir=out_dir, resume=resume, seed=seed, **train_kw)  # fmt: skip
    result["agent"] = agent
    return result
