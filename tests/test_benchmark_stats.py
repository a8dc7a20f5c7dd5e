"""The benchmark's statistics on constructed data: hierarchical bootstrap of seed-aggregated
cells, paired differences, the paper preset's headline episodes, stale force tracking."""

import json

import numpy as np
import pytest

from fdvla_gym.benchmark import PRESETS, protocol_of, run_benchmark, stats
from fdvla_gym.benchmark import report as rep
from fdvla_gym.evaluate import EVAL_SEED_START


def _cell(agent, outcomes, seed=0, task="PressButton", mode="default", preset="cpu", **extra):
    records = [{"seed": EVAL_SEED_START + i, "success": bool(o)} for i, o in enumerate(outcomes)]
    n, s = len(outcomes), int(sum(outcomes))
    return {"agent": agent, "task": task, "mode": mode, "seed": seed, "episodes": n,
            "successes": s, "success_rate": s / n, "wall_time_s": 1.0, "per_episode": records,
            "force_sensor": "none", "preset": preset, "benchmark_protocol": protocol_of(preset),
            **extra}  # fmt: skip


def _exactly(successes, n=100, rng=None):
    x = np.zeros(n)
    x[:successes] = 1
    return (rng.permutation(x) if rng is not None else x).tolist()


def test_identical_agents_give_an_interval_around_zero():
    rng = np.random.default_rng(1)
    runs = [(rng.random(100) < 0.5).astype(float).tolist() for _ in range(2)]
    cells = [_cell(a, runs[s], seed=s) for a in ("fdvla", "smolvla") for s in (0, 1)]
    result, _ = rep.paired(rep.Outcomes(cells), *[(a, "PressButton", "default")
                                                   for a in ("fdvla", "smolvla")], 4000)  # fmt: skip
    low, high = result["ci_95"]
    assert result["diff"] == 0.0 and low < 0 < high and not result["significant"]
    assert abs(low + high) < 0.04  # centred on 0
    assert high - low < 0.5


def test_an_agent_that_wins_every_differing_paired_episode_gets_a_positive_interval():
    """Both agents succeed on the same 40 episodes; ``a`` also on 8 more: +8 points. Paired,
    that excludes 0, while the two cells' own (unpaired) intervals overlap."""
    b = _exactly(40)
    a = list(b)
    for i in range(40, 48):
        a[i] = 1.0
    cells = [_cell("fdvla", a, seed=s) for s in (0, 1)] + [
        _cell("smolvla", b, seed=s) for s in (0, 1)
    ]
    out = rep.Outcomes(cells)
    result, _ = rep.paired(
        out, ("fdvla", "PressButton", "default"), ("smolvla", "PressButton", "default"), 4000
    )
    assert result["diff"] == pytest.approx(0.08)
    assert 0 < result["ci_95"][0] < 0.08 < result["ci_95"][1] and result["significant"]
    # every replicate counts the resampled extra wins: never below 0
    reps = stats.paired_replicates(np.array([a]), np.array([b]), np.random.default_rng(0), 2000)
    assert reps.min() >= 0 and reps.mean() == pytest.approx(0.08, abs=0.01)
    fd = rep.aggregate(out, ("fdvla", "PressButton", "default"), 100, 4000)
    smol = rep.aggregate(out, ("smolvla", "PressButton", "default"), 100, 4000)
    assert smol["rate"] < fd["ci_95"][0] < smol["ci_95"][1] < fd["rate"]


def test_paired_interval_matches_the_normal_approximation_for_one_seed():
    rng = np.random.default_rng(3)
    a = (rng.random(400) < 0.6).astype(float)
    b = np.where(rng.random(400) < 0.8, a, 1 - a)  # agrees on ~80 % of the episodes
    d = a - b
    half = 1.959964 * d.std(ddof=0) / np.sqrt(len(d))
    low, high = stats.interval(stats.paired_replicates(a, b, np.random.default_rng(0), 20000))
    assert low == pytest.approx(d.mean() - half, abs=0.01)
    assert high == pytest.approx(d.mean() + half, abs=0.01)


def test_hierarchical_bootstrap_of_a_cell_from_two_known_runs():
    rng = np.random.default_rng(0)
    out = rep.Outcomes([_cell("fdvla", _exactly(20, rng=rng), seed=0),
                        _cell("fdvla", _exactly(80, rng=rng), seed=1)])  # fmt: skip
    cell = rep.aggregate(out, ("fdvla", "PressButton", "default"), 100, 4000)
    assert cell["rate"] == pytest.approx(0.5) and cell["per_seed_rates"] == [0.2, 0.8]
    assert cell["seeds"] == [0, 1] and cell["interval"] == "bootstrap"
    # a quarter of the replicates draw seed 0 twice (~20 %), a quarter seed 1 twice (~80 %)
    low, high = cell["ci_95"]
    assert 0.1 < low < 0.25 and 0.75 < high < 0.9
    # two seeds that agree: only the episodes' spread (sd of 200 fair coins ~3.5 points)
    same = rep.Outcomes([_cell("fdvla", _exactly(50, rng=rng), seed=s) for s in (0, 1)])
    low, high = rep.aggregate(same, ("fdvla", "PressButton", "default"), 100, 4000)["ci_95"]
    assert 0.38 < low < 0.45 and 0.55 < high < 0.62
    # the same generator state gives the same interval
    assert (
        rep.aggregate(out, ("fdvla", "PressButton", "default"), 100, 4000)["ci_95"] == cell["ci_95"]
    )


