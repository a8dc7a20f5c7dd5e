"""A run directory is never overwritten implicitly; a resume continues the run it names.

Training into a directory that already holds a run raises :class:`TrainingRunError` unless
``resume=True`` (which checks that the agent, its config and the dataset match the run's and
names what differs) or ``overwrite=True``. Checkpoints are published by renaming a complete
temporary directory into place; ``keep_last`` / ``keep_every`` prune old ones.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fdvla_gym._fs import jsonable
from fdvla_gym.agents.base import CheckpointError, ImitationAgent, read_checkpoint_config
from fdvla_gym.agents.config import PRESET_ALIASES
from fdvla_gym.train.layout import (
    AGENT_DIR,
    CHECKPOINTS_DIR,
    LAST_LINK,
    LOG_FILE,
    STATE_DIR,
    TrainingRunError,
    latest_checkpoint,
)
from fdvla_gym.train.state_io import read_json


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


def clear_run(out_dir: Path) -> None:
    """``overwrite=True``: remove the earlier run's checkpoints and log (nothing else)."""
    shutil.rmtree(out_dir / CHECKPOINTS_DIR, ignore_errors=True)
    (out_dir / LOG_FILE).unlink(missing_ok=True)


def dataset_fingerprint(dataset: Any) -> dict[str, Any]:
    """What identifies a training dataset for resume checks (``dataset.fingerprint()`` if any)."""
    if hasattr(dataset, "fingerprint"):  # a torch Dataset of the user's, or DemoDataset
        return dict(dataset.fingerprint())
    return {"type": type(dataset).__name__, "samples": len(dataset)}


def _plain(config: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(jsonable(config)))


def _run_configs(
    agent: ImitationAgent, stored: Mapping[str, Any], settings: Mapping[str, Any] | None = None
) -> list[dict[str, Any]]:
    """The run's stored config as this version spells it (e.g. an older preset name), first;
    then, for a run written before the one preset vocabulary, how it trained.

    Such a run stored the size name ``tiny`` for the smoke and the cpu preset alike and the
    config's own learning rate although the cpu preset's trainer used its own (``settings``,
    from ``train.json``, records the rate it trained with): it is also read with that rate
    (and, for ``tiny``, this config's preset label), so that only a difference that changes
    the model or the training refuses the resume.
    """
    try:
        config = _plain(type(agent.config).from_dict(dict(stored)).to_dict())
    except (TypeError, ValueError, KeyError):
        return [dict(stored)]
    configs = [config]
    if settings and "lr" in settings:  # the rate it trained with, whatever its config said
        trained = {**config, "lr": float(settings["lr"])}
        if stored.get("preset") in PRESET_ALIASES:
            trained["preset"] = _plain(agent.config.to_dict()).get("preset", config.get("preset"))
        configs.append(trained)
    return configs


def _differences(run: Mapping[str, Any], now: Mapping[str, Any], limit: int = 4) -> str:
    keys = sorted(k for k in set(run) | set(now) if run.get(k) != now.get(k))
    parts = [f"{k}={now.get(k)!r} (run: {run.get(k)!r})" for k in keys[:limit]]
    return ", ".join(parts) + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def check_resume_match(ckpt: Path, agent: ImitationAgent, dataset_id: Mapping[str, Any]) -> None:
    """Refuse to resume ``ckpt`` with another agent, agent config or dataset (names which)."""
    payload = read_checkpoint_config(ckpt / AGENT_DIR)
    info = read_json(ckpt / STATE_DIR / "train.json")
    if payload["agent"] != agent.name:
        raise TrainingRunError(
            f"cannot resume {ckpt.parent.parent}: the run trains agent {payload['agent']!r}, "
            f"not {agent.name!r}; use another --out for a new run"
        )
    run_configs = _run_configs(agent, payload["config"], (info or {}).get("settings"))
    config, run_config = _plain(agent.config.to_dict()), run_configs[0]
    if config not in run_configs:
        raise TrainingRunError(
            f"cannot resume {ckpt.parent.parent}: the agent config differs from the run's: "
            f"{_differences(run_config, config)}"
        )
    run_data = info.get("dataset")
    compare = [k for k in dataset_id if k != "root"]
    if run_data is not None and any(run_data.get(k) != dataset_id[k] for k in compare):
        raise TrainingRunError(
            f"cannot resume {ckpt.parent.parent}: the dataset differs from the run's: "
            f"{_differences({k: run_data.get(k) for k in dataset_id}, dict(dataset_id))}"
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


def check_retention(keep_last: int | None, keep_every: int | None) -> None:
    """ValueError for a ``keep_last`` below 1 or a negative ``keep_every``."""
    if keep_last is not None and keep_last < 1:
        raise ValueError(f"keep_last must be >= 1 (or None to keep all), got {keep_last}")
    if keep_every is not None and keep_every < 0:
        raise ValueError(f"keep_every must be >= 0, got {keep_every}")


def publish_checkpoint(tmp: Path, final: Path) -> None:
    """Rename a complete checkpoint into place and point ``last`` at it (atomic swaps)."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link_tmp = final.parent / f".last-{final.name}"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(final.name, link_tmp)
    os.replace(link_tmp, final.parent / LAST_LINK)
