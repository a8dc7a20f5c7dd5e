"""The smoke benchmark end to end: demos, training, evaluation, tables, JSON, chart, resume."""

import json

import pytest
from PIL import Image

from fdvla_gym.benchmark import ABLATION, MAIN_AGENTS, PRESETS, run_benchmark
from fdvla_gym.spec import TASK_NAMES


def test_smoke_benchmark_writes_all_tables_json_and_chart(smoke_benchmark):
    out, summary = smoke_benchmark
    learned = [
        a
        for a in summary["agents"]
        if a not in ("scripted", "scripted_proprioceptive", "scripted_blind", "random")
    ]
    assert len(summary["activity"]["trained"]) == len(TASK_NAMES) * len(learned)
    references = {"scripted", "scripted_proprioceptive", "scripted_blind", "random"}
    assert summary["failures"] == [] and set(summary["agents"]) - set(learned) == references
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
    # the raw-force reader's probe swaps the force window alone; benchmark.json drops its rows
    probe = raw["force_sensitivity"]
    assert probe["force_only_ratio"] >= 0 and "per_episode" not in probe
    probed = {(r["agent"], r["task"]) for r in data["force_sensitivity"]}
    assert ("smolvla_force", "PressButton") in probed and ("smolvla", "PressButton") not in probed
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


def test_report_only_runs_nothing(smoke_benchmark, tmp_path, capsys):
    out, _ = smoke_benchmark
    import shutil

    copy = tmp_path / "results"
    shutil.copytree(out / "cells", copy / "cells")
    summary = run_benchmark("smoke", copy, report_only=True)
    n_eval = len(list((out / "cells").glob("eval__*.json")))
    first = capsys.readouterr().out.splitlines()[0]
    # the banner says what a report-only run does, not what a full run would cost
    assert f"report only: the tables from the {n_eval} finished" in first and " h " not in first
    assert not (copy / "data").exists() and not (copy / "checkpoints").exists()
    assert len(summary["cells"]) == len(list((out / "cells").glob("eval__*.json")))
    assert "## Main results" in (copy / "benchmark.md").read_text()


def test_unknown_preset_and_agents():
    with pytest.raises(ValueError, match="unknown benchmark preset"):
        run_benchmark("huge")
    with pytest.raises(ValueError, match="not part of the comparison"):
        run_benchmark("smoke", agents=["gpt5"])


# ----------------------------------------------------------------------------- issue 14


def test_cells_record_their_preset_and_protocol(smoke_benchmark):
    from fdvla_gym.benchmark import protocol_of
    from fdvla_gym.benchmark.protocol import recipe_of

    out, _ = smoke_benchmark
    protocol = protocol_of("smoke")
    assert protocol["episodes"] == PRESETS["smoke"].episodes
    for path in (out / "cells").glob("*.json"):
        cell = json.loads(path.read_text())
        assert cell["preset"] == "smoke" and cell["benchmark_protocol"] == protocol, path.name
        if cell.get("trained", True):  # the train cells and the trained agents' eval cells
            assert cell["train_recipe"] == recipe_of(cell["agent"], "smoke"), path.name
    for path in (out / "cells").glob("eval__*.json"):
        assert json.loads(path.read_text())["protocol"]["episodes"] == protocol["episodes"]
    assert json.loads((out / "benchmark.json").read_text())["protocol"] == protocol


def test_cells_of_another_preset_are_refused_and_nothing_changes(smoke_benchmark, tmp_path):
    import shutil

    from _safety_helpers import tree_hash

    from fdvla_gym.benchmark import BenchmarkError

    out, _ = smoke_benchmark
    copy = tmp_path / "results"
    shutil.copytree(out / "cells", copy / "cells")
    run_benchmark("smoke", copy, progress=False, report_only=True)
    before = tree_hash(copy)
    with pytest.raises(BenchmarkError, match="not made with preset 'paper'.*is of preset 'smoke'"):
        run_benchmark("paper", copy, progress=False, report_only=True)
    with pytest.raises(BenchmarkError, match="not made with preset 'cpu'"):
        run_benchmark("cpu", copy, progress=False)  # a run would skip them as finished
    assert tree_hash(copy) == before
    # cells written before presets were recorded are not passed off as any preset's
    cell = next((copy / "cells").glob("eval__*.json"))
    legacy = json.loads(cell.read_text())
    del legacy["benchmark_protocol"]
    cell.write_text(json.dumps(legacy))
    with pytest.raises(BenchmarkError, match="records no preset"):
        run_benchmark("smoke", copy, progress=False, report_only=True)


