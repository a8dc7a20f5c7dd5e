"""Issue 14, training side: a run is never overwritten implicitly, resume checks what it
continues, retention prunes checkpoints, state files are verified, same seed = same bytes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from _safety_helpers import tree_hash
from test_train import KW, SyntheticDemos, make_agent

from fdvla_gym import agents
from fdvla_gym.agents.base import CheckpointError
from fdvla_gym.train import (
    PRESETS,
    TrainingRunError,
    latest_checkpoint,
    prune_checkpoints,
    train,
    train_agent,
)


def steps_kept(run: Path) -> list[int]:
    return sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())


@pytest.fixture
def run(tmp_path):
    out = tmp_path / "run"
    train(make_agent(), SyntheticDemos(), steps=4, out_dir=out, seed=0, save_every=2, **KW)
    return out


def test_training_into_an_existing_run_is_refused_and_changes_nothing(run):
    before = tree_hash(run)
    with pytest.raises(TrainingRunError, match="--resume.*--out.*--overwrite"):
        train(make_agent(), SyntheticDemos(), steps=1, out_dir=run, seed=0, **KW)
    assert tree_hash(run) == before
    # an explicit overwrite replaces the run: no old checkpoint or log row is left
    train(make_agent(), SyntheticDemos(), steps=1, out_dir=run, seed=0, overwrite=True, **KW)
    assert steps_kept(run) == [1] and latest_checkpoint(run).name == "000001"
    assert (run / "train_log.csv").read_text().count("\n") == 2  # header + step 1


def test_a_file_as_out_and_resume_with_overwrite_are_refused(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    with pytest.raises(TrainingRunError, match="is a file"):
        train(make_agent(), SyntheticDemos(), steps=1, out_dir=f, **KW)
    with pytest.raises(TrainingRunError, match="exclude each other"):
        train(make_agent(), SyntheticDemos(), steps=1, out_dir=tmp_path / "r", resume=True,
              overwrite=True, **KW)  # fmt: skip
    assert f.read_text() == "keep me" and not (tmp_path / "r").exists()


def test_resume_names_the_agent_config_or_dataset_that_differs(run):
    before = tree_hash(run)
    other = agents.make("smolvla", preset="tiny", chunk_size=6)
    other.set_stats(SyntheticDemos().stats)
    with pytest.raises(TrainingRunError, match="agent 'fdvla', not 'smolvla'"):
        train(other, SyntheticDemos(), steps=6, out_dir=run, resume=True, **KW)
    wider = agents.make("fdvla", preset="tiny", chunk_size=7, freeze_vlm=True)
    with pytest.raises(TrainingRunError, match="config differs.*chunk_size=7 \\(run: 6\\)"):
        train(wider, SyntheticDemos(chunk=7), steps=6, out_dir=run, resume=True, **KW)
    with pytest.raises(TrainingRunError, match="dataset differs.*samples=10 \\(run: 12\\)"):
        train(make_agent(), SyntheticDemos(n=10), steps=6, out_dir=run, resume=True, **KW)
    assert tree_hash(run) == before
    # the matching resume still works
    res = train(make_agent(), SyntheticDemos(), steps=6, out_dir=run, resume=True, **KW)
    assert res["step"] == 6


def test_a_missing_or_altered_training_state_file_is_a_checkpoint_error(run):
    state = latest_checkpoint(run) / "training_state"
    recorded = json.loads((state / "train.json").read_text())["files"]
    assert {"optimizer.safetensors", "rng.safetensors", "scheduler.json"} <= set(recorded)
    original = (state / "rng.safetensors").read_bytes()
    data = bytearray(original)
    data[-1] ^= 0xFF
    (state / "rng.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="rng.safetensors is corrupt.*sha256"):
        train(make_agent(), SyntheticDemos(), steps=6, out_dir=run, resume=True, **KW)
    (state / "rng.safetensors").write_bytes(original)
    (state / "scheduler.json").unlink()
    with pytest.raises(CheckpointError, match="scheduler.json"):
        train(make_agent(), SyntheticDemos(), steps=6, out_dir=run, resume=True, **KW)


def test_retention_keeps_the_last_n_and_every_mth(tmp_path):
    out = tmp_path / "r"
    train(make_agent(), SyntheticDemos(), steps=12, out_dir=out, save_every=1, keep_last=2,
          keep_every=5, **KW)  # fmt: skip
    assert steps_kept(out) == [5, 10, 11, 12] and latest_checkpoint(out).name == "000012"
    # the checkpoint `last` points to is never removed
    root = out / "checkpoints"
    assert prune_checkpoints(root, 1, 0, protect=root / "000005") == [10, 11]
    assert steps_kept(out) == [5, 12]
    with pytest.raises(ValueError, match="keep_last"):
        train(make_agent(), SyntheticDemos(), steps=1, out_dir=tmp_path / "x", keep_last=0, **KW)


def test_smoke_preset_prunes_a_long_run(tmp_path, monkeypatch):
    import fdvla_gym.data

    class FakeDemoDataset(SyntheticDemos):
        def __init__(self, data_dir, chunk_size, n_obs_steps, **kwargs):
            super().__init__(n=8, chunk=chunk_size)

    monkeypatch.setattr(fdvla_gym.data, "DemoDataset", FakeDemoDataset)
    out = tmp_path / "run"
    train_agent("smolvla", tmp_path, preset="smoke", steps=30, out_dir=out, progress=False)
    p = PRESETS["smoke"]
    assert p.save_every == 5 and p.keep_last == 2
    assert steps_kept(out) == [25, 30]  # not six checkpoints, one every 5 steps


def test_train_agent_refuses_untrainable_agents_before_any_write(tmp_path):
    for name in ("random", "scripted", "sac"):
        with pytest.raises(ValueError, match=f"agent '{name}' cannot be trained on demonstrations"):
            train_agent(name, tmp_path / "data", preset="smoke", out_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- same seed, same bytes


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from fdvla_gym.data import collect

    out = tmp_path_factory.mktemp("safety") / "press_button"
    collect("PressButton", 1, out, image_size=32, progress=False)
    return out


def _train_in_subprocess(data: Path, out: Path, seed: int = 0) -> None:
    cmd = [sys.executable, "-m", "fdvla_gym.cli", "train", "--agent", "fdvla", "--data", str(data),
           "--preset", "smoke", "--steps", "6", "--out", str(out), "--seed", str(seed), "--quiet"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)


def _checkpoint_hashes(run: Path) -> dict[str, str]:
    hashes = tree_hash(run / "checkpoints")
    for name in list(hashes):
        if name.endswith("train.json"):  # holds the seconds trained; compare the rest of it
            info = json.loads((run / "checkpoints" / name).read_text())
            info.pop("elapsed_s")
            hashes[name] = json.dumps(info, sort_keys=True)
    return hashes


def test_same_command_gives_bitwise_identical_checkpoints_in_two_processes(demos, tmp_path):
    _train_in_subprocess(demos, tmp_path / "a")
    _train_in_subprocess(demos, tmp_path / "b")
    a, b = _checkpoint_hashes(tmp_path / "a"), _checkpoint_hashes(tmp_path / "b")
    assert "000006/agent/model.safetensors" in a and "000005/agent/model.safetensors" in a
    assert a == b
    _train_in_subprocess(demos, tmp_path / "c", seed=1)
    c = _checkpoint_hashes(tmp_path / "c")
    assert c["000006/agent/model.safetensors"] != a["000006/agent/model.safetensors"]


def test_resume_under_another_dataset_is_refused(demos, tmp_path):
    from fdvla_gym.data import collect

    run = tmp_path / "run"
    train_agent("fdvla", demos, preset="smoke", steps=2, out_dir=run, progress=False)
    bigger = tmp_path / "bigger"
    collect("PressButton", 1, bigger, image_size=32, seed_start=7, progress=False)
    before = tree_hash(run)
    with pytest.raises(TrainingRunError, match="dataset differs"):
        train_agent("fdvla", bigger, preset="smoke", steps=4, out_dir=run, resume=True,
                    progress=False)  # fmt: skip
    assert tree_hash(run) == before
