"""``--backend ray`` on a local 2-CPU Ray cluster (one per module): the smoke benchmark gives the
cells of ``--jobs 2`` even with its training's worker killed mid-cell, ``--report-only`` reads the
Ray run, a task failing for good is retried up to the bound and then its job's failure, ``eval
--backend ray`` gives the records of local workers; without Ray, a one-line install hint."""

import json
import os
import signal
import subprocess
import sys
import threading
from importlib.util import find_spec
from pathlib import Path

import pytest

from fdvla_gym._ray import INSTALL_HINT, MissingExtraError, RayOptions, require_ray
from fdvla_gym.benchmark import run_benchmark
from fdvla_gym.benchmark import runner as benchmark_runner
from fdvla_gym.benchmark.jobs import run_job
from fdvla_gym.cli import main

needs_ray = pytest.mark.skipif(
    find_spec("ray") is None, reason=f"Ray is not installed ({INSTALL_HINT} runs these tests)"
)
# the smallest smoke configuration of tests/test_benchmark_jobs.py
SMALL = dict(tasks=["PressButton"], agents=["fdvla", "reference"], progress=False)


@pytest.fixture(scope="module")
def cluster():
    ray = require_ray()
    # this module's job functions travel to the workers by value (they cannot import a test)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("jobs2") / "results"
    return out, run_benchmark("smoke", out, jobs=2, **SMALL)


def _kill_once_at_first_checkpoint(job, ctx):
    """``run_job``, but the first training's worker is SIGKILLed once its first checkpoint is
    on disk (a worker lost mid-cell); the marker file records that it happened."""
    marker = Path(ctx["out"]) / "killed_once"
    if job.get("phase") != "train" or marker.exists():
        return run_job(job, ctx)
    ckpt = Path(ctx["out"]) / "checkpoints" / job["agent"] / job["task"] / f"seed{job['seed']}"
    done = threading.Event()

    def kill_at_checkpoint():
        while not done.wait(0.02):
            if (ckpt / "checkpoints" / "last").exists():
                marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=kill_at_checkpoint, daemon=True).start()
    try:
        return run_job(job, ctx)
    finally:
        done.set()


@pytest.fixture(scope="module")
def ray_run(cluster, tmp_path_factory):
    """The same run on Ray, tasks writing to a separate storage directory, its training's worker
    killed once mid-training (``_kill_once_at_first_checkpoint``, shipped to the workers)."""
    root = tmp_path_factory.mktemp("ray")
    out, storage = root / "results", root / "storage"
    patch = pytest.MonkeyPatch()
    patch.setattr(benchmark_runner, "run_job", _kill_once_at_first_checkpoint)
    try:
        summary = run_benchmark("smoke", out, backend="ray", ray=RayOptions(storage=str(storage)),
                                **SMALL)  # fmt: skip
    finally:
        patch.undo()
    return out, storage, summary


def _cells(summary, *roots):
    text = json.dumps(summary["cells"], sort_keys=True)
    for root in roots:
        text = text.replace(str(root), "<out>")
    return [{k: v for k, v in c.items() if "time" not in k and k != "workers"}
            for c in json.loads(text)]  # fmt: skip


@needs_ray
def test_ray_backend_gives_the_cells_of_jobs_2_after_a_killed_worker(local_run, ray_run):
    (local_out, local), (out, storage, summary) = local_run, ray_run
    assert (storage / "killed_once").exists(), "the training's worker was never killed"
    assert summary["failures"] == [] and "fdvla/PressButton/s0" in summary["activity"]["trained"]
    written = json.loads((out / "benchmark.json").read_text())
    assert _cells(written, out, storage) == _cells(local, local_out) != []
    assert written["tables"] == json.loads((local_out / "benchmark.json").read_text())["tables"]
    # the driver wrote out's layout: the cells are copied there, the checkpoints stay in storage
    assert sorted(p.name for p in (out / "cells").glob("*.json")) == sorted(
        p.name for p in (local_out / "cells").glob("*.json")
    )
    assert not (out / "checkpoints").exists() and (storage / "checkpoints").is_dir()


@needs_ray
def test_report_only_reads_a_ray_runs_results(ray_run):
    out, storage, summary = ray_run
    before = (out / "benchmark.json").read_text()
    args = ["benchmark", "--preset", "smoke", "--out", str(out), "--tasks", "PressButton",
            "--agents", "fdvla", "reference", "--report-only", "--quiet"]  # fmt: skip
    assert main(args) == 0
    again = json.loads((out / "benchmark.json").read_text())
    assert _cells(again, out, storage) == _cells(json.loads(before), out, storage)
    assert again["activity"] == {}


def _always_fails(job, ctx):
    """A job that fails on every attempt, leaving one file per attempt."""
    attempts = Path(ctx["out"]) / "attempts"
    attempts.mkdir(exist_ok=True)
    (attempts / f"{os.getpid()}-{len(list(attempts.iterdir()))}").touch()
    raise RuntimeError(f"cell {job['task']} cannot run")


@needs_ray
def test_a_task_failing_for_good_is_retried_up_to_the_bound_then_failed(cluster, tmp_path):
    from fdvla_gym.benchmark.ray_jobs import run_jobs_ray

    ctx = {"preset": "smoke", "out": str(tmp_path), "workers": 1, "progress": False}
    jobs = [{"kind": "collect", "task": "PressButton"}]
    [outcome] = run_jobs_ray(_always_fails, jobs, ctx, RayOptions(max_retries=2))
    assert not outcome["ok"] and outcome["error"] == "RuntimeError: cell PressButton cannot run"
    assert len(list((tmp_path / "attempts").iterdir())) == 3  # the first try and 2 retries


@needs_ray
def test_eval_on_ray_gives_the_records_of_local_workers(cluster):
    from fdvla_gym.evaluate import evaluate

    kw = dict(episodes=3, workers=2, max_episode_steps=40, image_size=32)
    local = evaluate("scripted", "PressButton", **kw)
    on_ray = evaluate("scripted", "PressButton", backend="ray", **kw)

    def records(report):
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in report["per_episode"]]

    assert records(on_ray) == records(local) and [r["seed"] for r in records(local)] == [
        local["seed_start"] + i for i in range(3)]  # fmt: skip


def test_without_ray_the_backend_is_a_one_line_install_hint(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if not installed
    with pytest.raises(MissingExtraError, match=r'pip install -e "\.\[ray\]"'):
        require_ray()
    args = ["benchmark", "--preset", "smoke", "--out", str(tmp_path / "r"), "--tasks",
            "PressButton", "--agents", "random", "--backend", "ray", "--quiet"]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: --backend ray needs Ray, which is not installed: {INSTALL_HINT}"


def test_a_plain_benchmark_and_eval_do_not_import_ray():
    code = ("import sys; from fdvla_gym.cli import build_parser; import fdvla_gym.benchmark.runner;"
            " import fdvla_gym.evaluate; build_parser(); print('ray' in sys.modules)")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
