"""The lever table pairs each lever with the base recipe on the same training and eval seeds."""

import json

import pytest

from tests._scripts import load_script

levers = load_script("benchmarks/learning_levers.py")


def _run(root, name, agent, successes, seed_offset=0):
    by_seed = {str(100000 + i): i < successes for i in range(10)}
    run = {"name": name, "agent": agent, "task": "PressButton", "overrides": {},
           "successes": successes, "episodes": 10, "protective_stops": 1, "elapsed_s": 120.0,
           "eval_s": 60.0, "samples_per_s": 200.0, "success_by_seed": by_seed}  # fmt: skip
    (root / name).mkdir()
    (root / name / "bisect.json").write_text(json.dumps(run))


def test_levers_are_paired_with_base_and_other_runs_ignored(tmp_path):
    _run(tmp_path, "pb_smolvla_base_s0", "smolvla", 2)
    _run(tmp_path, "pb_smolvla_base_s1", "smolvla", 3)
    _run(tmp_path, "pb_smolvla_dart_s0", "smolvla", 9)
    _run(tmp_path, "pb_smolvla_dart_s1", "smolvla", 8)
    _run(tmp_path, "pb_smolvla_force_base_s0", "smolvla_force", 1)
    _run(tmp_path, "stray", "smolvla", 5)
    cells = levers.load_runs(tmp_path)
    assert set(cells) == {("PressButton", "smolvla", "base"), ("PressButton", "smolvla", "dart"),
                          ("PressButton", "smolvla_force", "base")}  # fmt: skip
    base = cells[("PressButton", "smolvla", "base")]
    row = levers.row(
        ("PressButton", "smolvla", "dart"), cells[("PressButton", "smolvla", "dart")], base
    )
    assert row["successes"] == [9, 8] and row["paired"]["seeds"] == [0, 1]
    assert row["paired"]["diff_pp"] == 60.0  # (17 - 5) / 20
    assert row["paired"]["low_pp"] > 0  # every pair where they differ favours the lever
    assert row["train_min"] == 2.0 and row["eval_min"] == 1.0
    assert "+60.0" in levers.table([row])


def test_the_table_and_the_runs_are_written_and_read_back(tmp_path):
    _run(tmp_path, "pb_smolvla_base_s0", "smolvla", 2)
    _run(tmp_path, "pb_smolvla_dart_s0", "smolvla", 9)
    out = tmp_path / "out"
    assert levers.main(["--runs", str(tmp_path), "--out", str(out)]) == 0
    assert "| PressButton | smolvla | dart | 9/10 |" in (out / "levers.md").read_text()
    assert set(levers.load_runs(out / "runs")) == set(levers.load_runs(tmp_path))


def test_no_runs_is_a_one_line_error(tmp_path, capsys):
    assert levers.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no lever runs" in capsys.readouterr().err


def test_weights_from_copies_the_final_weights_with_only_acting_overrides(tmp_path):
    import pytest

    from fdvla_gym import agents

    bisect = load_script("benchmarks/smolvla_bisect.py")
    src = tmp_path / "src"
    agent = agents.make("smolvla", preset="smoke")
    agent.save(src / "checkpoints" / "000010" / "agent")
    (src / "checkpoints" / "last").symlink_to("000010")
    (src / "train_summary.json").write_text(json.dumps({"step": 10, "trainable": 1}))
    run = tmp_path / "variant"
    with pytest.raises(ValueError, match="only acting overrides.*'lr'"):
        bisect.copy_weights(src, run, {"lr": 1e-3})
    overrides = {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}
    bisect.copy_weights(src, run, overrides)
    copied = agents.load(run / "checkpoints" / "last" / "agent")
    assert copied.config.n_action_steps == 1 and copied.config.temporal_ensemble_coeff == 0.01
    original = agents.load(src / "checkpoints" / "000010" / "agent")
    assert original.config.temporal_ensemble_coeff is None  # the source is untouched
    for name, tensor in original.model.state_dict().items():
        assert tensor.equal(copied.model.state_dict()[name]), name
    assert json.loads((run / "train_summary.json").read_text())["step"] == 10


