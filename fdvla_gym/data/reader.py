"""Reading LeRobot v3.0 datasets: :class:`LeRobotV3Dataset` (raw frames) and :class:`DemoDataset`
(PyTorch training samples with action chunks).

Only what ``meta/info.json`` commits is read: episode rows, tasks and data rows past its
``total_episodes`` / ``total_tasks`` / ``total_frames`` (left by an interrupted save) are ignored.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from PIL import Image

from fdvla_gym import spec
from fdvla_gym.data._io import CODEBASE_VERSION, DATA_PATH, EPISODES_PATH, INFO_PATH, STATS_PATH
from fdvla_gym.data._io import TASKS_PATH as _TASKS_PATH
from fdvla_gym.data.errors import CorruptFrameError, DatasetError
from fdvla_gym.data.stats import (
    STAT_KEYS,
    Stats,
    aggregate_stats,
    stat_shape,
    stats_from_json,
)

# ----------------------------------------------------------------------------- metadata


def read_info(root: str | Path) -> dict[str, Any]:
    """``meta/info.json`` of a v3.0 dataset, or :class:`DatasetError` saying what is missing."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"dataset directory {root} does not exist")
    if not root.is_dir():
        raise DatasetError(f"{root} is not a directory")
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetError(f"{root} is not a LeRobot dataset: {INFO_PATH} is missing")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path} is not valid JSON: {e}") from e
    if not isinstance(info, dict):
        raise DatasetError(f"{path} does not hold a JSON object")
    missing = [
        k
        for k in ("codebase_version", "fps", "features", "total_episodes", "total_frames")
        if k not in info
    ]
    if missing:
        raise DatasetError(f"{path} lacks {missing}")
    if info["codebase_version"] != CODEBASE_VERSION:
        raise DatasetError(
            f"{root} is a LeRobot {info['codebase_version']} dataset; only {CODEBASE_VERSION} is supported"
        )
    return info


def read_tasks(root: str | Path, total_tasks: int) -> list[str]:
    """Task strings by ``task_index`` (the first ``total_tasks``)."""
    path = Path(root) / _TASKS_PATH
    if total_tasks == 0:
        return []
    if not path.is_file():
        raise DatasetError(f"{root}: {_TASKS_PATH} is missing ({total_tasks} tasks in info.json)")
    df = pd.read_parquet(path)
    if "task_index" not in df.columns:
        raise DatasetError(f"{path} has no task_index column")
    df = df[df["task_index"] < total_tasks].sort_values("task_index")
    tasks = [str(t) for t in df.index]
    if list(df["task_index"]) != list(range(total_tasks)):
        raise DatasetError(f"{path} does not hold task_index 0..{total_tasks - 1}")
    return tasks


def _stats_from_row(row: Mapping[str, Any], features: Mapping[str, Mapping[str, Any]]) -> Stats:
    out: Stats = {}
    for key, ft in features.items():
        if f"stats/{key}/mean" not in row or row[f"stats/{key}/mean"] is None:
            continue
        shape = stat_shape(ft)
        st = {}
        for stat in STAT_KEYS:
            v = row[f"stats/{key}/{stat}"]
            if stat == "count":
                st[stat] = np.asarray(v, dtype=np.int64).reshape(1)
            else:
                st[stat] = np.asarray(v, dtype=np.float64).reshape(shape)
        out[key] = st
    return out


def read_episode_rows(
    root: str | Path, features: Mapping[str, Mapping[str, Any]], total_episodes: int
) -> tuple[list[dict[str, Any]], list[Stats], int]:
    """The committed episode rows (python values), their per-episode stats, and how many rows
    the episodes table holds on disk (more than ``total_episodes`` after an interrupted save)."""
    root = Path(root)
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    if total_episodes == 0:
        return [], [], (pq.read_metadata(path).num_rows if path.is_file() else 0)
    ep_dir = root / "meta" / "episodes"
    files = sorted(ep_dir.rglob("*.parquet")) if ep_dir.is_dir() else []
    if not files:
        raise DatasetError(
            f"{root}: episodes table {EPISODES_PATH.format(chunk_index=0, file_index=0)} is missing"
        )
    table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="permissive")
    n_on_disk = table.num_rows
    table = table.filter(pc.less(table["episode_index"], pa.scalar(total_episodes, pa.int64())))
    table = table.sort_by("episode_index")
    rows = table.to_pylist()
    if [r["episode_index"] for r in rows] != list(range(total_episodes)):
        raise DatasetError(
            f"{root}: the episodes table does not hold episodes 0..{total_episodes - 1} "
            f"that {INFO_PATH} claims"
        )
    pos = 0
    for r in rows:
        if r["dataset_from_index"] != pos or r["dataset_to_index"] - pos != r["length"]:
            raise DatasetError(
                f"{root}: episode {r['episode_index']} has an inconsistent frame range"
            )
        pos = r["dataset_to_index"]
    stats = [_stats_from_row(r, features) for r in rows]
    return rows, stats, n_on_disk


