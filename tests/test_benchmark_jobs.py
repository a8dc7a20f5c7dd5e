"""The benchmark's jobs on the smoke preset: reference rows, ``--jobs 2`` = ``--jobs 1``, a
failing cell or a dying process fails only itself, stale force tracking is recomputed."""

import json
import os
import shutil

import pytest

from fdvla_gym.benchmark import banner, run_benchmark
from fdvla_gym.benchmark.jobs import run_jobs, sensitivity_code_version, tracking_code_version

SMALL = dict(tasks=["PressButton"], agents=["fdvla", "reference"], progress=False)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """fdvla and the reference rows on PressButton at the smoke preset, one job."""
    out = tmp_path_factory.mktemp("bench_small") / "results"
    return out, run_benchmark("smoke", out, jobs=1, **SMALL)


def _tables(out):
    return (out / "benchmark.md").read_text().split("## Wall time")[0]


def _without_times(x):
    if isinstance(x, dict):
        return {k: _without_times(v) for k, v in x.items()
                if "time" not in k and k not in ("elapsed_s", "workers")}  # fmt: skip
    if isinstance(x, list):
        return [_without_times(v) for v in x]
    return x


def test_reference_rows_appear_with_their_rates(small_run):
    out, summary = small_run
    assert summary["failures"] == []
    rows = {r["agent"]: r for r in summary["tables"]["reference"]}
    assert list(rows) == ["scripted", "scripted_proprioceptive", "scripted_blind", "random"]
    md = _tables(out)
    for label, agent in (("scripted force expert", "scripted"),
                         ("proprioceptive expert", "scripted_proprioceptive"),
                         ("vision-only expert", "scripted_blind"), ("random", "random")):  # fmt: skip
        cell = rows[agent]["cells"]["PressButton"]
        raw = json.loads(
            (out / "cells" / f"eval__{agent}__PressButton__default__s0.json").read_text()
        )
        assert cell["successes"] == sum(r["success"] for r in raw["per_episode"])
        assert cell["rate"] == raw["success_rate"] and cell["episodes"] == 2
        assert f"| {label} | – | – | {cell['successes']}/2 (" in md
        # same evaluation seeds as the learned agent: the comparisons are paired
        fd = json.loads((out / "cells" / "eval__fdvla__PressButton__default__s0.json").read_text())
        assert [r["seed"] for r in raw["per_episode"]] == [r["seed"] for r in fd["per_episode"]]
    # the ladder's adjacent rungs, and fdvla against the two force-blind experts
    for diff in ("force expert − proprioceptive expert", "proprioceptive expert − vision-only "
                 "expert", "vision-only expert − random", "fdvla − proprioceptive expert",
                 "fdvla − vision-only expert"):  # fmt: skip
        assert f"| {diff} |" in md
    # the learned agent's row names its parameter count and the FDM's share of it
    assert "| fdvla | 0." in md and " M (FDM " in md


def test_jobs_2_gives_the_same_tables_and_cells_as_jobs_1(small_run, tmp_path):
    out, first = small_run
    summary = run_benchmark("smoke", tmp_path / "b", jobs=2, **SMALL)
    assert summary["failures"] == [] and sorted(summary["activity"]["evaluated"]) == sorted(
        first["activity"]["evaluated"]
    )
    assert _tables(tmp_path / "b") == _tables(out)
    for path in sorted((out / "cells").glob("eval__*.json")):
        cells = [json.loads((d / "cells" / path.name).read_text().replace(str(d), "<out>"))
                 for d in (out, tmp_path / "b")]  # fmt: skip
        assert _without_times(cells[0]) == _without_times(cells[1]), path.name


def test_a_failing_cell_is_reported_and_the_others_are_kept(small_run, tmp_path):
    out, _ = small_run
    copy = tmp_path / "results"
    shutil.copytree(out / "data", copy / "data")
    train = json.loads((out / "cells" / "train__fdvla__PressButton__s0.json").read_text())
    train["checkpoint"] = str(tmp_path / "deleted_checkpoint")
    (copy / "cells").mkdir()
    (copy / "cells" / "train__fdvla__PressButton__s0.json").write_text(json.dumps(train))
    summary = run_benchmark("smoke", copy, jobs=2, **SMALL)
    assert [f["job"] for f in summary["failures"]] == ["agent__fdvla__PressButton__s0"]
    assert "neither a checkpoint directory" in summary["failures"][0]["error"]
    assert sorted(summary["activity"]["evaluated"]) == [
        f"{a}/PressButton/default/s0"
        for a in ("random", "scripted", "scripted_blind", "scripted_proprioceptive")
    ]
    md = (copy / "benchmark.md").read_text()
    assert "## Failed cells" in md and "`agent__fdvla__PressButton__s0`" in md
    assert (copy / "failures" / "agent__fdvla__PressButton__s0.json").exists()


