"""benchmarks/lerobot_smolvla.py: LeRobot's SmolVLAPolicy trains on a collected dataset, resumes
bitwise from a checkpoint and is evaluated in our env. Runs only where LeRobot is installed
(the peer venv of tools/install_peer.sh); skipped elsewhere."""

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("lerobot")

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "lerobot_smolvla.py"


def _script():
    spec = importlib.util.spec_from_file_location("lerobot_smolvla", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from fdvla_gym.data.collect import collect

    data = tmp_path_factory.mktemp("peer") / "data"
    collect("PressButton", 1, data, seed_start=7000, image_size=64, progress=False)
    return data


def test_train_resume_and_evaluate(dataset, tmp_path):
    from safetensors.torch import load_file

    script, out = _script(), tmp_path / "run"
    args = ["--data", str(dataset), "--task", "PressButton", "--steps", "3", "--out", str(out),
            "--save-every", "2", "--log-every", "1"]  # fmt: skip
    assert script.main([*args, "--episodes", "0"]) is None
    checkpoints = out / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000002", "000003"]
    first = load_file(checkpoints / "000003" / "model.safetensors")
    shutil.rmtree(checkpoints / "000003")

    report = script.main([*args, "--resume", "--episodes", "1"])
    again = load_file(checkpoints / "000003" / "model.safetensors")
    assert all(bool((first[k] == again[k]).all()) for k in first)  # resumed bitwise
    assert report == json.loads((out / "eval.json").read_text())
    assert report["episodes"] == 1 and list(report["success_by_seed"]) == ["100000"]
    assert report["train_steps"] == 3 and report["force_sensor"] == "none"
    assert 200_000 < report["trainable_params"] < 260_000  # the tiny size (~0.23 M)
    assert report["protective_stops"] in (0, 1)


def test_existing_checkpoints_need_resume(dataset, tmp_path):
    script, out = _script(), tmp_path / "run"
    args = ["--data", str(dataset), "--steps", "1", "--out", str(out), "--episodes", "0"]
    script.main(args)
    with pytest.raises(SystemExit, match="pass --resume"):
        script.main(args)
    with pytest.raises(SystemExit, match="other settings"):
        script.main([*args[:3], "2", *args[4:], "--resume"])