def test_bisect_runs_train_the_base_recipe_under_their_levers(tmp_path, monkeypatch):
    """A lever run without --set random_shift_px trains without the shift the cpu preset added."""
    bisect = load_script("benchmarks/smolvla_bisect.py")
    seen = {}

    def fake_train(args, recipe, run):
        seen.update(recipe)
        raise KeyError("stop after the recipe is known")

    monkeypatch.setattr(bisect, "train_run", fake_train)
    argv = ["--name", "x", "--data", "d", "--task", "PressButton", "--out", str(tmp_path)]
    bisect.main(argv + ["--set", "vision_stem=conv"])
    assert seen["random_shift_px"] == 0 and seen["vision_stem"] == "conv"
    assert seen["n_action_steps"] == 5 and seen["random_shift_cameras"] is None
    bisect.main(argv + ["--set", "random_shift_px=4"])
    assert seen["random_shift_px"] == 4


def test_a_weights_from_lever_is_also_paired_with_the_run_whose_weights_it_evaluates(tmp_path):
    _run(tmp_path, "pb_smolvla_base_s0", "smolvla", 2)
    _run(tmp_path, "pb_smolvla_dart_s0", "smolvla", 4)
    _run(tmp_path, "pb_smolvla_dartnas1_s0", "smolvla", 9)
    path = tmp_path / "pb_smolvla_dartnas1_s0" / "bisect.json"
    run = json.loads(path.read_text())
    path.write_text(json.dumps({**run, "weights_from": str(tmp_path / "pb_smolvla_dart_s0")}))
    out = tmp_path / "out"
    assert levers.main(["--runs", str(tmp_path), "--out", str(out)]) == 0
    rows = {r["lever"]: r for r in json.loads((out / "levers.json").read_text())}
    assert rows["dartnas1"]["weights_of"] == "dart"
    assert rows["dartnas1"]["paired_weights"]["diff_pp"] == 50.0  # (9 - 4) / 10
    assert rows["dartnas1"]["paired"]["diff_pp"] == 70.0  # against base
    assert "weights_of" not in rows["dart"]
    assert "+50.0 (" in (out / "levers.md").read_text()


def test_every_lever_is_also_paired_with_the_current_cpu_presets_recipe(tmp_path):
    _run(tmp_path, "pb_smolvla_base_s0", "smolvla", 2)
    _run(tmp_path, "pb_smolvla_ch2dartA20st12knas1ns5_s0", "smolvla", 5)
    _run(tmp_path, "pb_smolvla_kf4ch2dartA20st12knas1ns5_s0", "smolvla", 8)
    out = tmp_path / "out"
    assert levers.main(["--runs", str(tmp_path), "--out", str(out)]) == 0
    rows = {r["lever"]: r for r in json.loads((out / "levers.json").read_text())}
    assert rows["kf4ch2dartA20st12knas1ns5"]["paired_preset"]["diff_pp"] == pytest.approx(30.0)
    assert rows["base"]["paired_preset"]["diff_pp"] == pytest.approx(-30.0)
    assert "paired_preset" not in rows["ch2dartA20st12knas1ns5"]  # the preset row itself
    assert "| kf4ch2dartA20st12knas1ns5 | 8/10 | +60.0" in (out / "levers.md").read_text()
    assert "| +30.0 (" in (out / "levers.md").read_text()


def test_a_difference_on_fewer_seeds_than_the_row_has_names_its_seeds(tmp_path):
    _run(tmp_path, "pb_smolvla_base_s0", "smolvla", 2)
    _run(tmp_path, "pb_smolvla_dart_s0", "smolvla", 9)
    _run(tmp_path, "pb_smolvla_dart_s1", "smolvla", 1)
    out = tmp_path / "out"
    assert levers.main(["--runs", str(tmp_path), "--out", str(out)]) == 0
    assert "| dart | 9/10, 1/10 | +70.0 (" in (out / "levers.md").read_text()
    assert "(seed 0 only)" in (out / "levers.md").read_text()