def _job(job, ctx):
    if job["n"] == 1:
        os._exit(3)  # a hard crash: no exception, no message
    if job["n"] == 2:
        raise RuntimeError("bad cell")
    return job["n"] * 10


def test_a_dying_process_fails_only_its_own_job():
    outcomes = run_jobs(_job, [{"n": n} for n in range(4)], {}, n_jobs=2)
    assert [o["ok"] for o in outcomes] == [True, False, False, True]
    assert outcomes[0]["result"] == 0 and outcomes[3]["result"] == 30
    assert outcomes[1]["error"] == "the job's process died (exit code 3)"
    assert outcomes[2]["error"] == "RuntimeError: bad cell"
    in_process = run_jobs(_job, [{"n": 0}, {"n": 2}, {"n": 3}], {}, n_jobs=1)
    assert [o.get("result") for o in in_process] == [0, None, 30]


def _copy_of_cell(small_run, tmp_path, agent):
    """A copy of the small run in ``tmp_path``; (its root, the agent's PressButton cell path)."""
    copy = tmp_path / "results"
    shutil.copytree(small_run[0], copy)
    return copy, copy / "cells" / f"eval__{agent}__PressButton__default__s0.json"


def test_stale_force_tracking_is_recomputed_by_the_next_run(small_run, tmp_path):
    copy, path = _copy_of_cell(small_run, tmp_path, "fdvla")
    cell = json.loads(path.read_text())
    current = cell["force_tracking"]
    assert current["code_version"] == tracking_code_version()
    cell["force_tracking"] = {**current, "code_version": "0ld", "cosine_mean": 2.0}
    path.write_text(json.dumps(cell))
    assert run_benchmark("smoke", copy, report_only=True, **SMALL)["force_tracking"][0]["stale"]
    again = run_benchmark("smoke", copy, jobs=1, **SMALL)
    assert again["activity"]["retracked"] == ["fdvla/PressButton/default/s0"]
    assert again["activity"]["evaluated"] == [] and again["activity"]["trained"] == []
    assert json.loads(path.read_text())["force_tracking"] == current
    assert not again["force_tracking"][0]["stale"]


def test_the_force_agents_default_cell_carries_its_force_sensitivity_probe(small_run):
    out, summary = small_run
    cells = {p.name: json.loads(p.read_text()) for p in (out / "cells").glob("eval__*.json")}
    probe = cells["eval__fdvla__PressButton__default__s0.json"]["force_sensitivity"]
    # the smoke preset's 2 demos; fdvla reads no sensor, so no force-only response
    assert probe["episodes"] == 2 and probe["code_version"] == sensitivity_code_version()
    assert probe["mean"]["expert"] > 0 and "force_only_ratio" not in probe
    assert probe["full_ratio"] >= 0 and probe["token_ratio"] >= 0
    others = [name for name, c in cells.items() if "force_sensitivity" in c]
    assert others == [
        "eval__fdvla__PressButton__default__s0.json"
    ]  # not the experts' nor novel modes
    [row] = summary["force_sensitivity"]
    assert (row["agent"], row["task"], row["stale"]) == ("fdvla", "PressButton", False)
    assert "| fdvla | PressButton | 0 | 2 |" in (out / "benchmark.md").read_text()


@pytest.mark.parametrize("change", ["stale", "missing"])
def test_a_stale_or_missing_probe_is_redone_without_evaluating_again(small_run, tmp_path, change):
    copy, path = _copy_of_cell(small_run, tmp_path, "fdvla")
    cell = json.loads(path.read_text())
    current = cell["force_sensitivity"]
    if change == "stale":
        cell["force_sensitivity"] = {**current, "code_version": "0ld", "full_ratio": 9.0}
    else:
        del cell["force_sensitivity"]
    path.write_text(json.dumps(cell))
    before = run_benchmark("smoke", copy, report_only=True, **SMALL)["force_sensitivity"]
    assert before[0]["stale"] if change == "stale" else before == []
    again = run_benchmark("smoke", copy, jobs=1, **SMALL)
    assert again["activity"]["probed"] == ["fdvla/PressButton/default/s0"]
    assert again["activity"]["evaluated"] == [] and again["activity"]["retracked"] == []
    assert json.loads(path.read_text())["force_sensitivity"] == current  # same seed, same probe
    assert not again["force_sensitivity"][0]["stale"]