def _write_cells(directory, cells):
    (directory / "cells").mkdir(parents=True)
    for i, cell in enumerate(cells):
        (directory / "cells" / f"eval__{cell['agent']}__{i}.json").write_text(json.dumps(cell))


def test_report_of_two_seed_cells_and_paired_differences(tmp_path):
    rng = np.random.default_rng(0)
    cells = [_cell("fdvla", _exactly(70, rng=rng), seed=s) for s in (0, 1)]
    cells += [_cell("smolvla", _exactly(30, rng=rng), seed=s) for s in (0, 1)]
    _write_cells(tmp_path, cells)
    summary = run_benchmark(
        "cpu", tmp_path, tasks=["PressButton"], progress=False, report_only=True
    )
    md = (tmp_path / "benchmark.md").read_text()
    assert "| fdvla | – | 2 | 70% (" in md and "[70%, 70%]" in md
    diff = next(c for c in summary["comparisons"]["main"] if c["b"] == "smolvla")
    assert diff["per_task"]["PressButton"]["diff"] == pytest.approx(0.4)
    assert diff["mean"]["significant"]
    assert "| fdvla − smolvla | +40.0 (" in md and ") * |" in md
    assert "Not run yet" not in md.split("## Main results")[1].split("## Ablation")[0]


def test_the_report_holds_the_presets_seeds_of_each_family(tmp_path):
    """A family the preset trains on one seed (dp3 at cpu) is reported on that seed only, and
    cells written under another seed list are still this preset's cells."""
    assert PRESETS["cpu"].seeds_for("dp3") == (0,) and PRESETS["cpu"].seeds_for("fdvla") == (0, 1)
    cells = [_cell("dp3", _exactly(20), seed=0), _cell("dp3", _exactly(90), seed=1)]
    cells += [_cell("fdvla", _exactly(50), seed=s) for s in (0, 1)]
    for cell in cells:  # recorded by a version whose protocol listed the seeds
        cell["benchmark_protocol"] |= {
            "train_seeds": [0, 1],
            "family_seeds": [["dp3", [0]], ["pi0", [0]]],
        }
    _write_cells(tmp_path, cells)
    summary = run_benchmark(
        "cpu", tmp_path, tasks=["PressButton"], progress=False, report_only=True
    )
    rows = {r["agent"]: r for r in summary["tables"]["main"]}
    assert rows["dp3"]["cells"]["PressButton"]["rate"] == pytest.approx(0.2)
    assert rows["fdvla"]["cells"]["PressButton"]["rate"] == pytest.approx(0.5)
    md = (tmp_path / "benchmark.md").read_text()
    assert "| dp3 | – | 1 | 20/100 (20%" in md and "| fdvla | – | 2 | 50% (" in md


def test_paper_preset_reports_the_papers_30_episodes_and_a_100_episode_column(tmp_path):
    assert PRESETS["paper"].headline == 30 and PRESETS["paper"].episodes == 100
    # 30 successes in the first 30 episodes, none after
    cells = [_cell("fdvla", [1.0] * 30 + [0.0] * 70, seed=s, preset="paper") for s in (0, 1, 2)]
    _write_cells(tmp_path, cells)
    summary = run_benchmark(
        "paper", tmp_path, tasks=["PressButton"], progress=False, report_only=True
    )
    row = next(r for r in summary["tables"]["main"] if r["agent"] == "fdvla")
    assert row["cells"]["PressButton"]["episodes"] == 30 and row["mean"]["rate"] == 1.0
    assert row["mean_all"]["rate"] == pytest.approx(0.3)
    md = (tmp_path / "benchmark.md").read_text()
    assert "mean, 100 episodes |" in md and "| 30.0% (" in md