# ----------------------------------------------------------------------------- arrow -> numpy


def column_to_numpy(col: pa.ChunkedArray | pa.Array, ft: Mapping[str, Any]) -> np.ndarray:
    """A numeric feature column -> ``(T, *shape)`` numpy array (``(T,)`` for shape ``[1]``)."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    shape = [int(s) for s in ft["shape"]]
    if shape == [1]:
        return arr.to_numpy(zero_copy_only=False)
    n = len(arr)
    for _ in shape:
        arr = arr.flatten()
    return arr.to_numpy(zero_copy_only=False).reshape(n, *shape)


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png(data: bytes) -> None:
    """Raise ``ValueError`` unless ``data`` is a PNG whose every chunk's CRC is intact.

    PIL checks only some chunks' CRCs; a flipped byte inside the image data can otherwise
    decode to wrong pixels without an error.
    """
    if not isinstance(data, (bytes, bytearray)) or data[:8] != PNG_SIGNATURE:
        raise ValueError("not a PNG (bad signature)")
    pos, n = 8, len(data)
    while pos + 12 <= n:
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        end = pos + 8 + length
        if end + 4 > n:
            raise ValueError(f"PNG chunk {kind!r} runs past the end of the data (truncated)")
        if zlib.crc32(data[pos + 4 : end]) != int.from_bytes(data[end : end + 4], "big"):
            raise ValueError(f"PNG chunk {kind!r} fails its CRC check")
        if kind == b"IEND":
            return
        pos = end + 4
    raise ValueError("PNG has no IEND chunk (truncated)")


def decode_png(data: bytes, size: tuple[int, int] | None = None) -> np.ndarray:
    """PNG bytes -> ``(H, W, 3)`` uint8 (resized bilinearly to ``size = (H, W)`` if given).

    Raises ``ValueError`` (or PIL's ``OSError``) for corrupt data; see :func:`decode_frame`.
    """
    check_png(data)
    img = Image.open(io.BytesIO(data)).convert("RGB")
    if size is not None and (img.height, img.width) != tuple(size):
        img = img.resize((size[1], size[0]), Image.BILINEAR)
    return np.asarray(img)


def decode_frame(
    data: bytes, size: tuple[int, int] | None, root: Path, key: str, episode: int, frame: int
) -> np.ndarray:
    """:func:`decode_png`, with a :class:`CorruptFrameError` naming dataset, feature, episode
    and frame for undecodable data."""
    try:
        return decode_png(data, size)
    except Exception as err:  # PIL raises OSError, SyntaxError, ValueError, zlib.error, ...
        raise CorruptFrameError(
            f"dataset {root}: corrupt image {key} in episode {episode}, frame {frame} "
            f"({type(err).__name__}: {err}); run 'fdvla-gym check {root}' to list every problem"
        ) from err


# ----------------------------------------------------------------------------- dataset


class LeRobotV3Dataset:
    """Random access to the committed frames of a LeRobot v3.0 dataset (image mode).

    Attributes: ``info`` (meta/info.json), ``features``, ``fps``, ``total_episodes``,
    ``total_frames``, ``tasks`` (strings by task_index), ``episodes`` (pandas DataFrame, one row
    per episode, stats columns dropped), ``episode_stats`` (list of per-episode stats) and
    ``stats`` (``{feature: {stat: np.ndarray}}``). ``ds[i]`` is frame ``i`` (global index): images
    ``(H, W, 3)`` uint8, arrays of their feature shape, ints, and ``"task"`` (str).

    ``load_data=False`` reads the metadata only.
    """

    def __init__(self, root: str | Path, *, load_data: bool = True) -> None:
        self.root = Path(root)
        self.info = read_info(self.root)
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.fps = int(self.info["fps"])
        self.total_episodes = int(self.info["total_episodes"])
        self.total_frames = int(self.info["total_frames"])
        self.tasks = read_tasks(self.root, int(self.info.get("total_tasks", 0)))
        rows, self.episode_stats, _ = read_episode_rows(
            self.root, self.features, self.total_episodes
        )
        if rows and rows[-1]["dataset_to_index"] != self.total_frames:
            raise DatasetError(
                f"{self.root}: episodes cover {rows[-1]['dataset_to_index']} frames, "
                f"info.json says {self.total_frames}"
            )
        self.episodes = pd.DataFrame(
            [{k: v for k, v in r.items() if not k.startswith("stats/")} for r in rows]
        )
        self.stats = self._load_stats()
        self.table: pa.Table | None = self._load_data() if load_data else None

    def _load_stats(self) -> Stats:
        path = self.root / STATS_PATH
        stats: Stats | None = None
        if path.is_file():
            try:
                stats = stats_from_json(json.loads(path.read_text()))
            except (OSError, ValueError):
                stats = None
        # stats.json is written just before info.json: after a crash between the two it may
        # count one episode more than was committed. Re-aggregate from the episodes table then.
        # (Numeric counts are frame counts; image counts may be a sample in LeRobot's own files.)
        expected = self.total_frames
        ok = stats is not None and all(
            int(np.asarray(st.get("count", [-1])).reshape(-1)[0]) == expected
            for key, st in stats.items()
            if self.features.get(key, {}).get("dtype") not in ("image", "video")
        )
        if stats is not None and self.total_episodes == 0:
            return {}
        if ok:
            return stats  # type: ignore[return-value]
        if self.episode_stats and all(self.episode_stats):
            return aggregate_stats(self.episode_stats)
        return stats or {}

    def _load_data(self) -> pa.Table:
        keys = sorted(
            {
                (int(c), int(f))
                for c, f in zip(
                    self.episodes.get("data/chunk_index", []),
                    self.episodes.get("data/file_index", []),
                    strict=True,
                )
            }
        )
        tables = []
        for c, f in keys:
            path = self.root / DATA_PATH.format(chunk_index=c, file_index=f)
            if not path.is_file():
                raise DatasetError(
                    f"{self.root}: data file {path.relative_to(self.root)} is missing"
                )
            t = pq.read_table(path)
            missing = [k for k in self.features if k not in t.column_names]
            if missing:
                raise DatasetError(f"{path} lacks columns {missing}")
            t = t.select(list(self.features))
            tables.append(t.filter(pc.less(t["index"], pa.scalar(self.total_frames, pa.int64()))))
        if not tables:
            return pa.table({})
        table = pa.concat_tables(tables)
        idx = table["index"].to_numpy()
        if len(idx) != self.total_frames or not np.array_equal(idx, np.arange(self.total_frames)):
            raise DatasetError(
                f"{self.root}: data files hold {len(idx)} frames, not the frames "
                f"0..{self.total_frames - 1} that {INFO_PATH} claims"
            )
        return table

    # -- access

    def __len__(self) -> int:
        return self.total_frames

    def _require_data(self) -> pa.Table:
        if self.table is None:
            raise RuntimeError("dataset opened with load_data=False")
        return self.table

    def column(self, key: str) -> np.ndarray | list[bytes]:
        """A whole column: numeric -> ``(total_frames, *shape)`` array; image -> PNG bytes list."""
        table = self._require_data()
        if key not in self.features:
            raise KeyError(f"no feature {key!r}; features: {list(self.features)}")
        ft = self.features[key]
        if ft["dtype"] in ("image", "video"):
            return table[key].combine_chunks().field("bytes").to_pylist()
        return column_to_numpy(table[key], ft)

    def episode_range(self, episode_index: int) -> tuple[int, int]:
        """Global frame range ``[from, to)`` of an episode."""
        if not 0 <= episode_index < self.total_episodes:
            raise IndexError(f"episode {episode_index} out of range 0..{self.total_episodes - 1}")
        row = self.episodes.iloc[episode_index]
        return int(row["dataset_from_index"]), int(row["dataset_to_index"])

    def __getitem__(self, i: int) -> dict[str, Any]:
        table = self._require_data()
        if not -self.total_frames <= i < self.total_frames:
            raise IndexError(f"frame {i} out of range (dataset has {self.total_frames})")
        i = int(i) % self.total_frames
        row = table.slice(i, 1)
        ep, fr = row["episode_index"][0].as_py(), row["frame_index"][0].as_py()
        out: dict[str, Any] = {}
        for key, ft in self.features.items():
            if ft["dtype"] in ("image", "video"):
                out[key] = decode_frame(row[key][0]["bytes"].as_py(), None, self.root, key, ep, fr)
            elif list(ft["shape"]) == [1]:
                out[key] = row[key][0].as_py()
            else:
                out[key] = column_to_numpy(row[key], ft)[0]
        out["task"] = self.tasks[out["task_index"]]
        return out

    def get_episode(self, episode_index: int) -> dict[str, Any]:
        """All frames of an episode stacked: images ``(T, H, W, 3)`` uint8, arrays
        ``(T, *shape)``, index columns ``(T,)``, ``"task"`` list of T strings."""
        table = self._require_data()
        a, b = self.episode_range(episode_index)
        part = table.slice(a, b - a)
        out: dict[str, Any] = {}
        for key, ft in self.features.items():
            if ft["dtype"] in ("image", "video"):
                blobs = part[key].combine_chunks().field("bytes").to_pylist()
                out[key] = np.stack(
                    [decode_frame(x, None, self.root, key, episode_index, f)
                     for f, x in enumerate(blobs)]
                )  # fmt: skip
            else:
                out[key] = column_to_numpy(part[key], ft)
        out["task"] = [self.tasks[t] for t in out["task_index"]]
        return out


def load_stats(root: str | Path) -> Stats:
    """The stats of the dataset at ``root`` as ``{feature: {stat: np.ndarray}}``.

    Reads ``meta/stats.json``; if it is missing or counts other frames than ``meta/info.json``
    commits (a crash between writing the two), re-aggregates them from the episodes table.
    """
    return LeRobotV3Dataset(root, load_data=False).stats


# ----------------------------------------------------------------------------- torch


def _chw_unit(images: np.ndarray) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float32 in [0, 1]. numpy, not torch: per-sample
    torch ops spawn intra-op threads that thrash when the loader runs in the main process next
    to a training step."""
    x = np.ascontiguousarray(np.moveaxis(images, -1, -3), dtype=np.float32)
    return torch.from_numpy(np.divide(x, 255.0, out=x))


def _hw(image_size: int | Sequence[int] | None) -> tuple[int, int] | None:
    if image_size is None:
        return None
    if isinstance(image_size, int):
        return (image_size, image_size)
    h, w = image_size
    return (int(h), int(w))


class DemoDataset(torch.utils.data.Dataset):
    """Training samples (one per frame) with action chunks from a LeRobot v3.0 dataset.

    Sample ``i`` (frame ``f`` of episode ``e``; raw units, normalise with :attr:`stats`)::

        "observation.images.<cam>"  (3, H, W) float32 in [0, 1]   ((T, 3, H, W) if n_obs_steps > 1)
        "observation.state"         (STATE_DIM,)                  ((T, STATE_DIM))
        "observation.force"         (window, 6)                   ((T, window, 6)); if recorded
        "observation.force_true"    (window, 6)   only with include_force_true=True
        "observation.point_cloud"   (N_points, 3) only with include_point_cloud=True
                                    ((T, N_points, 3) if n_obs_steps > 1, like the state)
        "observation.images.<cam>@start" (3, H, W) the episode's first image of ``<cam>``, for
                                    each of ``start_frame_cameras``
        "observation_is_pad"        (T,) bool     only if n_obs_steps > 1: True where the history
                                                  repeats frame 0 before the episode start
        "action"                    (chunk_size, ACTION_DIM): actions f .. f+chunk_size-1, the
                                                  last action repeated past the episode end
        "action_is_pad"             (chunk_size,) bool, True past the episode end
        "task" str; "episode_index", "frame_index", "index" int64 scalars

    Images are decoded up front into one uint8 array when that takes at most
    ``preload_max_bytes`` (``preload_images=None``), else decoded on access with a per-process LRU
    cache. Safe with ``DataLoader(num_workers > 0)``; no randomness inside (same sampler seed,
    same batches).
    """

    def __init__(
        self,
        root: str | Path,
        chunk_size: int = 50,
        n_obs_steps: int = 1,
        image_size: int | Sequence[int] | None = None,
        episodes: Sequence[int] | None = None,
        camera_names: Sequence[str] = spec.CAMERA_NAMES,
        include_point_cloud: bool = False,
        *,
        include_force_true: bool = False,
        start_frame_cameras: Sequence[str] = (),
        preload_images: bool | None = None,
        preload_max_bytes: int = 1 << 30,
        cache_size: int = 2048,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.root = Path(root)
        self.meta = LeRobotV3Dataset(self.root)
        self.chunk_size = int(chunk_size)
        self.n_obs_steps = int(n_obs_steps)
        self.stats = self.meta.stats
        self.tasks = self.meta.tasks
        self.episode_indices = self._check_episodes(episodes)
        self.image_keys = [f"observation.images.{c}" for c in camera_names]
        unknown = sorted(set(start_frame_cameras) - set(camera_names))
        if unknown:
            raise ValueError(f"start_frame_cameras {unknown} are not among {list(camera_names)}")
        self.start_keys = [f"observation.images.{c}" for c in start_frame_cameras]
        self.array_keys = self._check_features(include_point_cloud, include_force_true)
        sel = self._select_frames(self.episode_indices)
        self._arrays = {
            k: np.ascontiguousarray(self._column(k)[sel], dtype=np.float32) for k in self.array_keys
        }
        self._actions = np.ascontiguousarray(
            self._column(spec.ACTION_FEATURE)[sel], dtype=np.float32
        )
        self._task_index = self._column("task_index")[sel].astype(np.int64)
        self._frame_index = self._column("frame_index")[sel].astype(np.int64)
        self._episode_index = self._column("episode_index")[sel].astype(np.int64)
        self.image_hw = _hw(image_size)
        self._png: dict[str, list[bytes]] = {}
        for k in self.image_keys:
            blobs = self.meta.column(k)
            self._png[k] = [blobs[g] for g in sel]
        self.meta.table = None  # the arrays above are all we need
        self._images: dict[str, np.ndarray] | None = None
        if preload_images is None:
            preload_images = self._decoded_bytes(len(sel)) <= preload_max_bytes
        if preload_images and self.image_keys:
            self._images = {k: self._decode_all(k, self._png[k]) for k in self.image_keys}
            self._png = {}
        self._cache: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._cache_size = int(cache_size)

    def _check_episodes(self, episodes: Sequence[int] | None) -> list[int]:
        """The selected episode indices (default: all); ``ValueError`` for one not stored."""
        total = self.meta.total_episodes
        selected = list(range(total)) if episodes is None else [int(e) for e in episodes]
        if not selected:
            raise ValueError("episodes is empty: select at least one episode (default: all)")
        bad = [e for e in selected if not 0 <= e < total]
        if bad:
            shown = ", ".join(map(str, bad[:5])) + (
                f", ... ({len(bad)} in all)" if len(bad) > 5 else ""
            )
            raise ValueError(f"episodes [{shown}] not in the dataset (0..{total - 1})")
        return selected

    def _check_features(self, include_point_cloud: bool, include_force_true: bool) -> list[str]:
        """The array features of a sample; :class:`DatasetError` for a missing required one."""
        feats = self.meta.features
        need = [spec.STATE_FEATURE, spec.ACTION_FEATURE, *self.image_keys]
        if include_point_cloud:
            need.append(spec.POINT_CLOUD_FEATURE)
        if include_force_true:
            need.append(spec.FORCE_TRUE_FEATURE)
        missing = [k for k in need if k not in feats]
        if missing:
            raise DatasetError(f"{self.root} has no features {missing}; it has {list(feats)}")
        keys = [spec.STATE_FEATURE]
        if spec.FORCE_FEATURE in feats:
            keys.append(spec.FORCE_FEATURE)
        if include_force_true:
            keys.append(spec.FORCE_TRUE_FEATURE)
        if include_point_cloud:
            keys.append(spec.POINT_CLOUD_FEATURE)
        return keys

    def _select_frames(self, episodes: list[int]) -> np.ndarray:
        """The selected frames' global indices; sets the compact local index (episode of each
        sample, its episode's first sample and length)."""
        ranges = [self.meta.episode_range(e) for e in episodes]
        sel = np.concatenate([np.arange(a, b) for a, b in ranges]) if ranges else np.zeros(0, int)
        lengths = np.array([b - a for a, b in ranges], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        self._global = sel.astype(np.int64)
        self._ep_of = np.repeat(np.arange(len(episodes)), lengths)
        self._ep_start = np.repeat(starts, lengths)
        self._ep_len = np.repeat(lengths, lengths)
        return sel

    def _decoded_bytes(self, frames: int) -> int:
        """Bytes of all images of ``frames`` frames decoded (uint8, at the output size)."""
        if self.image_hw is not None:
            h, w = self.image_hw
        elif self.image_keys:
            h, w = (int(x) for x in self.meta.features[self.image_keys[0]]["shape"][:2])
        else:
            h, w = 0, 0
        return frames * len(self.image_keys) * h * w * 3

    def _column(self, key: str) -> np.ndarray:
        col = self.meta.column(key)
        assert isinstance(col, np.ndarray)
        return col

    def _decode(self, key: str, blob: bytes, i: int) -> np.ndarray:
        ep, fr = int(self._episode_index[i]), int(self._frame_index[i])
        return decode_frame(blob, self.image_hw, self.root, key, ep, fr)

    def _decode_all(self, key: str, blobs: list[bytes]) -> np.ndarray:
        workers = min(4, os.cpu_count() or 1)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            imgs = list(
                pool.map(lambda a: self._decode(key, a[1], a[0]), enumerate(blobs), chunksize=64)
            )
        if not imgs:
            return np.zeros((0, 0, 0, 3), np.uint8)
        return np.stack(imgs)

    def _image(self, key: str, i: int) -> np.ndarray:
        if self._images is not None:
            return self._images[key][i]
        ck = (key, i)
        img = self._cache.get(ck)
        if img is None:
            img = self._decode(key, self._png[key][i], i)
            self._cache[ck] = img
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(ck)
        return img

    def __len__(self) -> int:
        return len(self._global)

    def frame_actions(self) -> tuple[np.ndarray, np.ndarray]:
        """``(actions (N, ACTION_DIM), episodes (N,))``: each sample's own action (the first of
        its chunk) and its episode index, samples of one episode consecutive and in order."""
        return self._actions, self._episode_index

    def fingerprint(self) -> dict[str, Any]:
        """What identifies this training data: root, episodes, frames and a digest of the
        features and the selected episodes' rows (lengths, seeds, per-episode stats)."""
        rows = self.meta.episodes.iloc[self.episode_indices].to_dict("records")
        stats = [self.meta.episode_stats[e] for e in self.episode_indices]
        blob = json.dumps(
            {"features": self.meta.features, "tasks": self.tasks, "episodes": rows, "stats": stats},
            sort_keys=True,
            default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x),
        )
        return {
            "root": str(self.root.resolve()),
            "episodes": len(self.episode_indices),
            "frames": len(self),
            "digest": hashlib.sha256(blob.encode()).hexdigest()[:16],
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range (dataset has {n})")
        i = int(i) % n
        s, length = int(self._ep_start[i]), int(self._ep_len[i])
        f = i - s
        t = self.n_obs_steps
        hist = s + np.maximum(np.arange(f - t + 1, f + 1), 0)
        out: dict[str, Any] = {}
        for key in self.image_keys:
            x = _chw_unit(np.stack([self._image(key, int(j)) for j in hist]))  # (T, 3, H, W)
            out[key] = x if t > 1 else x[0]
        for key in self.start_keys:
            out[spec.start_view(key)] = _chw_unit(self._image(key, s))
        for key, arr in self._arrays.items():
            v = torch.from_numpy(arr[hist])
            out[key] = v if t > 1 else v[0]
        if t > 1:
            out["observation_is_pad"] = torch.from_numpy(np.arange(f - t + 1, f + 1) < 0)
        steps = np.arange(f, f + self.chunk_size)
        out["action"] = torch.from_numpy(self._actions[s + np.minimum(steps, length - 1)])
        out["action_is_pad"] = torch.from_numpy(steps >= length)
        out["task"] = self.tasks[int(self._task_index[i])]
        out["episode_index"] = torch.tensor(int(self._episode_index[i]))
        out["frame_index"] = torch.tensor(int(self._frame_index[i]))
        out["index"] = torch.tensor(int(self._global[i]))
        return out

    def __repr__(self) -> str:
        return (
            f"DemoDataset({str(self.root)!r}, samples={len(self)}, episodes={len(self.episode_indices)}, "
            f"chunk_size={self.chunk_size}, n_obs_steps={self.n_obs_steps})"
        )
