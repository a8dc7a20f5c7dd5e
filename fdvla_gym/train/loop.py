"""The training loop: AdamW on an :class:`~fdvla_gym.agents.base.ImitationAgent`, an
``accelerate.Accelerator``, a tqdm bar, ``train_log.csv`` and periodic atomic checkpoints.

The trainer wraps the module the agent gives it (:meth:`ImitationAgent.module`; DDP under
``accelerate launch``) and passes the wrapper to ``agent.compute_loss(batch, wrapped)``; it never
changes an attribute of the agent.
"""

from __future__ import annotations

import csv
import json
import os
import random
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from fdvla_gym._fs import atomic_write
from fdvla_gym.agents.base import ImitationAgent
from fdvla_gym.train.data_order import (
    PositionedDataset,
    StreamSampler,
    collate,
    keyframes,
    oversampled_indices,
)
from fdvla_gym.train.layout import (
    AGENT_DIR,
    CHECKPOINTS_DIR,
    LOG_FILE,
    STATE_DIR,
    latest_checkpoint,
)
from fdvla_gym.train.run_safety import (
    check_resume_match,
    check_retention,
    check_run_dir,
    clear_run,
    dataset_fingerprint,
    prune_checkpoints,
    publish_checkpoint,
)
from fdvla_gym.train.schedule import make_optimizer, optim_config
from fdvla_gym.train.state_io import restore, save_training_state, write_json


@dataclass
class _Run:
    """What one call of :func:`train` holds while it runs."""

    agent: ImitationAgent
    acc: Any
    out_dir: Path
    steps: int
    batch_size: int
    seed: int
    cfg: dict[str, Any]
    warm: int
    decay: int
    dataset_id: dict[str, Any]
    keep_last: int | None
    keep_every: int | None
    wrapped: torch.nn.Module | None = None
    params: list[torch.nn.Parameter] = field(default_factory=list)
    optimizer: Any = None
    scheduler: Any = None
    log_rows: list[dict[str, Any]] = field(default_factory=list)
    start_step: int = 0  # the resumed checkpoint's step
    per_sample_noise: bool = False  # samples carry position seeds for their training noise
    last_ckpt: Path | None = None  # the last checkpoint this call wrote
    elapsed_before_s: float = 0.0  # training time of the runs this one resumes
    t0: float = field(default_factory=time.perf_counter)

    @property
    def log_path(self) -> Path:
        return self.out_dir / LOG_FILE

    def elapsed(self) -> float:
        return self.elapsed_before_s + time.perf_counter() - self.t0


def train(
    agent: ImitationAgent,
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
    per_sample_noise: bool | None = None,
    compile: bool = False,
) -> dict[str, Any]:
    """Train ``agent`` on ``dataset`` for ``steps`` optimiser steps; returns a summary dict.

    An ``out_dir`` that already holds a run needs ``resume=True`` (same agent, config and
    dataset, else :class:`TrainingRunError`) or ``overwrite=True``. ``keep_last`` /
    ``keep_every``: checkpoint retention (default: keep every checkpoint). ``per_sample_noise``:
    each sample carries a seed from its stream position and the agent draws its training noise
    from it, so the noise does not depend on how the global batch is split over processes
    (None: on with several processes, off in one, which keeps one-process runs bitwise as
    before; a one-process run with it on matches a multi-process run of the same global batch).
    ``compile``: :meth:`~ImitationAgent.compile_training` first (the same losses up to float
    rounding, not bitwise; off by default).

    ``dataset`` yields dicts in the :mod:`fdvla_gym.spec` training format (images (3, H, W) in
    [0, 1], "observation.state" (26,), "action" (chunk, 7), "action_is_pad" (chunk,), "task"
    str). ``None`` optimiser arguments come from the agent's presets
    (:meth:`~ImitationAgent.optimizer_preset`, :meth:`~ImitationAgent.scheduler_preset`).
    Returns {"step", "last_losses", "checkpoint" (the last agent checkpoint dir), "log" (CSV
    path), "elapsed_s", "resumed_elapsed_s"}.
    """
    if compile:  # before the run directory is touched: an agent without it is refused first
        agent.compile_training()
    overrides = dict(lr=lr, weight_decay=weight_decay, betas=betas, grad_clip_norm=grad_clip_norm,
                     warmup_steps=warmup_steps, decay_steps=decay_steps, decay_lr=decay_lr)  # fmt: skip
    run = _start(agent, dataset, steps, batch_size, Path(out_dir), resume, overwrite, seed,
                 overrides, accelerator, keep_last, keep_every)  # fmt: skip
    run.per_sample_noise = _per_sample_noise(run, resume, per_sample_noise)
    loader = _loader(run, dataset, run.start_step, num_workers, run.per_sample_noise)
    _open_log(run, resume, overwrite, run.start_step)
    resumed = latest_checkpoint(run.out_dir) if resume else None
    step, last = _run_steps(run, loader, save_every or max(1, steps), log_every, progress)
    last_ckpt = run.last_ckpt or resumed
    _write_log(run)
    return {"step": step, "last_losses": last,
            "checkpoint": None if last_ckpt is None else last_ckpt / AGENT_DIR,
            "log": run.log_path, "elapsed_s": run.elapsed(),
            "resumed_elapsed_s": run.elapsed_before_s}  # fmt: skip


