"""Fixtures for the data-layer tests."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from _data_fakes import ensure_fdvla_gym_importable  # noqa: E402

ensure_fdvla_gym_importable()
