"""A training run's directory layout and the error for a run that cannot be used as asked.

::

    out_dir/train_log.csv
    out_dir/checkpoints/<step:06d>/agent/            the agent checkpoint (agent.save)
    out_dir/checkpoints/<step:06d>/training_state/   optimizer, scheduler, RNG, train.json
    out_dir/checkpoints/last -> <step:06d>
"""

from __future__ import annotations

from pathlib import Path

CHECKPOINTS_DIR = "checkpoints"
LAST_LINK = "last"
AGENT_DIR = "agent"
STATE_DIR = "training_state"
LOG_FILE = "train_log.csv"


class TrainingRunError(ValueError):
    """A training run directory cannot be used as asked (it would be overwritten, or a resume
    does not match the run it continues)."""


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The ``checkpoints/last`` directory of a training run, or None."""
    link = Path(out_dir) / CHECKPOINTS_DIR / LAST_LINK
    return link.resolve() if link.exists() else None