def _start(
    agent: ImitationAgent,
    dataset: Dataset,
    steps: int,
    batch_size: int,
    out_dir: Path,
    resume: bool,
    overwrite: bool,
    seed: int,
    overrides: dict[str, Any],
    accelerator: Any,
    keep_last: int | None,
    keep_every: int | None,
) -> _Run:
    """Check the arguments and the run directory, seed, build the optimiser, restore a resumed
    checkpoint and wrap the agent's module (this order is part of the run's reproducibility)."""
    if not isinstance(agent, ImitationAgent):
        raise TypeError(
            f"agent {getattr(agent, 'name', agent)!r} is not an ImitationAgent (it does not "
            "learn from demonstrations)"
        )
    if steps <= 0 or batch_size <= 0:
        raise ValueError(
            f"steps and batch_size must be positive, got steps={steps}, batch_size={batch_size}"
        )
    check_retention(keep_last, keep_every)
    check_run_dir(out_dir, resume=resume, overwrite=overwrite)
    dataset_id = dataset_fingerprint(dataset)
    if resume:
        check_resume_match(latest_checkpoint(out_dir), agent, dataset_id)
    acc = _accelerator(accelerator)
    cfg, warm, decay = optim_config(agent, steps, overrides)
    run = _Run(agent, acc, out_dir, steps, batch_size, seed, cfg, warm, decay, dataset_id,
               keep_last, keep_every)  # fmt: skip
    torch.manual_seed(seed + acc.process_index)
    np.random.seed((seed + acc.process_index) % 2**32)
    random.seed(seed + acc.process_index)
    agent.to(acc.device)
    run.params, optimizer, run.scheduler = make_optimizer(agent, cfg, warm, decay)
    if resume:
        run.start_step, run.elapsed_before_s = restore(
            latest_checkpoint(out_dir),
            agent,
            optimizer,
            run.scheduler,
            batch_size,
            seed,
            acc.num_processes,
        )
    # DDP under `accelerate launch`; the same module on one process
    run.wrapped, run.optimizer = acc.prepare(agent.module(), optimizer)
    return run


def _accelerator(accelerator: Any) -> Any:
    from accelerate import Accelerator, DistributedDataParallelKwargs

    # some agents' modules hold parameters a training step does not use (e.g. inference-only
    # heads): DDP must look for them, else its second step fails waiting for their gradients
    ddp = DistributedDataParallelKwargs(find_unused_parameters=True)
    acc = accelerator or Accelerator(cpu=not torch.cuda.is_available(), kwargs_handlers=[ddp])
    if acc.device.type == "cpu" and "OMP_NUM_THREADS" not in os.environ:
        # small models on a 2-core machine: an OpenMP pool that waits on a core busy with the
        # data loader or the simulator makes tiny ops up to ~100x slower; set OMP_NUM_THREADS
        # to use more threads on an idle many-core machine
        torch.set_num_threads(1)
    return acc


def _per_sample_noise(run: _Run, resume: bool, asked: bool | None) -> bool:
    """``asked``, else what the resumed run used (so that a resume goes on drawing its noise
    the same way on any number of processes), else on with several processes."""
    if asked is not None:
        return bool(asked)
    if resume and (last := latest_checkpoint(run.out_dir)) is not None:
        stored = json.loads((last / STATE_DIR / "train.json").read_text())
        if "per_sample_noise" in stored:
            return bool(stored["per_sample_noise"])
    return run.acc.num_processes > 1


def _loader(
    run: _Run, dataset: Dataset, start: int, num_workers: int, positions: bool
) -> DataLoader:
    acc, bs = run.acc, run.batch_size
    sampler = StreamSampler(len(dataset), run.seed, start * bs * acc.num_processes, bs,
                            acc.process_index, acc.num_processes, positions=positions,
                            indices=_epoch_indices(run.agent, dataset))  # fmt: skip
    data = PositionedDataset(dataset, run.seed) if positions else dataset
    return DataLoader(data, batch_size=bs, sampler=sampler,
                      num_workers=num_workers,
                      collate_fn=collate, persistent_workers=False,
                      generator=torch.Generator().manual_seed(run.seed))  # fmt: skip


def _epoch_indices(agent: ImitationAgent, dataset: Dataset) -> np.ndarray | None:
    """The dataset indices an epoch reads when the agent asks for its keyframes more often
    (:attr:`DataRequest.keyframe_repeat`); None: every index once."""
    repeat = agent.data_request().keyframe_repeat
    if repeat == 1:
        return None
    if not hasattr(dataset, "frame_actions"):
        raise ValueError(
            f"keyframe_repeat={repeat} needs a dataset of demo episodes (DemoDataset), "
            f"got {type(dataset).__name__}"
        )
    return oversampled_indices(keyframes(*dataset.frame_actions()), repeat)