def test_stale_force_tracking_cells_are_marked(tmp_path):
    from fdvla_gym.benchmark.jobs import tracking_code_version

    tracking = {"cosine_mean": 0.5, "readout_r2_force_mean": 0.25}
    cells = [_cell("fdvla", [1.0, 0.0], force_tracking={**tracking, "code_version": "0ld"}),
             _cell("fdvla", [1.0, 0.0], task="InsertPlug",
                   force_tracking={**tracking, "code_version": tracking_code_version()}),
             _cell("fdvla_force_token", [0.0, 0.0], force_tracking=tracking)]  # fmt: skip
    _write_cells(tmp_path, cells)
    summary = run_benchmark("cpu", tmp_path, progress=False, report_only=True)
    stale = {(r["agent"], r["task"]): r["stale"] for r in summary["force_tracking"]}
    assert stale == {("fdvla", "PressButton"): True, ("fdvla", "InsertPlug"): False,
                     ("fdvla_force_token", "PressButton"): True}  # fmt: skip
    md = (tmp_path / "benchmark.md").read_text().split("## Force-token tracking")[1]
    assert md.count("STALE: older tracking code") == 2 and md.count("| current |") == 1


# (success, steps, protective stop) per episode; PressButton's step limit is 150
TIMED = {0: [(True, 10, False), (True, 30, False), (False, 150, False), (False, 40, True)],
         1: [(True, 20, False), (False, 150, False), (False, 150, True), (True, 150, False)]}  # fmt: skip


def _timed_cell(agent, episodes, seed=0, **extra):
    cell = _cell(agent, [float(e[0]) for e in episodes], seed=seed, **extra)
    for record, (_, steps, stop) in zip(cell["per_episode"], episodes):
        record |= {"steps": steps, "metrics": {"protective_stop": stop, "elapsed_steps": steps}}
    return cell


def test_time_to_success_pools_the_successes_of_all_seeds():
    """Median steps of the 4 successes of both seeds (10, 30, 20, 150: 25); time-outs are the
    failures at the limit without a protective stop (2 of 8). A success at the limit and a
    protective stop at the limit are no time-outs."""
    out = rep.Outcomes([_timed_cell("fdvla", TIMED[s], seed=s) for s in (0, 1)])
    tts = rep.time_to_success(out, ("fdvla", "PressButton", "default"), episodes=4)
    assert tts == {"median_steps": 25.0, "successes": 4, "timeouts": 2, "timeout_share": 0.25,
                   "episodes": 8}  # fmt: skip
    first = rep.time_to_success(out, ("fdvla", "PressButton", "default"), episodes=1)
    assert first["median_steps"] == 15.0 and first["timeouts"] == 0


def test_a_time_out_is_a_failure_at_the_cells_step_limit():
    record = {"success": False, "steps": 40, "metrics": {"protective_stop": False}}
    assert rep.is_timeout(record, rep.step_limit({"task": "PressButton", "max_episode_steps": 40}))
    assert not rep.is_timeout(record, rep.step_limit({"task": "PressButton"}))  # limit 150
    assert rep.step_limit({"task": "PressButton", "max_episode_steps": None}) == 150
    assert not rep.is_timeout(record | {"metrics": {"protective_stop": True}}, 40)


def test_report_shows_time_to_success_for_cells_and_reference_rows(tmp_path):
    """Seed-aggregated cells, a reference row and a cell without per-episode steps (an older
    cell: ``–``) in ``benchmark.json`` and the markdown's time-to-success table."""
    from fdvla_gym.benchmark.jobs import reference_code_version

    never = [(False, 150, False)] * 4
    cells = [_timed_cell("fdvla", TIMED[s], seed=s) for s in (0, 1)]
    cells += [_timed_cell("scripted", TIMED[0], trained=False,
                          reference_code_version=reference_code_version("PressButton")),
              _timed_cell("random", never, trained=False,
                          reference_code_version=reference_code_version("PressButton")),
              _cell("smolvla", [1.0, 0.0, 0.0, 1.0], seed=0)]  # fmt: skip
    _write_cells(tmp_path, cells)
    summary = run_benchmark(
        "cpu", tmp_path, tasks=["PressButton"], progress=False, report_only=True
    )
    rows = {r["agent"]: r for t in ("reference", "main") for r in summary["tables"][t]}
    assert rows["fdvla"]["cells"]["PressButton"]["time_to_success"]["median_steps"] == 25.0
    assert rows["scripted"]["cells"]["PressButton"]["time_to_success"]["timeout_share"] == 0.25
    assert rows["smolvla"]["cells"]["PressButton"]["time_to_success"] is None
    saved = json.loads((tmp_path / "benchmark.json").read_text())
    assert saved["tables"]["main"] == summary["tables"]["main"]
    md = (tmp_path / "benchmark.md").read_text().split("## Time to success")[1]
    md = md.split("## Force-token tracking")[0]
    assert "| model | PressButton |" in md
    assert "| fdvla | 25 / 25% |" in md and "| scripted force expert | 20 / 25% |" in md
    assert "| random | – / 100% |" in md and "| smolvla | – |" in md
    assert md.count("25 / 25%") == 1  # fdvla once, not again as an ablation or default row
