"""Training of imitation agents (:class:`~fdvla_gym.agents.base.ImitationAgent`) on
demonstrations.

::

    from fdvla_gym.train import train, train_agent
    train(agent, dataset, steps=1000, batch_size=16, out_dir="outputs/train/fdvla")
    train_agent("fdvla", "data/insert_plug", preset="cpu", out_dir="outputs/train/fdvla")

The contract with the agent is :class:`~fdvla_gym.agents.base.ImitationAgent`:
``compute_loss(batch, module) -> dict[str, Tensor]`` with a scalar ``"loss"`` (other scalar
entries are logged, e.g. ``loss_flow``, ``loss_dist``, ``target_var``), ``module()`` (the
``nn.Module`` the trainer wraps and optimises), ``trainable_parameters()``,
``optimizer_preset()`` / ``scheduler_preset()`` (owned by the agent's config),
``after_optimizer_step()``, ``set_stats``, ``data_request()``, ``save`` / ``load_weights``.

Optimiser AdamW, cosine schedule with linear warm-up (LeRobot's ``CosineDecayWithWarmup``: when
neither ``warmup_steps`` nor ``decay_steps`` is given and training is shorter than the agent's
``decay_steps``, warm-up and decay are scaled down proportionally; pass both explicitly to plan a
run that will be interrupted and resumed), gradient clipping, an ``accelerate.Accelerator``
(single process on CPU, or ``accelerate launch``), a tqdm bar with loss and samples/s,
``train_log.csv`` with every logged loss, and periodic atomic checkpoints::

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

Modules (bottom up): ``layout`` (run directory names), ``schedule`` (AdamW, cosine with
warm-up), ``data_order`` (seeded resumable sampler, collation), ``state_io`` (optimizer / RNG
state without pickle), ``run_safety`` (run directory and resume checks, publishing, pruning),
``loop`` (:func:`train`), ``presets`` (:data:`PRESETS`), ``entry`` (:func:`train_agent`).
"""

from fdvla_gym.agents.config import TrainPreset
from fdvla_gym.train.data_order import StreamSampler, collate
from fdvla_gym.train.entry import TRAIN_KEYS, check_trainable, dataset_state_names, train_agent
from fdvla_gym.train.layout import (
    AGENT_DIR,
    CHECKPOINTS_DIR,
    LAST_LINK,
    LOG_FILE,
    STATE_DIR,
    TrainingRunError,
    latest_checkpoint,
)
from fdvla_gym.train.loop import train
from fdvla_gym.train.presets import PRESETS, agent_kwargs, train_preset
from fdvla_gym.train.run_safety import (
    check_resume_match,
    check_run_dir,
    dataset_fingerprint,
    prune_checkpoints,
    seed_everything,
)
from fdvla_gym.train.schedule import CosineWithWarmup, scaled_schedule
from fdvla_gym.train.state_io import optimizer_state_from_files, optimizer_state_to_files

__all__ = [
    "AGENT_DIR",
    "CHECKPOINTS_DIR",
    "LAST_LINK",
    "LOG_FILE",
    "PRESETS",
    "STATE_DIR",
    "TRAIN_KEYS",
    "CosineWithWarmup",
    "StreamSampler",
    "TrainPreset",
    "TrainingRunError",
    "agent_kwargs",
    "check_resume_match",
    "check_run_dir",
    "check_trainable",
    "collate",
    "dataset_fingerprint",
    "dataset_state_names",
    "latest_checkpoint",
    "optimizer_state_from_files",
    "optimizer_state_to_files",
    "prune_checkpoints",
    "scaled_schedule",
    "seed_everything",
    "train",
    "train_agent",
    "train_preset",
]