def _open_log(run: _Run, resume: bool, overwrite: bool, start: int) -> None:
    """Clear an overwritten run; on resume keep the log rows up to the checkpoint."""
    if not run.acc.is_main_process:
        return
    if overwrite:
        clear_run(run.out_dir)
    run.out_dir.mkdir(parents=True, exist_ok=True)
    if resume and run.log_path.exists():  # drop rows logged after the checkpoint
        with run.log_path.open() as f:
            run.log_rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start]


def _run_steps(
    run: _Run, loader: DataLoader, save_every: int, log_every: int, progress: bool
) -> tuple[int, dict[str, float]]:
    """Optimiser steps from the start step to ``run.steps``; (last step, last losses)."""
    from tqdm.auto import tqdm

    module = run.agent.module()
    module.train()
    bar = tqdm(total=run.steps, initial=run.start_step,
               disable=not (progress and run.acc.is_main_process), desc="train")  # fmt: skip
    step, last = run.start_step, {}
    t_last, n_last = time.perf_counter(), 0
    run.t0 = time.perf_counter()
    try:
        data = iter(loader)
        while step < run.steps:
            losses, grad_norm = _optimizer_step(run, next(data))
            step += 1
            n_last += run.batch_size * run.acc.num_processes
            last = _logged_losses(run, losses)
            if step % log_every == 0 or step == run.steps:
                now = time.perf_counter()
                sps = n_last / max(now - t_last, 1e-9)
                t_last, n_last = now, 0
                run.log_rows.append({"step": step, "lr": run.scheduler.get_last_lr()[0], **last,
                                     "grad_norm": float(grad_norm), "samples_per_s": sps,
                                     "elapsed_s": run.elapsed()})  # fmt: skip
                bar.set_postfix(loss=f"{last['loss']:.4f}", sps=f"{sps:.1f}")
            bar.update(1)
            if step % save_every == 0 or step == run.steps:
                run.last_ckpt = _checkpoint(run, step)
    finally:
        bar.close()
        module.eval()
    return step, last


def _logged_losses(run: _Run, losses: dict[str, torch.Tensor]) -> dict[str, float]:
    """The step's scalar losses; with several processes the mean over processes (all-reduced),
    which for a batch-mean loss over equal per-process batches is the global batch's loss."""
    names = [k for k, v in losses.items() if v.dim() == 0]
    values = torch.stack([losses[k].detach().float() for k in names])
    if run.acc.num_processes > 1:
        values = run.acc.reduce(values, reduction="mean")
    return dict(zip(names, values.tolist()))


def _optimizer_step(run: _Run, batch: dict[str, Any]) -> tuple[dict[str, torch.Tensor], Any]:
    """One step: loss through the wrapped module, backward, clip, AdamW, agent hook, schedule."""
    losses = run.agent.compute_loss(batch, run.wrapped)
    run.optimizer.zero_grad(set_to_none=True)
    run.acc.backward(losses["loss"])
    grad_norm = run.acc.clip_grad_norm_(run.params, float(run.cfg["grad_clip_norm"]))
    run.optimizer.step()
    run.agent.after_optimizer_step()  # e.g. DP3's EMA of the weights
    run.scheduler.step()
    return losses, grad_norm


def _checkpoint(run: _Run, step: int) -> Path:
    """Write the agent and the training state into a temporary directory, publish it as
    ``checkpoints/<step>`` (``last`` points at it), prune, rewrite the log."""
    ckpt_root = run.out_dir / CHECKPOINTS_DIR
    final = ckpt_root / f"{step:06d}"
    if run.acc.is_main_process:
        tmp = ckpt_root / f".tmp-{step:06d}"
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / STATE_DIR).mkdir(parents=True)
        run.agent.save(tmp / AGENT_DIR)
        files = save_training_state(tmp / STATE_DIR, run.optimizer, run.scheduler)
        write_json(dict(step=step, seed=run.seed, batch_size=run.batch_size,
                        num_processes=run.acc.num_processes, steps=run.steps,
                        per_sample_noise=run.per_sample_noise,
                        settings=run.cfg, warmup_steps=run.warm, decay_steps=run.decay,
                        elapsed_s=run.elapsed(), dataset=run.dataset_id, files=files),
                   tmp / STATE_DIR / "train.json")  # fmt: skip
        publish_checkpoint(tmp, final)
        prune_checkpoints(ckpt_root, run.keep_last, run.keep_every, protect=final)
        _write_log(run)
    run.acc.wait_for_everyone()
    return final


def _write_log(run: _Run) -> None:
    """Rewrite the CSV loss log atomically (columns: union of the rows' keys, in order)."""
    if not run.acc.is_main_process or not run.log_rows:
        return
    fields: list[str] = []
    for r in run.log_rows:
        fields.extend(k for k in r if k not in fields)

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(run.log_rows)

    atomic_write(run.log_path, write)