def test_report_only_without_cells_is_an_error_and_creates_nothing(tmp_path):
    from fdvla_gym.benchmark import BenchmarkError

    with pytest.raises(BenchmarkError, match="no finished evaluation cells"):
        run_benchmark("smoke", tmp_path / "typo", progress=False, report_only=True)
    assert not (tmp_path / "typo").exists()


def _bench_in_subprocess(out):
    import subprocess
    import sys

    code = ("from fdvla_gym.benchmark import run_benchmark; "
            f"run_benchmark('smoke', {str(out)!r}, tasks=['PressButton'], agents=['fdvla', 'dp3'], "
            "progress=False)")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=900)


def _without_times(x):
    if isinstance(x, dict):
        return {k: _without_times(v) for k, v in x.items() if "time" not in k and k != "elapsed_s"}
    if isinstance(x, list):
        return [_without_times(v) for v in x]
    return x


def test_identical_benchmarks_give_identical_cells_checkpoints_and_tables(tmp_path):
    from _safety_helpers import tree_hash

    a, b = tmp_path / "a", tmp_path / "b"
    _bench_in_subprocess(a)
    _bench_in_subprocess(b)
    tables = [(d / "benchmark.md").read_text().split("## Wall time")[0] for d in (a, b)]
    assert tables[0] == tables[1]
    for path in sorted((a / "cells").glob("eval__*.json")):
        texts = [(d / "cells" / path.name).read_text().replace(str(d), "<out>") for d in (a, b)]
        cells = [_without_times(json.loads(t)) for t in texts]
        assert cells[0]["per_episode"] and cells[0] == cells[1], path.name
    weights = {d: {k: v for k, v in tree_hash(d / "checkpoints").items() if "safetensors" in k}
               for d in (a, b)}  # fmt: skip
    assert weights[a] and weights[a] == weights[b]


# ----------------------------------------------------------------------------- issue 21


def test_a_cell_written_before_demo_noise_counts_as_clean_demos(tmp_path, monkeypatch):
    import dataclasses

    from fdvla_gym.benchmark import BenchmarkError, protocol
    from fdvla_gym.benchmark.protocol import load_cells, protocol_of

    legacy = {k: v for k, v in protocol_of("smoke").items() if k != "demo_noise"}
    cells = tmp_path / "cells"
    cells.mkdir()
    (cells / "eval__x.json").write_text(json.dumps({"benchmark_protocol": legacy}))
    assert len(load_cells(cells, protocol_of("smoke"))) == 1  # made with clean demos: the same
    noisy = dataclasses.replace(PRESETS["smoke"], demo_noise=0.2)
    monkeypatch.setitem(protocol.PRESETS, "smoke", noisy)
    with pytest.raises(BenchmarkError, match=r"demo_noise=0.0 \(now 0.2\)"):
        load_cells(cells, protocol_of("smoke"))


def test_the_benchmark_collects_its_demos_with_the_presets_dart_noise(tmp_path, monkeypatch):
    import dataclasses

    from fdvla_gym.benchmark import jobs, protocol
    from fdvla_gym.data.reader import read_info

    noisy = dataclasses.replace(PRESETS["smoke"], demo_noise=0.2, demo_teacher="exact")
    monkeypatch.setitem(protocol.PRESETS, "smoke", noisy)
    ctx = {"preset": "smoke", "out": str(tmp_path), "workers": 1, "progress": False}
    assert jobs.run_job({"kind": "collect", "task": "PressButton"}, ctx)["collected"]
    recorded = read_info(tmp_path / "data" / "PressButton")["fdvla_gym"]
    assert recorded["dart_noise"] == 0.2 and recorded["teacher"] == "exact"


