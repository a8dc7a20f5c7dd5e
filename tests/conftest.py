import os

# keep torch/numpy from oversubscribing the 2 CI cores
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _deploy_latch_state_in_tmp(tmp_path, monkeypatch):
    """Latched deploy stops (``fdvla_gym.deploy.latch``) persist to a per-test file, never to
    the user's state dir (nor read from it: a latch left there must not fail a test)."""
    monkeypatch.setenv("FDVLA_GYM_DEPLOY_STATE", str(tmp_path / "deploy-latch.json"))


@pytest.fixture(scope="session")
def smoke_benchmark(tmp_path_factory):
    """The smoke benchmark, run once per session: (output dir, summary of the first run)."""
    from fdvla_gym.benchmark import run_benchmark

    out = tmp_path_factory.mktemp("benchmark") / "results"
    summary = run_benchmark("smoke", out, progress=False)
    return out, summary
