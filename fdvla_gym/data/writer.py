"""Crash-safe recorder of demonstrations in the LeRobot dataset v3.0 on-disk layout (image mode).

Layout written (see ``LEROBOT_V3_LAYOUT.md``)::

    meta/info.json                               commit point (written last, atomically)
    meta/stats.json                              aggregated stats (see fdvla_gym.data.stats)
    meta/tasks.parquet                           task string (index) -> task_index
    meta/episodes/chunk-000/file-000.parquet     one row per episode, incl. stats/<ft>/<stat>
    data/chunk-XXX/file-XXX.parquet              one row per frame, a row group per episode

Crash safety. Every file is replaced atomically (temp file, fsync, ``os.replace``), in this order
on :meth:`LeRobotV3Writer.save_episode`: the data file (rewritten with the episode appended; a new
``file-XXX`` once it would pass ``data_files_size_in_mb``), the episodes table, the tasks table,
``stats.json`` and finally ``info.json``. ``info.json`` is the commit point: its ``total_episodes``
/ ``total_frames`` never claim rows that are not on disk. A crash (Ctrl-C, ``kill -9``, power
loss) between two replaces leaves rows / an episode row / a task past what ``info.json`` claims:
:class:`~fdvla_gym.data.reader.LeRobotV3Dataset` ignores them and :meth:`open_or_create` removes
them, so at most the episode in progress is lost. SIGINT is deferred while an episode is saved.
One writer per dataset: a second writer on the same root is refused (``flock`` on ``meta/``).
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import re
import signal
import threading
import warnings
from collections.abc import Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from fdvla_gym.data import _io
from fdvla_gym.data._io import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    EPISODES_PATH,
    INDEX_FEATURES,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    TMP_SUFFIX,
    atomic_write,
    atomic_write_bytes,
)
from fdvla_gym.data.errors import DatasetError, DatasetLockedError
from fdvla_gym.data.stats import (
    STAT_KEYS,
    Stats,
    aggregate_stats,
    compute_episode_stats,
    stat_shape,
    stats_to_json,
)

NUMERIC_DTYPES = ("float32", "float64", "int32", "int64")
RESERVED_KEYS = (*INDEX_FEATURES, "task")
_ARROW_VALUE = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int32": pa.int32(),
    "int64": pa.int64(),
}
IMAGE_ARROW_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


# ----------------------------------------------------------------------------- features


def normalize_features(features: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Validate user features ``{key: {"dtype", "shape", "names"?}}`` -> info.json entries.

    ``dtype`` is ``"image"`` (shape ``(H, W, 3)``, uint8 frames, stored as PNG) or one of
    ``float32 / float64 / int32 / int64`` with any shape; the index columns are added by the
    writer and may not be declared.
    """
    if not features:
        raise ValueError("features must declare at least one feature")
    out: dict[str, dict[str, Any]] = {}
    for key, ft in features.items():
        if key in RESERVED_KEYS:
            raise ValueError(f"feature {key!r} is reserved (the writer fills it in)")
        if "dtype" not in ft or "shape" not in ft:
            raise ValueError(f"feature {key!r} needs 'dtype' and 'shape', got {dict(ft)}")
        dtype = str(ft["dtype"])
        shape = [int(s) for s in ft["shape"]]
        if not shape or any(s <= 0 for s in shape):
            raise ValueError(f"feature {key!r}: shape must be non-empty and positive, got {shape}")
        names = ft.get("names")
        if dtype == "image":
            if len(shape) != 3 or shape[2] != 3:
                raise ValueError(f"image feature {key!r} must have shape (H, W, 3), got {shape}")
            names = ["height", "width", "channels"] if names is None else list(names)
        elif dtype not in NUMERIC_DTYPES:
            raise ValueError(
                f"feature {key!r}: dtype {dtype!r} not supported (image, {', '.join(NUMERIC_DTYPES)})"
            )
        elif names is not None:
            names = list(names)
        out[key] = {"dtype": dtype, "shape": shape, "names": names}
    return out


def arrow_type(ft: Mapping[str, Any]) -> pa.DataType:
    """Arrow column type of a feature (images: struct<bytes, path>; arrays: fixed_size_list)."""
    if ft["dtype"] == "image":
        return IMAGE_ARROW_TYPE
    t = _ARROW_VALUE[ft["dtype"]]
    shape = list(ft["shape"])
    if shape == [1]:
        return t
    for d in reversed(shape):
        t = pa.list_(t, d)
    return t


