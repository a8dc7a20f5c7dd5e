"""Demonstration datasets in the LeRobot v3.0 on-disk layout.

- :class:`LeRobotV3Writer` records episodes crash-safely (``open_or_create`` resumes);
- :class:`LeRobotV3Dataset` reads frames back, :class:`DemoDataset` yields PyTorch training
  samples with action chunks and padding masks, :func:`load_stats` the normalisation stats;
- :func:`collect` records successful scripted-expert episodes of a task.
"""

from fdvla_gym.data.collect import collect, default_features, resolve_task
from fdvla_gym.data.errors import DatasetError
from fdvla_gym.data.reader import DemoDataset, LeRobotV3Dataset, load_stats
from fdvla_gym.data.writer import LeRobotV3Writer

__all__ = [
    "DatasetError",
    "DemoDataset",
    "LeRobotV3Dataset",
    "LeRobotV3Writer",
    "collect",
    "default_features",
    "load_stats",
    "resolve_task",
]
