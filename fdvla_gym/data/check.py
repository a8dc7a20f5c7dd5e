"""``fdvla-gym check DATASET``: decode every stored frame and report every problem at once.

::

    from fdvla_gym.data.check import check_dataset
    report = check_dataset("data/press_button")
    report["problems"]        # [] for a healthy dataset
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.data._io import INDEX_FEATURES
from fdvla_gym.data.errors import DatasetError
from fdvla_gym.data.reader import LeRobotV3Dataset, column_to_numpy, decode_png


def _image_problems(
    ds: LeRobotV3Dataset, key: str, eps: np.ndarray, frames: np.ndarray
) -> list[str]:
    ft = ds.features[key]
    want = tuple(int(x) for x in ft["shape"][:2])
    blobs = ds.column(key)
    problems = []
    for blob, ep, fr in zip(blobs, eps, frames, strict=True):
        where = f"episode {int(ep)}, frame {int(fr)}: {key}"
        try:
            img = decode_png(blob)
        except Exception as err:  # PIL raises OSError, SyntaxError, ValueError, zlib.error, ...
            problems.append(f"{where} is a corrupt image ({type(err).__name__}: {err})")
            continue
        if img.shape[:2] != want:
            problems.append(f"{where} is {img.shape[0]}x{img.shape[1]}, the feature says {want}")
    return problems


def _array_problems(
    ds: LeRobotV3Dataset, key: str, eps: np.ndarray, frames: np.ndarray
) -> list[str]:
    ft = ds.features[key]
    if not str(ft["dtype"]).startswith("float"):
        return []
    values = column_to_numpy(ds.table[key], ft)
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    return [
        f"episode {int(eps[i])}, frame {int(frames[i])}: {key} holds non-finite values"
        for i in np.flatnonzero(bad)
    ]


def check_dataset(root: str | Path) -> dict[str, Any]:
    """Open the dataset at ``root``, decode every image and scan every float feature.

    Returns ``{"root", "episodes", "frames", "images_checked", "problems"}``; ``problems`` lists
    every problem found (each naming episode and frame), or the one metadata problem that
    stopped the dataset from opening.
    """
    root = Path(root)
    report: dict[str, Any] = {"root": str(root), "episodes": 0, "frames": 0, "images_checked": 0}
    try:
        ds = LeRobotV3Dataset(root)
    except (DatasetError, OSError, ValueError) as err:
        report["problems"] = [str(err)]
        return report
    report.update(episodes=ds.total_episodes, frames=ds.total_frames)
    problems: list[str] = []
    if ds.total_frames:
        eps = ds.column("episode_index")
        frames = ds.column("frame_index")
        for key, ft in ds.features.items():
            if ft["dtype"] in ("image", "video"):
                problems += _image_problems(ds, key, eps, frames)
                report["images_checked"] += ds.total_frames
            elif key not in INDEX_FEATURES:
                problems += _array_problems(ds, key, eps, frames)
    report["problems"] = problems
    return report