def test_expected_training_minutes_follow_the_presets_steps():
    import dataclasses

    from fdvla_gym.benchmark.runner import CPU_COST, expected_minutes

    # CPU_COST was measured at 6000 steps, eager
    cpu = dataclasses.replace(PRESETS["cpu"], train_steps=6000, compile_training=False)
    tasks = list(TASK_NAMES)
    once = expected_minutes(cpu, tasks, ["smolvla"], jobs=2)
    thrice = expected_minutes(dataclasses.replace(cpu, train_steps=18000), tasks, ["smolvla"], 2)
    trainings = len(tasks) * len(cpu.seeds_for("smolvla"))
    extra = 2 * CPU_COST["train_min"]["smolvla"] * trainings / 2  # two more runs' worth, 2 jobs
    assert thrice - once == pytest.approx(extra)


def test_a_compiled_training_is_expected_at_its_measured_preset_speed_where_it_compiles():
    import dataclasses

    from fdvla_gym.benchmark.runner import CPU_COST, _train_minutes

    assert PRESETS["cpu"].compile_training and not PRESETS["paper"].compile_training
    cpu, eager = PRESETS["cpu"], dataclasses.replace(PRESETS["cpu"], compile_training=False)
    rate, measured = CPU_COST["preset_samples_per_s"], CPU_COST["compiled_train_min"]
    # a training measured in a run's cells is taken as it is
    assert _train_minutes("smolvla_force", cpu) == pytest.approx(measured["smolvla_force"])
    # the others in inverse proportion to their measured samples/s
    ratio = _train_minutes("pi0", cpu) / _train_minutes("fdvla_force_token", cpu)
    assert ratio == pytest.approx(rate["fdvla_force_token"] / rate["pi0"])
    assert rate["pi0"] < rate["smolvla"]  # the 7x larger model is slower: measured, not assumed
    # eager: the eager measurement at its steps; DP3 does not compile, so the same both ways
    eager_pi0 = CPU_COST["train_min"]["pi0"] * 12000 / CPU_COST["measured_at_steps"]
    assert _train_minutes("pi0", eager) == pytest.approx(eager_pi0)
    assert _train_minutes("dp3", cpu) == _train_minutes("dp3", eager)
    half = dataclasses.replace(cpu, train_steps=6000)
    assert _train_minutes("pi0", half) == pytest.approx(_train_minutes("pi0", cpu) / 2)


def test_the_benchmark_compiles_the_trainings_of_the_agents_that_support_it(tmp_path, monkeypatch):
    import dataclasses

    import fdvla_gym.train
    from fdvla_gym.benchmark import jobs, protocol

    asked = {}

    def fake_train(agent, data, **kw):
        asked[agent] = kw["compile"]
        raise RuntimeError("stop here")  # only the call's arguments matter

    monkeypatch.setattr(fdvla_gym.train, "train_agent", fake_train)
    compiled = dataclasses.replace(PRESETS["smoke"], compile_training=True)
    monkeypatch.setitem(protocol.PRESETS, "smoke", compiled)
    ctx = {"preset": "smoke", "out": str(tmp_path), "workers": 1, "progress": False}
    for agent in ("smolvla", "dp3"):
        with pytest.raises(RuntimeError, match="stop here"):
            jobs._train({"agent": agent, "task": "PressButton", "seed": 0}, ctx, {"skipped": []})
    assert asked == {"smolvla": True, "dp3": False}
    assert protocol.PROTOCOL_DEFAULTS["compile_training"] is False  # earlier cells: eager


