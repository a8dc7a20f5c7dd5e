"""Smoke tests of the fdvla-gym command line with tiny sizes."""

import json
import subprocess
import sys

import pytest


def run_cli(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "fdvla_gym.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"fdvla-gym {' '.join(map(str, args))} failed:\n{proc.stdout}\n{proc.stderr}"
        )
    return proc


def test_listings():
    assert "fdvla_gym/PressButton-v1" in run_cli("envs").stdout
    out = run_cli("agents").stdout
    for name in ("fdvla", "smolvla", "dp3", "sac", "scripted"):
        assert name in out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "press_button"
    proc = run_cli(
        "collect",
        "--task",
        "PressButton",
        "--episodes",
        1,
        "--out",
        out,
        "--image-size",
        32,
        "--quiet",
    )
    json.loads(proc.stdout)  # the report is JSON
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["codebase_version"] == "v3.0"
    return out


def test_collect_train_eval_round_trip(dataset, tmp_path):
    run = tmp_path / "run"
    run_cli(
        "train",
        "--agent",
        "fdvla",
        "--data",
        dataset,
        "--preset",
        "smoke",
        "--steps",
        2,
        "--save-every",
        1,
        "--out",
        run,
        "--quiet",
    )
    checkpoints = sorted(p.parent for p in run.rglob("config.json"))
    # --save-every applies to imitation agents too (the smoke preset's own is every 5 steps)
    assert [p.parent.name for p in checkpoints] == ["000001", "000002"]
    proc = run_cli("eval", "--agent", checkpoints[-1], "--task", "PressButton", "--episodes", 1,
                   "--image-size", 32, "--force-sensor", "none", "--out", tmp_path / "eval",
                   "--set", "n_action_steps=1", "--set", "sample_noise_scale=0")  # fmt: skip
    assert "95% CI" in proc.stdout
    report = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert report["episodes"] == 1 and report["force_sensor"] == "none"
    assert report["agent_overrides"] == {"n_action_steps": 1, "sample_noise_scale": 0}


def test_bad_input_gives_clear_errors(tmp_path):
    proc = run_cli(
        "collect", "--task", "Juggle", "--episodes", 1, "--out", tmp_path / "x", check=False
    )
    assert proc.returncode == 2 and "unknown task 'Juggle'" in proc.stderr
    proc = run_cli("eval", "--agent", "nope", "--task", "PressButton", "--episodes", 1, check=False)
    assert (
        proc.returncode == 2
        and "neither a checkpoint directory nor a registered agent" in proc.stderr
    )
    not_a_dataset = tmp_path / "notes"
    not_a_dataset.mkdir()
    (not_a_dataset / "readme.txt").write_text("hello")
    proc = run_cli(
        "train", "--agent", "smolvla", "--data", not_a_dataset, "--preset", "smoke", check=False
    )
    assert proc.returncode == 2 and "info.json" in proc.stderr
    proc = run_cli("train", "--agent", "sac", check=False)
    assert proc.returncode != 0 and "--task" in proc.stderr
