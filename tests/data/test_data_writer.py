"""LeRobotV3Writer: the exact v3.0 layout, atomic saves, resume and refusals."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _data_fakes import synthetic_frames
from PIL import Image

from fdvla_gym import spec
from fdvla_gym.data import DatasetError, LeRobotV3Dataset, LeRobotV3Writer, default_features
from fdvla_gym.data.stats import STAT_KEYS

FEATURES = default_features(16, 4)
LENGTHS = (6, 9, 4)


def write_dataset(root: Path, lengths=LENGTHS, **kw) -> list[list[dict]]:
    episodes = []
    with LeRobotV3Writer(root, 20, "ur5e", FEATURES, **kw) as w:
        for ep, n in enumerate(lengths):
            frames = synthetic_frames(n, seed=ep)
            if ep == 1:
                for f in frames[n // 2 :]:
                    f["task"] = "press the button"
            for f in frames:
                w.add_frame(f)
            assert w.save_episode(extra={"seed": 100 + ep}) == ep
            episodes.append(frames)
    return episodes


@pytest.fixture()
def dataset(tmp_path):
    root = tmp_path / "ds"
    return root, write_dataset(root)


def test_layout_files_and_info_fields(dataset):
    root, episodes = dataset
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
    ]
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["robot_type"] == "ur5e"
    assert info["total_episodes"] == 3
    assert info["total_frames"] == sum(LENGTHS)
    assert info["total_tasks"] == 2
    assert info["chunks_size"] == 1000
    assert info["data_files_size_in_mb"] == 100
    assert info["video_files_size_in_mb"] == 200
    assert info["fps"] == 20
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    feats = info["features"]
    assert list(feats) == [
        "observation.images.main",
        "observation.images.wrist",
        "observation.state",
        "observation.force",
        "observation.force_true",
        "action",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ]
    assert feats["observation.images.main"] == {
        "dtype": "image",
        "shape": [16, 16, 3],
        "names": ["height", "width", "channels"],
    }
    assert feats["observation.state"]["shape"] == [26]
    assert feats["observation.state"]["names"] == list(spec.STATE_NAMES)
    assert feats["observation.force"] == {"dtype": "float32", "shape": [4, 6], "names": None}
    assert feats["action"]["names"] == list(spec.ACTION_NAMES)
    assert feats["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        assert feats[k] == {"dtype": "int64", "shape": [1], "names": None}
    # Every file info.json implies (data_path for every episode's chunk/file) exists.
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for e in eps:
        p = info["data_path"].format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"]
        )
        assert (root / p).is_file()


def test_data_parquet_schema(dataset):
    root, _ = dataset
    schema = pq.read_schema(root / "data/chunk-000/file-000.parquet")
    img = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert schema.field("observation.images.main").type == img
    assert schema.field("observation.images.wrist").type == img
    assert schema.field("observation.state").type == pa.list_(pa.float32(), 26)
    assert schema.field("action").type == pa.list_(pa.float32(), 7)
    assert schema.field("observation.force").type == pa.list_(pa.list_(pa.float32(), 6), 4)
    assert schema.field("timestamp").type == pa.float32()
    for k in ("frame_index", "episode_index", "index", "task_index"):
        assert schema.field(k).type == pa.int64()
    pf = pq.ParquetFile(root / "data/chunk-000/file-000.parquet")
    assert pf.metadata.num_row_groups == 3  # one per episode
    t = pf.read()
    assert t["index"].to_pylist() == list(range(sum(LENGTHS)))
    assert t["episode_index"].to_pylist() == [e for e, n in enumerate(LENGTHS) for _ in range(n)]
    assert t["frame_index"].to_pylist() == [i for n in LENGTHS for i in range(n)]
    ts = t["timestamp"].to_numpy()
    assert ts.dtype == np.float32
    np.testing.assert_array_equal(ts, (t["frame_index"].to_numpy() / 20).astype(np.float32))
    cell = t["observation.images.main"][0].as_py()
    assert cell["bytes"][:8] == b"\x89PNG\r\n\x1a\n"
    assert cell["path"] == "frame-000000.png"


def test_episodes_and_tasks_tables(dataset):
    root, _ = dataset
    t = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    names = t.column_names
    assert names[:7] == [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    assert names[-3:] == ["meta/episodes/chunk_index", "meta/episodes/file_index", "seed"]
    stats_cols = [n for n in names if n.startswith("stats/")]
    feats = json.loads((root / "meta/info.json").read_text())["features"]
    assert stats_cols == [f"stats/{f}/{s}" for f in feats for s in STAT_KEYS]
    assert t.schema.field("tasks").type == pa.list_(pa.string())
    for n in names[:7] + names[-3:]:
        if n != "tasks":
            assert t.schema.field(n).type == pa.int64(), n
    rows = t.to_pylist()
    assert [r["length"] for r in rows] == list(LENGTHS)
    assert [r["dataset_from_index"] for r in rows] == [0, 6, 15]
    assert [r["dataset_to_index"] for r in rows] == [6, 15, 19]
    assert rows[1]["tasks"] == ["insert the plug into the socket", "press the button"]
    assert rows[0]["tasks"] == ["insert the plug into the socket"]
    assert [r["seed"] for r in rows] == [100, 101, 102]
    assert np.asarray(rows[0]["stats/observation.images.main/mean"]).shape == (3, 1, 1)
    assert np.asarray(rows[0]["stats/observation.force/mean"]).shape == (6,)
    assert rows[0]["stats/action/count"] == [6]

    # tasks.parquet: a pandas frame with task_index indexed by the task, with index metadata.
    meta = pq.read_schema(root / "meta/tasks.parquet").pandas_metadata
    assert meta["index_columns"] == ["__index_level_0__"]
    df = pd.read_parquet(root / "meta/tasks.parquet")
    assert list(df.columns) == ["task_index"]
    assert df.loc["insert the plug into the socket", "task_index"] == 0
    assert df.loc["press the button", "task_index"] == 1
    assert df["task_index"].dtype == np.int64


def test_round_trip_frames(dataset):
    root, episodes = dataset
    ds = LeRobotV3Dataset(root)
    assert len(ds) == sum(LENGTHS)
    flat = [f for ep in episodes for f in ep]
    for i, f in enumerate(flat):
        got = ds[i]
        for k in FEATURES:
            np.testing.assert_array_equal(got[k], f[k], err_msg=k)
            assert got[k].dtype == f[k].dtype
        assert got["task"] == f["task"]
        assert got["index"] == i
    ep1 = ds.get_episode(1)
    np.testing.assert_array_equal(ep1["action"], np.stack([f["action"] for f in episodes[1]]))
    np.testing.assert_array_equal(ep1["task_index"], [0] * 4 + [1] * 5)
    # PNG bytes decode with plain PIL to the exact pixels.
    t = pq.read_table(root / "data/chunk-000/file-000.parquet")
    png = t["observation.images.wrist"][7].as_py()["bytes"]
    np.testing.assert_array_equal(
        np.asarray(Image.open(io.BytesIO(png))), flat[7]["observation.images.wrist"]
    )


def test_file_rollover(tmp_path):
    root = tmp_path / "ds"
    episodes = write_dataset(root, lengths=(5, 5, 5, 5), data_files_size_in_mb=0.004)
    info = json.loads((root / "meta/info.json").read_text())
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    files = [e["data/file_index"] for e in eps]
    assert files[0] == 0 and files[-1] > 0 and files == sorted(files)
    for e in eps:
        path = root / info["data_path"].format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"]
        )
        t = pq.read_table(path)
        assert e["episode_index"] in t["episode_index"].to_pylist()
    ds = LeRobotV3Dataset(root)
    flat = [f for ep in episodes for f in ep]
    for i in (0, 7, 19):
        np.testing.assert_array_equal(ds[i]["observation.state"], flat[i]["observation.state"])


def test_add_frame_validation(tmp_path):
    w = LeRobotV3Writer(tmp_path / "ds", 20, "ur5e", FEATURES)
    good = synthetic_frames(1, 0)[0]
    with pytest.raises(ValueError, match="missing"):
        w.add_frame({k: v for k, v in good.items() if k != "observation.force"})
    with pytest.raises(ValueError, match="undeclared"):
        w.add_frame({**good, "observation.depth": np.zeros(3)})
    with pytest.raises(ValueError, match="observation.state.*shape"):
        w.add_frame({**good, "observation.state": np.zeros(25, np.float32)})
    with pytest.raises(ValueError, match="uint8"):
        w.add_frame({**good, "observation.images.main": np.zeros((16, 16, 3), np.float32)})
    with pytest.raises(ValueError, match="non-finite"):
        w.add_frame({**good, "action": np.full(7, np.nan, np.float32)})
    with pytest.raises(ValueError, match="task"):
        w.add_frame({**good, "task": ""})
    with pytest.raises(ValueError, match="no frames"):
        w.save_episode()
    w.add_frame(good)
    w.discard_episode()
    with pytest.raises(ValueError, match="no frames"):
        w.save_episode()
    w.close()
    with pytest.raises(ValueError, match="reserved"):
        LeRobotV3Writer(tmp_path / "x", 20, "ur5e", {"index": {"dtype": "int64", "shape": [1]}})


def test_generic_optional_features(tmp_path):
    feats = {
        **FEATURES,
        "observation.point_cloud": {"dtype": "float32", "shape": [8, 3]},
        "observation.depth.main": {"dtype": "float32", "shape": [16, 16, 1]},
    }
    r = np.random.default_rng(0)
    frames = synthetic_frames(5, 0)
    for f in frames:
        f["observation.point_cloud"] = r.standard_normal((8, 3)).astype(np.float32)
        f["observation.depth.main"] = r.uniform(0, 2, (16, 16, 1)).astype(np.float32)
    with LeRobotV3Writer(tmp_path / "ds", 20, "ur5e", feats) as w:
        for f in frames:
            w.add_frame(f)
        w.save_episode()
    schema = pq.read_schema(tmp_path / "ds/data/chunk-000/file-000.parquet")
    assert schema.field("observation.depth.main").type == pa.list_(
        pa.list_(pa.list_(pa.float32(), 1), 16), 16
    )
    ds = LeRobotV3Dataset(tmp_path / "ds")
    np.testing.assert_array_equal(
        ds[3]["observation.point_cloud"], frames[3]["observation.point_cloud"]
    )
    np.testing.assert_array_equal(
        ds[4]["observation.depth.main"], frames[4]["observation.depth.main"]
    )
    assert ds.stats["observation.point_cloud"]["mean"].shape == (3,)
    assert ds.stats["observation.depth.main"]["mean"].shape == (1,)


def test_refuses_non_dataset_and_existing(tmp_path, dataset):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        LeRobotV3Writer(other, 20, "ur5e", FEATURES)
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        LeRobotV3Writer.open_or_create(other, 20, "ur5e", FEATURES)
    assert (other / "notes.txt").read_text() == "hello"
    root, _ = dataset
    with pytest.raises(FileExistsError, match="open_or_create"):
        LeRobotV3Writer(root, 20, "ur5e", FEATURES)


def test_resume_refuses_incompatible(dataset):
    root, _ = dataset
    with pytest.raises(DatasetError, match="fps 20 != 10"):
        LeRobotV3Writer.open_or_create(root, 10, "ur5e", FEATURES)
    with pytest.raises(DatasetError, match="observation.force"):
        LeRobotV3Writer.open_or_create(root, 20, "ur5e", default_features(16, 8))
    with pytest.raises(DatasetError, match="observation.images.main"):
        LeRobotV3Writer.open_or_create(root, 20, "ur5e", default_features(32, 4))
    with pytest.raises(DatasetError, match="robot_type"):
        LeRobotV3Writer.open_or_create(root, 20, "panda", FEATURES)


def test_one_writer_at_a_time(tmp_path):
    w = LeRobotV3Writer(tmp_path / "ds", 20, "ur5e", FEATURES)
    with pytest.raises(RuntimeError, match="another"):
        LeRobotV3Writer.open_or_create(tmp_path / "ds", 20, "ur5e", FEATURES)
    w.close()
    LeRobotV3Writer.open_or_create(tmp_path / "ds", 20, "ur5e", FEATURES).close()


def test_resume_appends(dataset):
    root, episodes = dataset
    more = synthetic_frames(3, seed=50)
    with LeRobotV3Writer.open_or_create(root, 20, "ur5e", FEATURES) as w:
        assert w.num_episodes == 3 and w.num_frames == sum(LENGTHS)
        assert w.tasks == ["insert the plug into the socket", "press the button"]
        for f in more:
            w.add_frame(f)
        assert w.save_episode(extra={"seed": 7}) == 3
    ds = LeRobotV3Dataset(root)
    assert ds.total_episodes == 4 and len(ds) == sum(LENGTHS) + 3
    assert list(ds.episodes["seed"]) == [100, 101, 102, 7]
    np.testing.assert_array_equal(ds[len(ds) - 1]["action"], more[-1]["action"])
    np.testing.assert_array_equal(ds[0]["action"], episodes[0][0]["action"])
    assert ds.stats["action"]["count"][0] == len(ds)


@pytest.mark.parametrize("fail_at", ["_write_episodes_table", "_write_stats", "_write_info"])
@pytest.mark.parametrize("rollover", [False, True])
def test_crash_during_save_loses_only_that_episode(tmp_path, monkeypatch, fail_at, rollover):
    """A crash between the atomic steps of save_episode: readers see the last committed state,
    reopening removes the leftovers and appending continues without duplicates."""
    root = tmp_path / "ds"
    kw = {"data_files_size_in_mb": 0.004} if rollover else {}
    episodes = write_dataset(root, lengths=(5, 5), **kw)
    committed = json.loads((root / "meta/info.json").read_text())

    class Crash(Exception):
        pass

    def boom(self, *a, **k):
        raise Crash

    w = LeRobotV3Writer.open_or_create(root, 20, "ur5e", FEATURES, **kw)
    for f in synthetic_frames(6, seed=9):
        w.add_frame(f)
    monkeypatch.setattr(LeRobotV3Writer, fail_at, boom)
    with pytest.raises(Crash):
        w.save_episode()
    with pytest.warns(UserWarning, match="6 unsaved frames"):
        w.close()
    monkeypatch.undo()
    # what a kill -9 inside an atomic write leaves behind
    (root / "data/chunk-000/file-000.parquet.x1.tmp-fdvla").write_bytes(b"partial")
    assert json.loads((root / "meta/info.json").read_text())["total_frames"] == 10
    if rollover:  # the crashed episode went to a new data file that nothing references
        assert (root / "data/chunk-000/file-002.parquet").exists()
    ds = LeRobotV3Dataset(root)
    assert ds.total_episodes == 2 and len(ds) == 10
    assert ds.stats["action"]["count"][0] == 10
    assert ds.info["total_frames"] == committed["total_frames"]
    np.testing.assert_array_equal(ds[9]["action"], episodes[1][4]["action"])

    extra = synthetic_frames(3, seed=11)
    with LeRobotV3Writer.open_or_create(root, 20, "ur5e", FEATURES, **kw) as w:
        assert (w.num_episodes, w.num_frames) == (2, 10)
        for f in extra:
            w.add_frame(f)
        w.save_episode()
    ds = LeRobotV3Dataset(root)
    assert ds.total_episodes == 3 and len(ds) == 13
    t = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))])
    assert sorted(t["index"].to_pylist()) == list(range(13))  # no orphan rows left on disk
    assert pq.read_metadata(root / "meta/episodes/chunk-000/file-000.parquet").num_rows == 3
    np.testing.assert_array_equal(ds[12]["action"], extra[-1]["action"])
    assert ds.stats["action"]["count"][0] == 13
    assert not list(root.rglob("*.tmp-fdvla"))


def test_reader_errors(tmp_path, dataset):
    with pytest.raises(DatasetError, match="does not exist"):
        LeRobotV3Dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="meta/info.json is missing"):
        LeRobotV3Dataset(tmp_path / "empty")
    root, _ = dataset
    (root / "data/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DatasetError, match="data file data/chunk-000/file-000.parquet is missing"):
        LeRobotV3Dataset(root)
    (root / "meta/episodes/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DatasetError, match="episodes table"):
        LeRobotV3Dataset(root)
    (root / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        LeRobotV3Dataset(root)
    assert issubclass(DatasetError, ValueError)


def test_loads_with_lerobot_hf_features(dataset):
    """HF datasets (what LeRobot loads the data with) reads our parquet with the features LeRobot
    derives from info.json: Image, fixed-length Sequence, Array2D, Value."""
    datasets = pytest.importorskip("datasets")
    root, episodes = dataset
    info = json.loads((root / "meta/info.json").read_text())
    hf = {}
    for key, ft in info["features"].items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "image":
            hf[key] = datasets.Image()
        elif shape == (1,):
            hf[key] = datasets.Value(ft["dtype"])
        elif len(shape) == 1:
            hf[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(ft["dtype"]))
        else:
            hf[key] = datasets.Array2D(shape=shape, dtype=ft["dtype"])
    files = sorted(str(p) for p in (root / "data").rglob("*.parquet"))
    ds = datasets.load_dataset(
        "parquet", data_files=files, split="train", features=datasets.Features(hf)
    )
    flat = [f for ep in episodes for f in ep]
    assert len(ds) == len(flat)
    row = ds[7]
    np.testing.assert_array_equal(
        np.asarray(row["observation.images.main"]), flat[7]["observation.images.main"]
    )
    np.testing.assert_array_equal(
        np.asarray(row["observation.force"], np.float32), flat[7]["observation.force"]
    )
    np.testing.assert_array_equal(
        np.asarray(row["observation.state"], np.float32), flat[7]["observation.state"]
    )
    assert row["index"] == 7