def test_a_reference_cell_outlives_a_new_training_recipe_and_a_trained_one_does_not(tmp_path):
    from fdvla_gym.benchmark import BenchmarkError
    from fdvla_gym.benchmark.protocol import load_cells, protocol_of

    earlier = {**protocol_of("cpu"), "train_steps": None, "demo_noise": 0.0, "demos": 10}
    cells = tmp_path / "cells"
    cells.mkdir()
    reference = {"agent": "random", "trained": False, "benchmark_protocol": earlier}
    (cells / "eval__random.json").write_text(json.dumps(reference))
    assert len(load_cells(cells, protocol_of("cpu"))) == 1
    (cells / "eval__random.json").write_text(
        json.dumps({**reference, "benchmark_protocol": {**earlier, "episodes": 7}})
    )
    with pytest.raises(BenchmarkError, match="episodes=7"):  # evaluation keys still count
        load_cells(cells, protocol_of("cpu"))
    (cells / "eval__random.json").unlink()
    trained = {"agent": "smolvla", "trained": True, "benchmark_protocol": earlier}
    (cells / "eval__smolvla.json").write_text(json.dumps(trained))
    with pytest.raises(BenchmarkError, match="demos=10"):
        load_cells(cells, protocol_of("cpu"))


def test_a_cell_written_before_demo_teacher_counts_as_the_vision_teacher(tmp_path):
    from fdvla_gym.benchmark import BenchmarkError
    from fdvla_gym.benchmark.protocol import load_cells, protocol_of

    assert protocol_of("cpu")["demo_teacher"] == "exact"
    legacy = {k: v for k, v in protocol_of("cpu").items() if k != "demo_teacher"}
    cells = tmp_path / "cells"
    cells.mkdir()
    (cells / "eval__x.json").write_text(json.dumps({"benchmark_protocol": legacy}))
    with pytest.raises(BenchmarkError, match=r"demo_teacher='vision' \(now 'exact'\)"):
        load_cells(cells, protocol_of("cpu"))


def test_a_trained_cell_of_another_training_recipe_is_refused(tmp_path, monkeypatch):
    from fdvla_gym.agents.vla import config as vla_config
    from fdvla_gym.benchmark import BenchmarkError
    from fdvla_gym.benchmark.protocol import load_cells, protocol_of, recipe_of

    recipe = recipe_of("smolvla", "smoke")
    assert recipe["agent"]["preset"] == "smoke" and recipe["trainer"]["batch_size"] == 4
    cells = tmp_path / "cells"
    cells.mkdir()
    cell = {"agent": "smolvla", "trained": True, "benchmark_protocol": protocol_of("smoke"),
            "train_recipe": recipe}  # fmt: skip
    (cells / "eval__smolvla.json").write_text(json.dumps(cell))
    reference = {"agent": "random", "trained": False, "benchmark_protocol": protocol_of("smoke"),
                 "train_recipe": {"agent": {"anything": 1}}}  # fmt: skip
    (cells / "eval__random.json").write_text(json.dumps(reference))
    assert len(load_cells(cells, protocol_of("smoke"))) == 2
    shifted = {**vla_config._TRAIN_PRESET_OVERRIDES["smoke"], "random_shift_px": 2}
    monkeypatch.setitem(vla_config._TRAIN_PRESET_OVERRIDES, "smoke", shifted)
    with pytest.raises(
        BenchmarkError, match=r"smolvla recipe: agent.random_shift_px=None \(now 2\)"
    ):
        load_cells(cells, protocol_of("smoke"))
    (cells / "eval__smolvla.json").write_text(json.dumps({**cell, "agent": "gone"}))
    with pytest.raises(BenchmarkError, match="agent 'gone', which this fdvla-gym does not train"):
        load_cells(cells, protocol_of("smoke"))


