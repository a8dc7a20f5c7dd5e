"""Errors of the data layer."""

from __future__ import annotations


class DatasetError(ValueError):
    """A directory is not a LeRobot v3.0 dataset, is corrupt, or does not match what was asked."""


class CorruptFrameError(DatasetError):
    """A stored frame (e.g. one PNG image) cannot be decoded; the message names the dataset,
    the feature, the episode and the frame index."""


class DatasetLockedError(DatasetError, RuntimeError):
    """Another writer (e.g. a concurrent ``collect``) holds the dataset's lock."""
