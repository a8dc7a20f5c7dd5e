"""benchmarks/benchmark_costs.py: a run's own cell times against the banner's cost model."""

import json

import pytest

from fdvla_gym.benchmark.protocol import PRESETS
from fdvla_gym.benchmark.runner import AGENT_GROUPS, expected_minutes
from fdvla_gym.spec import TASK_NAMES
from tests._scripts import load_script

costs = load_script("benchmarks/benchmark_costs.py")


def _run(tmp_path):
    cells = tmp_path / "run" / "cells"
    cells.mkdir(parents=True)
    for task, minutes in (("InsertPlug", 10.0), ("PressButton", 12.0), ("CleanWhiteboard", 20.0)):
        (cells / f"train__smolvla__{task}__s0.json").write_text(json.dumps(
            {"agent": "smolvla", "task": task, "seed": 0, "train_wall_time_s": 60 * minutes}))  # fmt: skip
        (cells / f"eval__smolvla__{task}__default__s0.json").write_text(json.dumps(
            {"agent": "smolvla", "task": task, "mode": "default", "seed": 0, "trained": True,
             "episodes": 100, "workers": 2, "wall_time_s": 150.0}))  # fmt: skip
    (cells / "eval__scripted__InsertPlug__default__s0.json").write_text(json.dumps(
        {"agent": "scripted", "task": "InsertPlug", "mode": "default", "trained": False,
         "episodes": 100, "workers": 1, "wall_time_s": 15.0}))  # fmt: skip
    return tmp_path / "run"


def test_medians_of_the_runs_own_cells_replace_the_models_numbers(tmp_path):
    train, evals = costs.read_cells(_run(tmp_path))
    per = costs.per_agent(train, evals, "cpu")
    assert set(per) == {"smolvla"}  # the reference rows keep the model's constants
    s = per["smolvla"]
    assert s["train_min_measured"] == pytest.approx(12.0) and s["trainings"] == 3
    assert s["episode_s_measured"] == pytest.approx(3.0)  # 150 s x 2 workers / 100 episodes
    proj = costs.projection(per, "cpu", jobs=2)
    every, cfg = list(AGENT_GROUPS["all"]), PRESETS["cpu"]
    assert proj["model_h"] * 60 == pytest.approx(expected_minutes(cfg, list(TASK_NAMES), every, 2))
    cheaper = expected_minutes(cfg, list(TASK_NAMES), every, 2, {"smolvla": 12.0}, {"smolvla": 3.0})
    assert (
        proj["with_measured_h"] * 60 == pytest.approx(cheaper) and cheaper != proj["model_h"] * 60
    )


def test_a_directory_without_cells_is_a_one_line_error(tmp_path, capsys):
    assert costs.main(["--run", str(tmp_path), "--out", str(tmp_path / "c.json")]) == 2
    assert "has no cells/" in capsys.readouterr().err and not (tmp_path / "c.json").exists()