def test_other_acting_settings_evaluate_the_same_checkpoint_again(tmp_path, monkeypatch):
    import fdvla_gym.evaluate
    from fdvla_gym.agents.vla import config as vla_config
    from fdvla_gym.benchmark import jobs
    from fdvla_gym.benchmark.jobs import eval_cell_path
    from fdvla_gym.benchmark.protocol import acting_is_stale, load_cells, protocol_of, recipe_of

    recipe = recipe_of("smolvla", "cpu")
    assert recipe["acting"] == {"n_action_steps": 1, "num_steps": 5}
    assert "n_action_steps" not in recipe["agent"]  # the training's part
    # a cell written before the split: its acting settings sat in the recipe's agent part
    legacy = {**recipe, "agent": {**recipe["agent"], **recipe["acting"]}}
    legacy.pop("acting")
    train = {"agent": "smolvla", "task": "PressButton", "seed": 0, "checkpoint": "ckpt",
             "train_wall_time_s": 1.0, "train_recipe": legacy, "trained": True,
             "benchmark_protocol": protocol_of("cpu")}  # fmt: skip
    cell = {**train, "mode": "default", "successes": 3}
    path = eval_cell_path(tmp_path, "smolvla", "PressButton", "default", 0)
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(cell))
    (path.parent / "train__smolvla__PressButton__s0.json").write_text(json.dumps(train))
    assert (
        not acting_is_stale(cell, "cpu") and len(load_cells(path.parent, protocol_of("cpu"))) == 1
    )
    acting = {**vla_config._TRAIN_PRESET_OVERRIDES["cpu"], "sample_noise_scale": 0.0}
    monkeypatch.setitem(vla_config._TRAIN_PRESET_OVERRIDES, "cpu", acting)
    assert acting_is_stale(cell, "cpu")
    assert load_cells(path.parent, protocol_of("cpu")) == []  # not finished: evaluated again
    assert len(load_cells(path.parent, protocol_of("cpu"), "train")) == 1  # the training stands
    asked = {}

    def fake_evaluate(checkpoint, task, **kw):
        asked.update(checkpoint=checkpoint, acting=kw["agent_overrides"])
        return {"successes": 5}

    monkeypatch.setattr(fdvla_gym.evaluate, "evaluate", fake_evaluate)
    ctx = {"preset": "cpu", "out": str(tmp_path), "workers": 1, "progress": False}
    activity = {"evaluated_again": [], "evaluated": [], "skipped": []}
    job = {"kind": "agent", "agent": "smolvla", "task": "PressButton"}
    jobs._evaluate(job, "default", train, ctx, activity)
    want = {"n_action_steps": 1, "num_steps": 5, "sample_noise_scale": 0.0}
    assert asked == {"checkpoint": "ckpt", "acting": want}
    assert activity["evaluated_again"] == ["smolvla/PressButton/default/s0"]
    again = json.loads(path.read_text())
    assert again["acting"] == want and again["successes"] == 5 and not acting_is_stale(again, "cpu")
    jobs._evaluate(job, "default", train, ctx, activity)  # now current: kept
    assert activity["skipped"] == ["eval smolvla/PressButton/default/s0"]


def test_a_compiling_preset_without_a_cpp_compiler_is_refused_in_one_line(tmp_path, monkeypatch):
    import shutil

    from fdvla_gym.benchmark import AGENT_GROUPS, BenchmarkError, runner

    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(BenchmarkError, match="needs a C\\+\\+ compiler"):
        run_benchmark("cpu", tmp_path / "r", tasks=["PressButton"], agents=["smolvla"],
                      progress=False)  # fmt: skip
    assert not (tmp_path / "r" / "cells").exists()  # refused before any work
    runner._check_compiler("cpu", list(AGENT_GROUPS["reference"]))  # nothing compiles
    runner._check_compiler("smoke", ["smolvla"])  # the smoke preset trains eager


def test_force_tracking_acts_with_the_recipes_acting_settings_over_enough_episodes(monkeypatch):
    import fdvla_gym.force_tracking
    from fdvla_gym.benchmark import jobs

    asked = {}

    def fake_tracking(checkpoint, task, **kw):
        asked.update(kw)
        return {"cosine_mean": 1.0, "trace": []}

    monkeypatch.setattr(fdvla_gym.force_tracking, "force_token_tracking", fake_tracking)
    acting = {"n_action_steps": 1, "num_steps": 5}
    result = jobs._tracking("ckpt", "PressButton", PRESETS["cpu"], acting)
    assert asked["agent_overrides"] == acting and "trace" not in result
    assert asked["episodes"] == jobs.TRACKING_EPISODES == 10  # 1 gave no held-out R^2
    jobs._tracking("ckpt", "PressButton", PRESETS["smoke"], acting)
    assert asked["episodes"] == PRESETS["smoke"].episodes  # never more than the evaluation's