def test_a_reference_cell_of_other_expert_code_is_evaluated_again(small_run, tmp_path):
    from fdvla_gym.benchmark.jobs import reference_code_version

    copy, path = _copy_of_cell(small_run, tmp_path, "scripted_blind")
    current = json.loads(path.read_text())
    assert current["reference_code_version"] == reference_code_version("PressButton")
    path.write_text(json.dumps({**current, "reference_code_version": "0ld", "successes": 99}))
    shown = run_benchmark("smoke", copy, report_only=True, **SMALL)
    assert shown["stale_reference"] == ["scripted_blind/PressButton"]
    assert all(c["agent"] != "scripted_blind" for c in shown["cells"])
    blind_row = next(r for r in shown["tables"]["reference"] if r["agent"] == "scripted_blind")
    assert blind_row["cells"]["PressButton"] is None  # not shown as this code's number
    assert "Stale reference cells" in (copy / "benchmark.md").read_text()
    again = run_benchmark("smoke", copy, jobs=1, **SMALL)
    assert again["stale_reference"] == []
    assert again["activity"]["evaluated_again"] == ["scripted_blind/PressButton/default/s0"]
    assert again["activity"]["trained"] == []
    redone = json.loads(path.read_text())
    assert redone["successes"] == current["successes"]
    assert redone["reference_code_version"] == current["reference_code_version"]


def test_banner_says_what_runs_and_what_the_full_comparison_costs():
    from fdvla_gym.benchmark import AGENT_GROUPS

    line = banner(
        "cpu", list(AGENT_GROUPS["reference"]), ["PressButton", "InsertPlug", "CleanWhiteboard"], 2
    )
    assert (
        line.startswith("preset cpu, reference rows only") and "100 shared evaluation seeds" in line
    )
    assert (
        "'fdvla-gym benchmark --preset cpu --jobs 2' (~" in line
        and " h on this 2-core machine" in line
    )
    assert "say nothing about the methods" in banner(
        "smoke", list(AGENT_GROUPS["all"]), ["PressButton"], 1
    )


def test_scripted_agent_takes_a_strategy_and_the_blind_one_reads_no_force():
    import gymnasium as gym
    import numpy as np

    from fdvla_gym import agents

    env = gym.make("fdvla_gym/PressButton-v1", obs_mode="state")
    assert agents.make("scripted", env=env).strategy == "force"
    assert agents.make("scripted_blind", env=env).strategy == "blind"
    assert agents.make("scripted_proprioceptive", env=env).strategy == "proprioceptive"
    assert agents.make("scripted", env=env, use_force=False).strategy == "blind"
    assert agents.make("scripted", env=env, strategy="deep_press").strategy == "deep_press"
    with pytest.raises(
        ValueError, match="unknown expert strategy 'nope'.*valid: force, proprioceptive, blind"
    ):
        agents.make("scripted", env=env, strategy="nope")
    env.close()
    actions = {}
    for sensor in ("ur5e", "none"):  # the blind expert acts the same without a sensor
        env = gym.make("fdvla_gym/PressButton-v1", obs_mode="state", force_sensor=sensor)
        agent = agents.make("scripted_blind", env=env)
        obs, _ = env.reset(seed=7)
        agent.reset(seed=7)
        actions[sensor] = [agent.act(obs)]
        for _ in range(30):
            obs, *_ = env.step(actions[sensor][-1])
            actions[sensor].append(agent.act(obs))
        env.close()
    np.testing.assert_array_equal(actions["ur5e"], actions["none"])


def test_evaluation_runs_the_named_expert():
    from fdvla_gym.evaluate import evaluate

    def episodes(name, **overrides):
        report = evaluate(name, "PressButton", episodes=3, agent_overrides=overrides or None)
        return [(e["steps"], e["success"]) for e in report["per_episode"]]

    blind = episodes("scripted_blind")
    assert blind == episodes("scripted", strategy="blind") != episodes("scripted")
