"""Datasets record the sensor profiles and the state layout they were collected with."""

import json

from fdvla_gym import spec
from fdvla_gym.data.collect import collect


def test_dataset_meta_records_force_and_torque_profiles(tmp_path):
    out = tmp_path / "ds"
    report = collect(
        "PressButton", 1, out, seed_start=5000, image_size=32, progress=False,
        force_sensor="none", joint_torque="none",
    )  # fmt: skip
    assert report["episodes_saved"] == 1
    info = json.loads((out / "meta" / "info.json").read_text())
    meta = info["fdvla_gym"]
    assert meta["force_sensor"] == "none" and meta["joint_torque"] == "none"
    assert meta["state_names"] == list(spec.state_names("none"))
    state = info["features"][spec.STATE_FEATURE]
    assert state["shape"] == [len(spec.state_names("none"))]
    assert state["names"] == list(spec.state_names("none"))
    assert spec.FORCE_FEATURE not in info["features"]
