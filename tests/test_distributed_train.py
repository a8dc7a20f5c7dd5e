"""Data-parallel training under torch.distributed (gloo, CPU): 2 processes of batch B give the
loss curve and weights of 1 process of batch 2B, rank 0 writes the checkpoint, it loads in one
process, and a run resumes exactly on another number of processes with the same global batch."""

import csv
import json
import os
import shutil
import subprocess
import sys

import pytest
import torch

from fdvla_gym import agents
from fdvla_gym.cli import main

TRAIN = ["train", "--agent", "fdvla", "--preset", "smoke", "--steps", "4", "--save-every", "2",
         "--seed", "1", "--quiet"]  # fmt: skip
CURVE = ("loss", "loss_flow", "loss_dist", "loss_recon", "grad_norm", "lr")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from fdvla_gym.data import collect

    out = tmp_path_factory.mktemp("ddp") / "demos"
    collect("PressButton", 2, out, image_size=32, progress=False)
    return out


@pytest.fixture(scope="module")
def one_process(demos):
    """The smoke training in this process with batch 4 (per-sample noise, as several processes
    draw it by themselves)."""
    out = demos.parent / "one"
    assert main([*TRAIN, "--data", str(demos), "--batch-size", "4", "--per-sample-noise",
                 "--out", str(out)]) == 0  # fmt: skip
    return out


@pytest.fixture(scope="module")
def two_processes(demos):
    """The same training on 2 gloo processes (torchrun) with batch 2 each."""
    out = demos.parent / "two"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "fdvla_gym.cli", *TRAIN, "--data", str(demos), "--batch-size", "2",
           "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def _curve(run):
    rows = list(csv.DictReader((run / "train_log.csv").open()))
    return [[float(r[k]) for k in CURVE] for r in rows]


def _weights(run):
    agent = agents.load(run / "checkpoints" / "last" / "agent")
    return {k: v.clone() for k, v in agent.module().state_dict().items()}


def _close(a, b):
    return all(torch.allclose(a[k].float(), b[k].float(), rtol=1e-4, atol=1e-6) for k in a)


def test_two_gloo_processes_match_one_process_with_the_doubled_batch(one_process, two_processes):
    one, two = _curve(one_process), _curve(two_processes)
    assert len(one) == len(two) == 4
    assert torch.allclose(torch.tensor(one), torch.tensor(two), rtol=1e-5, atol=1e-6), (one, two)
    info = json.loads(
        (two_processes / "checkpoints" / "last" / "training_state" / "train.json").read_text()
    )
    assert info["num_processes"] == 2 and info["batch_size"] == 2
    # one writer: exactly the checkpoints the run keeps, no leftover temporary directory
    assert sorted(p.name for p in (two_processes / "checkpoints").iterdir()) == [
        "000002", "000004", "last"]  # fmt: skip
    # the rank-0 checkpoint loads in this single process, with the 1-process run's weights
    w1, w2 = _weights(one_process), _weights(two_processes)
    assert w1.keys() == w2.keys() and _close(w1, w2)


def test_a_two_process_run_resumes_exactly_in_one_process(demos, two_processes, tmp_path, capsys):
    run = tmp_path / "cut"
    shutil.copytree(two_processes, run, symlinks=True)
    # the run as if stopped after its step-2 checkpoint
    shutil.rmtree(run / "checkpoints" / "000004")
    (run / "checkpoints" / "last").unlink()
    (run / "checkpoints" / "last").symlink_to("000002")
    resumed = [*TRAIN, "--data", str(demos), "--batch-size", "4", "--out", str(run), "--resume"]
    assert main(resumed) == 0
    assert torch.allclose(torch.tensor(_curve(run)), torch.tensor(_curve(two_processes)),
                          rtol=1e-5, atol=1e-6)  # fmt: skip
    assert _close(_weights(two_processes), _weights(run))
    # another global batch is refused: the data order would differ
    again = [*TRAIN, "--data", str(demos), "--batch-size", "2", "--out", str(run), "--resume"]
    assert main(again) == 2
    assert "global batch of 2 x 1 process(es)" in capsys.readouterr().err
