"""The smoke benchmark end to end: demos, training, evaluation, tables, JSON, chart, resume."""

import json

import pytest
from PIL import Image

from fdvla_gym.benchmark import ABLATION, MAIN_AGENTS, PRESETS, run_benchmark
from fdvla_gym.spec import TASK_NAMES


def test_smoke_benchmark_writes_all_tables_json_and_chart(smoke_benchmark):
    out, summary = smoke_benchmark
    assert len(summary["activity"]["trained"]) == len(TASK_NAMES) * len(summary["agents"])
    md = (out / "benchmark.md").read_text()
    for heading in (
        "## Main results",
        "## Ablation of the Force Distillation Module",
        "## Generalisation",
    ):
        assert heading in md
    for agent in MAIN_AGENTS:
        assert f"| {agent} |" in md
    for label, _ in ABLATION:
        assert f"| {label} |" in md
    assert "fdvla (novel_background)" in md and "fdvla (visual_perturbation)" in md
    data = json.loads((out / "benchmark.json").read_text())
    episodes = PRESETS["smoke"].episodes
    cells = {(c["agent"], c["task"], c["mode"]) for c in data["cells"]}
    for agent in MAIN_AGENTS:
        for task in TASK_NAMES:
            assert (agent, task, "default") in cells
    for c in data["cells"]:
        assert (
            c["episodes"] == episodes
            and 0.0 <= c["wilson_95"][0] <= c["success_rate"] <= c["wilson_95"][1]
        )
    # FD-VLA was evaluated sensor-free, the raw-force baseline with the sensor
    fd = next(c for c in data["cells"] if c["agent"] == "fdvla" and c["mode"] == "default")
    raw = next(c for c in data["cells"] if c["agent"] == "smolvla_force")
    assert fd["force_sensor"] == "none" and raw["force_sensor"] == "ur5e"
    assert "force_tracking" in fd and -1.0 <= fd["force_tracking"]["cosine_mean"] <= 1.0
    image = Image.open(out / "benchmark.png")
    assert image.size[0] > 300 and image.size[1] > 200
    # train cells hold plain JSON (no object reprs) and the training time
    for path in (out / "cells").glob("train__*.json"):
        cell = json.loads(path.read_text())
        assert "object at 0x" not in path.read_text()
        assert cell["train_wall_time_s"] >= cell["summary"]["elapsed_s"] > 0


def test_rerun_skips_finished_cells(smoke_benchmark, monkeypatch):
    out, _ = smoke_benchmark
    import fdvla_gym.train

    def no_training(*args, **kwargs):
        raise AssertionError("a finished training cell was run again")

    monkeypatch.setattr(fdvla_gym.train, "train_agent", no_training)
    again = run_benchmark("smoke", out, progress=False)
    assert again["activity"]["trained"] == [] and again["activity"]["evaluated"] == []
    assert again["activity"]["collected"] == []


def test_report_only_runs_nothing(smoke_benchmark, tmp_path):
    out, _ = smoke_benchmark
    import shutil

    copy = tmp_path / "results"
    shutil.copytree(out / "cells", copy / "cells")
    summary = run_benchmark("smoke", copy, progress=False, report_only=True)
    assert not (copy / "data").exists() and not (copy / "checkpoints").exists()
    assert len(summary["cells"]) == len(list((out / "cells").glob("eval__*.json")))
    assert "## Main results" in (copy / "benchmark.md").read_text()


def test_unknown_preset_and_agents():
    with pytest.raises(ValueError, match="unknown benchmark preset"):
        run_benchmark("huge")
    with pytest.raises(ValueError, match="not part of the comparison"):
        run_benchmark("smoke", agents=["gpt5"])