def _array_to_arrow(values: np.ndarray, ft: Mapping[str, Any]) -> pa.Array:
    """``(T, *shape)`` numpy -> arrow column (nested fixed_size_list, or scalar for shape [1])."""
    dtype = np.dtype(ft["dtype"])
    flat = pa.array(np.ascontiguousarray(values, dtype=dtype).reshape(-1))
    shape = list(ft["shape"])
    if shape == [1]:
        return flat
    for d in reversed(shape):
        flat = pa.FixedSizeListArray.from_arrays(flat, d)
    return flat


def _encode_png(img: np.ndarray, compress_level: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img, mode="RGB").save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


# ----------------------------------------------------------------------------- signals


@contextlib.contextmanager
def _defer_sigint() -> Iterator[None]:
    """Hold back Ctrl-C until the block is done (main thread with the default handler only)."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    received: list[Any] = []
    signal.signal(signal.SIGINT, lambda *a: received.append(a))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        if received:
            raise KeyboardInterrupt


# ----------------------------------------------------------------------------- writer


def _acquire_lock(root: Path) -> int:
    fd = os.open(root / "meta", os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        raise DatasetLockedError(
            f"{root} is being written by another process (another collect or "
            "LeRobotV3Writer holds its lock); wait for it to finish or use another --out"
        ) from e
    return fd


def check_not_locked(root: str | Path) -> None:
    """Raise :class:`DatasetLockedError` if a writer holds the dataset at ``root`` (no-op for a
    directory that is not a dataset yet)."""
    root = Path(root)
    if (root / "meta").is_dir():
        os.close(_acquire_lock(root))


class LeRobotV3Writer:
    """Records episodes frame by frame into a LeRobot v3.0 dataset at ``root``.

    Args:
        root: dataset directory; must not exist or be empty (use :meth:`open_or_create` to resume).
        fps: frames per second (the control rate); ``timestamp = frame_index / fps``.
        robot_type: e.g. ``"ur5e"``.
        features: ``{key: {"dtype", "shape", "names"?}}``, e.g.
            ``{"observation.images.main": {"dtype": "image", "shape": (128, 128, 3)},
            "observation.force": {"dtype": "float32", "shape": (24, 6)}, ...}``
            (see :func:`fdvla_gym.data.default_features`).
        data_files_size_in_mb: a data file is closed once it would grow past this (LeRobot: 100).
        png_compress_level: zlib level of the PNG frames (lossless at every level).

    Use: ``add_frame({feature: array, ..., "task": str})`` per frame, then ``save_episode()`` (or
    ``discard_episode()``); ``close()`` (or use as a context manager) when done.
    """

    def __init__(
        self,
        root: str | Path,
        fps: int,
        robot_type: str,
        features: Mapping[str, Mapping[str, Any]],
        *,
        data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
        png_compress_level: int = 1,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            if (self.root / INFO_PATH).is_file():
                raise FileExistsError(
                    f"{self.root} already holds a LeRobot dataset; use "
                    "LeRobotV3Writer.open_or_create(...) to append to it"
                )
            raise DatasetError(
                f"{self.root} is not empty and is not a LeRobot dataset (no {INFO_PATH}); "
                "refusing to write into it"
            )
        self._setup(fps, robot_type, features, data_files_size_in_mb, png_compress_level)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock()
        self._write_info()

    # -- construction helpers

    def _setup(
        self,
        fps: int,
        robot_type: str,
        features: Mapping[str, Mapping[str, Any]],
        data_files_size_in_mb: float,
        png_compress_level: int,
    ) -> None:
        if int(fps) != fps or fps <= 0:
            raise ValueError(f"fps must be a positive integer, got {fps!r}")
        self.fps = int(fps)
        self.robot_type = str(robot_type)
        self.user_features = normalize_features(features)
        self.features: dict[str, dict[str, Any]] = {
            **self.user_features,
            **{k: dict(v) for k, v in INDEX_FEATURES.items()},
        }
        self.data_files_size_in_mb = float(data_files_size_in_mb)
        self.png_compress_level = int(png_compress_level)
        self._schema = pa.schema([(k, arrow_type(ft)) for k, ft in self.features.items()])
        self.extra_info: dict[str, Any] = {}
        self._episodes: list[dict[str, Any]] = []  # committed episode rows (python values)
        self._episode_stats: list[Stats] = []
        self._tasks: dict[str, int] = {}
        self._total_frames = 0
        self._chunk = 0
        self._file = 0
        self._file_tables: list[pa.Table] | None = None  # rows of the current data file
        self._buffer: list[dict[str, Any]] = []
        self._lock_fd: int | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._closed = False

    def _lock(self) -> None:
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        self._lock_fd = _acquire_lock(self.root)

    @classmethod
    def open_or_create(
        cls,
        root: str | Path,
        fps: int,
        robot_type: str,
        features: Mapping[str, Mapping[str, Any]],
        *,
        data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
        png_compress_level: int = 1,
    ) -> LeRobotV3Writer:
        """A writer for ``root``: a new dataset, or the existing one positioned after its last
        saved episode (rows, tasks and files an interrupted save left behind are removed).

        Raises :class:`DatasetError` if ``root`` is a non-empty directory that is not a LeRobot
        dataset, is corrupt, or has other features / fps / robot type than requested.
        """
        root = Path(root)
        if not (root / INFO_PATH).is_file():
            return cls(
                root,
                fps,
                robot_type,
                features,
                data_files_size_in_mb=data_files_size_in_mb,
                png_compress_level=png_compress_level,
            )
        self = cls.__new__(cls)
        self.root = root
        self._setup(fps, robot_type, features, data_files_size_in_mb, png_compress_level)
        self._lock()
        try:
            self._resume()
        except BaseException:
            self.close()
            raise
        return self

    def _resume(self) -> None:
        """Reopen a committed dataset for appending: check it matches the requested recording,
        drop whatever an interrupted save left past the commit point (``info.json``), and rewrite
        the metadata from what is committed."""
        from fdvla_gym.data.reader import read_episode_rows, read_info, read_tasks

        info = read_info(self.root)
        self._check_compatible(info)
        self.extra_info = dict(info.get("fdvla_gym") or {})
        total_eps = int(info["total_episodes"])
        self._total_frames = int(info["total_frames"])
        # Leftover temp files of an interrupted atomic write.
        for tmp in self.root.rglob(f"*{TMP_SUFFIX}"):
            with contextlib.suppress(OSError):
                tmp.unlink()
        rows, ep_stats, n_rows_on_disk = read_episode_rows(self.root, self.features, total_eps)
        self._episodes, self._episode_stats = rows, ep_stats
        tasks = read_tasks(self.root, int(info.get("total_tasks", 0)))
        self._tasks = {t: i for i, t in enumerate(tasks)}
        self._drop_orphan_data_files()
        if rows:
            self._reopen_last_data_file()
        # Rewrite the metadata without anything past the commit point.
        if n_rows_on_disk != len(rows):
            self._write_episodes_table()
        self._write_tasks()
        self._write_stats()
        self._write_info()

    def _check_compatible(self, info: Mapping[str, Any]) -> None:
        """Raise :class:`DatasetError` naming every way ``info`` differs from this recording."""
        problems = []
        if info.get("fps") != self.fps:
            problems.append(f"fps {info.get('fps')} != {self.fps}")
        if info.get("robot_type") != self.robot_type:
            problems.append(f"robot_type {info.get('robot_type')!r} != {self.robot_type!r}")
        on_disk = info.get("features", {})
        for key, ft in self.features.items():
            have = on_disk.get(key)
            if have is None:
                problems.append(f"feature {key!r} missing")
            elif have.get("dtype") != ft["dtype"] or list(have.get("shape", [])) != ft["shape"]:
                problems.append(
                    f"feature {key!r} is {have.get('dtype')} {list(have.get('shape', []))}, "
                    f"requested {ft['dtype']} {ft['shape']}"
                )
        for key in on_disk:
            if key not in self.features:
                problems.append(f"dataset has feature {key!r} that was not requested")
        if problems:
            raise DatasetError(
                f"cannot append to {self.root}: incompatible with the requested recording: "
                + "; ".join(problems)
            )

    def _last_committed_file(self) -> tuple[int, int]:
        """(chunk, file) of the last committed episode's data file; (-1, -1) when none."""
        if not self._episodes:
            return (-1, -1)
        last = self._episodes[-1]
        return (last["data/chunk_index"], last["data/file_index"])

    def _drop_orphan_data_files(self) -> None:
        """Delete data files past the last committed one: orphans of an interrupted save."""
        last_pos = self._last_committed_file()
        pattern = re.compile(r"chunk-(\d{3})/file-(\d{3})\.parquet$")
        for path in sorted((self.root / "data").rglob("*.parquet")):
            m = pattern.search(path.relative_to(self.root).as_posix())
            if m and (int(m.group(1)), int(m.group(2))) > last_pos:
                path.unlink()

    def _reopen_last_data_file(self) -> None:
        """Load the last committed data file to append to, cut rows past ``total_frames``, and
        check it holds exactly the frames the episodes table says it does."""
        last_pos = self._last_committed_file()
        self._chunk, self._file = last_pos
        total_frames = self._total_frames
        path = self.root / DATA_PATH.format(chunk_index=self._chunk, file_index=self._file)
        table = pq.read_table(path)
        keep = pc.less(table["index"], pa.scalar(total_frames, pa.int64()))
        if not pc.all(keep).as_py():
            table = table.filter(keep)
            atomic_write(path, lambda tmp: pq.write_table(table, tmp))
        self._file_tables = [table]
        first = self._episodes[-1]["dataset_from_index"]
        for row in reversed(self._episodes):
            if (row["data/chunk_index"], row["data/file_index"]) != last_pos:
                break
            first = row["dataset_from_index"]
        idx = table["index"].to_numpy()
        if idx.size == 0 or idx[0] != first or idx[-1] != total_frames - 1:
            raise DatasetError(
                f"{path} does not hold the frames {first}..{total_frames - 1} that "
                f"{INFO_PATH} and the episodes table claim"
            )

    # -- state

    @property
    def num_episodes(self) -> int:
        """Episodes saved (committed) so far; also the index the next saved episode gets."""
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        """Frames saved (committed) so far."""
        return self._total_frames

    @property
    def buffered_frames(self) -> int:
        """Frames of the episode in progress."""
        return len(self._buffer)

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """Committed episode rows (without stats columns)."""
        return [{k: v for k, v in r.items() if not k.startswith("stats/")} for r in self._episodes]

    @property
    def tasks(self) -> list[str]:
        """Task strings by task_index."""
        return list(self._tasks)

    # -- recording

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """Buffer one frame: every declared feature (numpy arrays of the declared shape; images
        ``(H, W, 3)`` uint8) plus ``"task"`` (the instruction string)."""
        self._check_open()
        missing = [k for k in (*self.user_features, "task") if k not in frame]
        if missing:
            raise ValueError(f"frame is missing {missing}")
        unknown = [k for k in frame if k not in self.user_features and k != "task"]
        if unknown:
            raise ValueError(f"frame has undeclared keys {unknown} (declare them as features)")
        task = frame["task"]
        if not isinstance(task, str) or not task:
            raise ValueError(f"frame['task'] must be a non-empty string, got {task!r}")
        out: dict[str, Any] = {"task": task}
        for key, ft in self.user_features.items():
            value = np.asarray(frame[key])
            if tuple(value.shape) != tuple(ft["shape"]):
                raise ValueError(
                    f"feature {key!r}: expected shape {tuple(ft['shape'])}, got {value.shape}"
                )
            if ft["dtype"] == "image":
                if value.dtype != np.uint8:
                    raise ValueError(f"image feature {key!r} must be uint8, got {value.dtype}")
                out[key] = np.array(value, copy=True)
            else:
                if value.dtype.kind not in "biuf":
                    raise ValueError(f"feature {key!r}: numeric array expected, got {value.dtype}")
                arr = np.array(value, dtype=ft["dtype"], copy=True)
                if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                    raise ValueError(f"feature {key!r} has non-finite values")
                out[key] = arr
        self._buffer.append(out)

    def discard_episode(self) -> None:
        """Drop the frames of the episode in progress."""
        self._buffer = []

    def save_episode(self, extra: Mapping[str, Any] | None = None) -> int:
        """Write the buffered frames as the next episode; returns its episode_index.

        ``extra``: additional scalar columns for the episode's row in the episodes table (e.g.
        ``{"seed": 7}``). Atomic: after a crash the episode is either fully there or absent.
        """
        self._check_open()
        if not self._buffer:
            raise ValueError("no frames buffered: add_frame() before save_episode()")
        extra = dict(extra or {})
        for k in extra:
            if k in self._standard_episode_columns() or k.startswith("stats/"):
                raise ValueError(f"extra episode column {k!r} clashes with a standard column")
        with _defer_sigint():
            ep = self._save_episode(extra)
        return ep

    def _save_episode(self, extra: dict[str, Any]) -> int:
        frames = self._buffer
        n = len(frames)
        ep = len(self._episodes)
        start = self._total_frames
        new_tasks = dict(self._tasks)
        for f in frames:
            new_tasks.setdefault(f["task"], len(new_tasks))
        table, ep_stats = self._episode_table(frames, ep, start, new_tasks)
        tables = self._write_data_file(table)  # 1. data file
        # 2. episodes table, tasks, stats; 3. info.json (commit)
        row = self._episode_row(frames, ep, start, ep_stats, extra)
        old = (self._episodes, self._episode_stats, self._tasks, self._total_frames)
        self._episodes = [*self._episodes, row]
        self._episode_stats = [*self._episode_stats, ep_stats]
        self._tasks = new_tasks
        self._total_frames = start + n
        try:
            self._write_episodes_table()
            self._write_tasks()
            self._write_stats()
            self._write_info()
        except BaseException:
            self._episodes, self._episode_stats, self._tasks, self._total_frames = old
            raise
        self._file_tables = tables
        self._buffer = []
        return ep

    def _episode_table(
        self, frames: list[dict[str, Any]], ep: int, start: int, tasks: dict[str, int]
    ) -> tuple[pa.Table, dict[str, Any]]:
        """The episode's frames as an Arrow table (user features + index columns) and stats."""
        n = len(frames)
        columns: dict[str, np.ndarray] = {
            key: np.stack([f[key] for f in frames]) for key in self.user_features
        }
        frame_index = np.arange(n, dtype=np.int64)
        columns["timestamp"] = (frame_index / self.fps).astype(np.float32)
        columns["frame_index"] = frame_index
        columns["episode_index"] = np.full(n, ep, dtype=np.int64)
        columns["index"] = np.arange(start, start + n, dtype=np.int64)
        columns["task_index"] = np.array([tasks[f["task"]] for f in frames], dtype=np.int64)
        arrays = []
        for key, ft in self.features.items():
            if ft["dtype"] == "image":
                arrays.append(self._encode_images(columns[key]))
            else:
                arrays.append(_array_to_arrow(columns[key], ft))
        table = pa.Table.from_arrays(arrays, schema=self._schema)
        return table, compute_episode_stats(columns, self.features)

    def _write_data_file(self, table: pa.Table) -> list[pa.Table]:
        """Write the current data file with ``table`` appended (or a new file once the current
        one is full); returns the tables the file now holds."""
        if self._file_tables is not None:
            cur = self.root / DATA_PATH.format(chunk_index=self._chunk, file_index=self._file)
            size = cur.stat().st_size if cur.exists() else 0
            if (size + table.nbytes) / 2**20 >= self.data_files_size_in_mb:
                self._file += 1
                if self._file >= CHUNKS_SIZE:
                    self._chunk, self._file = self._chunk + 1, 0
                self._file_tables = None
        tables = [*(self._file_tables or []), table]
        path = self.root / DATA_PATH.format(chunk_index=self._chunk, file_index=self._file)

        def write_data(tmp: Path) -> None:
            with pq.ParquetWriter(tmp, self._schema, compression="snappy") as w:
                for t in tables:
                    w.write_table(t)

        atomic_write(path, write_data)
        return tables

    def _episode_row(
        self, frames: list[dict[str, Any]], ep: int, start: int, ep_stats: dict[str, Any],
        extra: dict[str, Any],
    ) -> dict[str, Any]:  # fmt: skip
        """The episode's row of the episodes table (with its stats and ``extra`` columns)."""
        n = len(frames)
        row: dict[str, Any] = {
            "episode_index": ep,
            "tasks": list(dict.fromkeys(f["task"] for f in frames)),
            "length": n,
            "data/chunk_index": self._chunk,
            "data/file_index": self._file,
            "dataset_from_index": start,
            "dataset_to_index": start + n,
        }
        for key in self.features:
            for stat in STAT_KEYS:
                row[f"stats/{key}/{stat}"] = ep_stats[key][stat].tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        row.update(extra)
        return row

    def _encode_images(self, frames: np.ndarray) -> pa.Array:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1))
        level = self.png_compress_level
        blobs = list(self._pool.map(lambda im: _encode_png(im, level), frames))
        paths = [f"frame-{i:06d}.png" for i in range(len(blobs))]
        return pa.StructArray.from_arrays(
            [pa.array(blobs, pa.binary()), pa.array(paths, pa.string())], names=["bytes", "path"]
        )

    # -- metadata files

    @staticmethod
    def _standard_episode_columns() -> tuple[str, ...]:
        return (
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
            "meta/episodes/chunk_index",
            "meta/episodes/file_index",
        )

    def episodes_schema(self) -> pa.Schema:
        """Arrow schema of the standard episodes-table columns (extras are appended)."""
        fields = [
            ("episode_index", pa.int64()),
            ("tasks", pa.list_(pa.string())),
            ("length", pa.int64()),
            ("data/chunk_index", pa.int64()),
            ("data/file_index", pa.int64()),
            ("dataset_from_index", pa.int64()),
            ("dataset_to_index", pa.int64()),
        ]
        for key, ft in self.features.items():
            nd = len(stat_shape(ft))
            for stat in STAT_KEYS:
                t = pa.list_(pa.int64()) if stat == "count" else _nested_list(pa.float64(), nd)
                fields.append((f"stats/{key}/{stat}", t))
        fields += [
            ("meta/episodes/chunk_index", pa.int64()),
            ("meta/episodes/file_index", pa.int64()),
        ]
        return pa.schema(fields)

    def _write_episodes_table(self) -> None:
        schema = self.episodes_schema()
        std = set(schema.names)
        cols = {name: [r[name] for r in self._episodes] for name in schema.names}
        table = pa.Table.from_pydict(cols, schema=schema)
        extra_keys = list(dict.fromkeys(k for r in self._episodes for k in r if k not in std))
        for k in extra_keys:
            table = table.append_column(k, pa.array([r.get(k) for r in self._episodes]))
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        atomic_write(path, lambda tmp: pq.write_table(table, tmp))

    def _write_tasks(self) -> None:
        df = pd.DataFrame(
            {"task_index": np.arange(len(self._tasks), dtype=np.int64)}, index=list(self._tasks)
        )
        atomic_write(self.root / TASKS_PATH, lambda tmp: df.to_parquet(tmp, engine="pyarrow"))

    def _write_stats(self) -> None:
        stats = aggregate_stats(self._episode_stats) if self._episode_stats else {}
        atomic_write_bytes(
            self.root / STATS_PATH, (json.dumps(stats_to_json(stats), indent=4) + "\n").encode()
        )

    def info(self) -> dict[str, Any]:
        """The ``meta/info.json`` dict for the committed state."""
        info: dict[str, Any] = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._total_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": _int_if_integral(self.data_files_size_in_mb),
            "video_files_size_in_mb": _io.VIDEO_FILES_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": self.features,
        }
        if self.extra_info:
            info["fdvla_gym"] = self.extra_info
        return info

    def _write_info(self) -> None:
        data = (json.dumps(self.info(), indent=4) + "\n").encode()
        atomic_write_bytes(self.root / INFO_PATH, data)

    def update_extra_info(self, **values: Any) -> None:
        """Store JSON-able values under ``"fdvla_gym"`` in ``meta/info.json`` (written now)."""
        self._check_open()
        self.extra_info.update(values)
        with _defer_sigint():
            self._write_info()

    # -- lifecycle

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("writer is closed")

    def close(self) -> None:
        """Release the dataset; a non-empty episode buffer is discarded (with a warning)."""
        if self._closed:
            return
        if self._buffer:
            warnings.warn(
                f"closing {self.root} with {len(self._buffer)} unsaved frames (discarded)",
                stacklevel=2,
            )
            self._buffer = []
        if self._pool is not None:
            self._pool.shutdown()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        self._closed = True

    def __enter__(self) -> LeRobotV3Writer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            if not getattr(self, "_closed", True) and getattr(self, "_lock_fd", None) is not None:
                os.close(self._lock_fd)

    def __repr__(self) -> str:
        return (
            f"LeRobotV3Writer({str(self.root)!r}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, buffered={self.buffered_frames})"
        )


def _int_if_integral(x: float) -> int | float:
    return int(x) if float(x).is_integer() else float(x)


def _nested_list(t: pa.DataType, depth: int) -> pa.DataType:
    for _ in range(depth):
        t = pa.list_(t)
    return t
