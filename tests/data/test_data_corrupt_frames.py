"""Issue 14: a corrupt stored frame names dataset, feature, episode and frame; check_dataset
decodes every frame and lists every problem at once."""

import shutil

import numpy as np
import pytest
from _safety_helpers import corrupt_png_frames

from fdvla_gym.data import DemoDataset, LeRobotV3Dataset, collect
from fdvla_gym.data.check import check_dataset
from fdvla_gym.data.errors import CorruptFrameError
from fdvla_gym.data.reader import check_png


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("corrupt") / "press_button"
    collect("PressButton", 2, out, image_size=32, progress=False)
    return out


@pytest.fixture
def corrupt(dataset, tmp_path):
    bad = shutil.copytree(dataset, tmp_path / "bad")
    meta = LeRobotV3Dataset(bad, load_data=False)
    start = int(meta.episodes["dataset_from_index"][1])  # episode 1 starts here
    corrupt_png_frames(bad, "observation.images.main", [start + 2])
    corrupt_png_frames(bad, "observation.images.wrist", [1])
    return bad, start


def test_demo_dataset_names_the_corrupt_frame(corrupt):
    bad, _ = corrupt
    with pytest.raises(
        CorruptFrameError, match=r"corrupt image observation.images.main in episode 1, frame 2"
    ):
        DemoDataset(bad, chunk_size=4)
    lazy = DemoDataset(bad, chunk_size=4, preload_images=False)  # decoded on access
    with pytest.raises(CorruptFrameError, match=f"dataset {bad}: .*wrist in episode 0, frame 1"):
        lazy[1]
    assert lazy[0]["observation.images.main"].shape == (3, 32, 32)


def test_raw_reader_names_the_corrupt_frame(corrupt):
    bad, start = corrupt
    ds = LeRobotV3Dataset(bad)
    with pytest.raises(CorruptFrameError, match="observation.images.main in episode 1, frame 2"):
        ds[start + 2]
    with pytest.raises(CorruptFrameError, match="episode 1, frame 2"):
        ds.get_episode(1)


def test_check_dataset_reports_every_problem(corrupt, dataset):
    bad, _ = corrupt
    report = check_dataset(bad)
    assert len(report["problems"]) == 2
    where = {p.split(" is a corrupt image")[0] for p in report["problems"]}
    assert where == {"episode 0, frame 1: observation.images.wrist",
                     "episode 1, frame 2: observation.images.main"}  # fmt: skip
    healthy = check_dataset(dataset)
    assert healthy["problems"] == [] and healthy["images_checked"] == 2 * healthy["frames"] > 0
    assert "does not exist" in check_dataset(bad / "nope")["problems"][0]


def test_png_crc_catches_a_flip_pil_would_decode(dataset):
    blob = LeRobotV3Dataset(dataset).column("observation.images.main")[0]
    data = bytearray(blob)
    data[-20] ^= 0x01  # inside the last IDAT / before IEND: a one-bit flip
    with pytest.raises(ValueError, match="CRC|IEND"):
        check_png(bytes(data))
    check_png(blob)
    assert np.asarray(blob).size > 0
