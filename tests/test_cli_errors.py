"""Issue 14: every bad invocation ends with one line on stderr naming the problem, a non-zero
exit and no traceback, and leaves everything already saved unchanged."""

import fcntl
import json
import os
import shutil
import subprocess
import sys

import pytest
from _safety_helpers import corrupt_png_frames, tree_hash

from fdvla_gym import spec


def cli(*args, env=None, umask=None):
    return subprocess.run(
        [sys.executable, "-m", "fdvla_gym.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, **(env or {})},
        preexec_fn=(lambda: os.umask(umask)) if umask is not None else None,
    )


def assert_refused(args, problem, *saved, env=None):
    """Run a bad invocation: exit != 0, one stderr line containing ``problem``, no traceback,
    and every path in ``saved`` byte-identical before and after."""
    before = [tree_hash(p) for p in saved]
    proc = cli(*args, env=env)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0, f"{args}: exit 0\n{proc.stdout}"
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert len(lines) == 1, f"{args}: stderr is not one line:\n{proc.stderr}"
    assert problem in lines[0], f"{args}: {lines[0]!r} does not name {problem!r}"
    assert [tree_hash(p) for p in saved] == before, f"{args} changed what was saved"
    return lines[0]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A 1-episode dataset and a 2-step fdvla run on it (made through the CLI)."""
    root = tmp_path_factory.mktemp("cli_errors")
    data, run = root / "data", root / "run"
    proc = cli("collect", "--task", "PressButton", "--episodes", 1, "--out", data,
               "--image-size", 32, "--quiet")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    proc = cli("train", "--agent", "fdvla", "--data", data, "--preset", "smoke", "--steps", 2,
               "--out", run, "--quiet")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return root, data, run


def test_training_run_refusals(work):
    root, data, run = work
    base = ["train", "--data", data, "--preset", "smoke", "--steps", 3, "--out", run, "--quiet"]
    line = assert_refused(
        ["train", "--agent", "fdvla", *base[1:]], "already holds a training run", run, data
    )
    assert "--resume" in line and "--overwrite" in line and "--out" in line
    assert_refused(["train", "--agent", "smolvla", *base[1:], "--resume"],
                   "the run trains agent 'fdvla', not 'smolvla'", run, data)  # fmt: skip
    assert_refused(
        ["train", "--agent", "random", "--data", data],
        "agent 'random' cannot be trained",
        run,
        data,
    )
    assert_refused(["train", "--agent", "fdvla", *base[1:], "--resume", "--overwrite"],
                   "exclude each other", run)  # fmt: skip
    assert_refused(["train", "--agent", "fdvla", "--data", data, "--steps", 0], "--steps", data)


def test_collect_refusals(work, tmp_path):
    root, data, _ = work
    afile = tmp_path / "notes.txt"
    afile.write_text("not a dataset")
    assert_refused(["collect", "--task", "PressButton", "--episodes", 1, "--out", afile],
                   "not a directory", afile)  # fmt: skip
    fresh = tmp_path / "fresh"
    assert_refused(["collect", "--task", "PressButton", "--episodes", 1, "--out", fresh,
                    "--seed-start", -1], "--seed-start: must be >= 0")  # fmt: skip
    assert not fresh.exists()  # no empty dataset directory left behind
    fd = os.open(data / "meta", os.O_RDONLY)  # a concurrent writer holds the dataset's lock
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert_refused(["collect", "--task", "PressButton", "--episodes", 2, "--out", data],
                       "being written by another process", data)  # fmt: skip
    finally:
        os.close(fd)
    assert_refused(["collect", "--task", "Juggle", "--out", fresh], "unknown task 'Juggle'")


def test_eval_refusals(work, tmp_path):
    _, _, run = work
    ck = tmp_path / "ck"
    shutil.copytree(run / "checkpoints" / "last" / "agent", ck)
    (ck / "stats.json").unlink()
    assert_refused(["eval", "--agent", ck, "--task", "PressButton", "--episodes", 1,
                    "--image-size", 32], "required file stats.json is missing", ck)  # fmt: skip
    # a force agent in the sensor-free profile fails inside both worker processes
    assert_refused(["eval", "--agent", "smolvla_force", "--task", "PressButton", "--episodes", 2,
                    "--workers", 2, "--force-sensor", "none"],
                   "requires observation key(s) ['force']")  # fmt: skip
    assert_refused(["eval", "--agent", "random", "--task", "PressButton", "--image-size", 0],
                   "--image-size: must be >= 1")  # fmt: skip
    # a checkpoint takes acting settings only: its architecture is in its weights
    assert_refused(["eval", "--agent", run, "--task", "PressButton", "--episodes", 1,
                    "--set", "chunk_size=2"], "only acting settings", run)  # fmt: skip


def _fake_cell(preset: str) -> dict:
    from fdvla_gym.benchmark import protocol_of

    return {"agent": "fdvla", "task": "PressButton", "mode": "default", "episodes": 2,
            "successes": 1, "success_rate": 0.5, "wilson_95": [0.09, 0.91], "wall_time_s": 1.0,
            "force_sensor": "none", "preset": preset, "benchmark_protocol": protocol_of(preset)}  # fmt: skip


def test_benchmark_report_refusals(tmp_path):
    missing = tmp_path / "nosuchdir"
    assert_refused(["benchmark", "--report-only", "--out", missing], "no finished evaluation cells")
    assert not missing.exists()
    results = tmp_path / "results"
    (results / "cells").mkdir(parents=True)
    cell = results / "cells" / "eval__fdvla__PressButton__default.json"
    cell.write_text(json.dumps(_fake_cell("smoke")))
    ok = cli("benchmark", "--report-only", "--preset", "smoke", "--out", results, "--quiet")
    assert ok.returncode == 0, ok.stderr
    assert "1/2 (50%, 9%–91%)" in (results / "benchmark.md").read_text()
    assert_refused(["benchmark", "--report-only", "--preset", "paper", "--out", results, "--quiet"],
                   "not made with preset 'paper'", results)  # fmt: skip


def test_corrupt_frame_is_named_and_check_lists_every_problem(work, tmp_path):
    _, data, _ = work
    bad = tmp_path / "bad"
    shutil.copytree(data, bad)
    corrupt_png_frames(bad, "observation.images.main", [3])
    corrupt_png_frames(bad, "observation.images.wrist", [5])
    line = assert_refused(["train", "--agent", "fdvla", "--data", bad, "--preset", "smoke",
                           "--steps", 3, "--out", tmp_path / "run", "--quiet"],
                          f"dataset {bad}: corrupt image", bad)  # fmt: skip
    assert "episode 0, frame 3" in line and "observation.images.main" in line
    proc = cli("check", bad)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    problems = proc.stdout.strip().splitlines()
    assert len(problems) == 2
    assert "episode 0, frame 3: observation.images.main" in problems[0]
    assert "episode 0, frame 5: observation.images.wrist" in problems[1]
    good = cli("check", data)
    assert good.returncode == 0 and "no problems" in good.stdout
    assert_refused(["check", tmp_path / "nothing"], "1 problem(s)")


def test_debug_flag_and_env_var_show_the_traceback(work):
    _, data, _ = work
    for args, env in ((["--debug", "train"], None), (["train", "--debug"], None),
                      (["train"], {"FDVLA_DEBUG": "1"})):  # fmt: skip
        proc = cli(*args, "--agent", "random", "--data", data, env=env)
        assert proc.returncode != 0 and "Traceback" in proc.stderr, args
        assert "ValueError: agent 'random' cannot be trained" in proc.stderr


def test_files_honour_the_umask(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    for args in (["collect", "--task", "PressButton", "--episodes", 1, "--out", data, "--image-size", 32,
                  "--quiet"],
                 ["train", "--agent", "fdvla", "--data", data, "--preset", "smoke", "--steps", 1,
                  "--out", run, "--quiet"]):  # fmt: skip
        proc = cli(*args, umask=0o027)
        assert proc.returncode == 0, proc.stderr
    files = [
        p for root in (data, run) for p in root.rglob("*") if p.is_file() and not p.is_symlink()
    ]
    modes = {oct(p.stat().st_mode & 0o777) for p in files}
    assert any(p.suffix == ".safetensors" for p in files) and any(
        p.suffix == ".parquet" for p in files
    )
    assert modes == {oct(0o640)}, {str(p): oct(p.stat().st_mode & 0o777) for p in files}


def test_collect_force_sensor_none_gives_a_force_free_dataset(tmp_path):
    data = tmp_path / "force_free"
    proc = cli("collect", "--task", "PressButton", "--episodes", 1, "--out", data,
               "--image-size", 32, "--force-sensor", "none", "--quiet")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    info = json.loads((data / "meta" / "info.json").read_text())
    assert spec.FORCE_FEATURE not in info["features"]
    assert info["fdvla_gym"]["force_sensor"] == "none"
    # an agent that learns from force says why it cannot use it; a force-free one trains
    assert_refused(["train", "--agent", "fdvla", "--data", data, "--preset", "smoke", "--steps", 1,
                    "--out", tmp_path / "r1", "--quiet"], "has no observation.force", data)  # fmt: skip
    ok = cli("train", "--agent", "smolvla", "--data", data, "--preset", "smoke", "--steps", 1,
             "--out", tmp_path / "r2", "--quiet")  # fmt: skip
    assert ok.returncode == 0, ok.stderr
