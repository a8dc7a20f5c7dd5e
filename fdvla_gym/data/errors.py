"""Errors of the data layer."""

from __future__ import annotations


class DatasetError(ValueError):
    """A directory is not a LeRobot v3.0 dataset, is corrupt, or does not match what was asked."""
