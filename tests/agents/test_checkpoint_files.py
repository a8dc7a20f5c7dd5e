"""Issue 14: a checkpoint records the files it requires; a missing or altered one is a clean
CheckpointError, never a silent fallback (e.g. un-normalised actions without stats.json)."""

import json
import shutil

import pytest
import torch

from fdvla_gym import agents
from fdvla_gym.agents.base import CheckpointError


@pytest.fixture(scope="module", params=["fdvla", "dp3"])
def saved(request, tmp_path_factory):
    torch.manual_seed(0)
    agent = agents.make(request.param, preset="tiny")
    path = tmp_path_factory.mktemp(request.param) / "ck"
    agent.save(path)
    return path


def test_config_records_required_files(saved):
    files = json.loads((saved / "config.json").read_text())["files"]
    assert set(files) == {"model.safetensors", "stats.json"}
    assert files["model.safetensors"]["bytes"] == (saved / "model.safetensors").stat().st_size
    assert len(files["stats.json"]["sha256"]) == 64
    agents.load(saved)  # intact: loads


@pytest.mark.parametrize("name", ["stats.json", "model.safetensors"])
def test_missing_required_file_is_refused(saved, tmp_path, name):
    ck = shutil.copytree(saved, tmp_path / "ck")
    (ck / name).unlink()
    with pytest.raises(CheckpointError, match=f"required file {name} is missing"):
        agents.load(ck)


def test_altered_stats_are_refused(saved, tmp_path):
    ck = shutil.copytree(saved, tmp_path / "ck")
    stats = json.loads((ck / "stats.json").read_text())
    (ck / "stats.json").write_text(json.dumps(stats, indent=4))  # same content, other bytes
    with pytest.raises(CheckpointError, match="stats.json' is corrupt.*sha256"):
        agents.load(ck)


def test_legacy_checkpoint_without_manifest_still_needs_stats(saved, tmp_path):
    ck = shutil.copytree(saved, tmp_path / "ck")
    payload = json.loads((ck / "config.json").read_text())
    payload.pop("files")
    (ck / "config.json").write_text(json.dumps(payload))
    agents.load(ck)  # checkpoints from before the manifest load as before
    (ck / "stats.json").unlink()
    with pytest.raises(CheckpointError, match="stats.json is missing"):
        agents.load(ck)
