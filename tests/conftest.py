import os

# keep torch/numpy from oversubscribing the 2 CI cores
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def smoke_benchmark(tmp_path_factory):
    """The smoke benchmark, run once per session: (output dir, summary of the first run)."""
    from fdvla_gym.benchmark import run_benchmark

    out = tmp_path_factory.mktemp("benchmark") / "results"
    summary = run_benchmark("smoke", out, progress=False)
    return out, summary
