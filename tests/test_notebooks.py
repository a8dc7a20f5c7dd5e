"""The notebooks run top to bottom (small settings) and are committed without outputs."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_notebooks_exist_without_outputs():
    assert [p.name for p in NOTEBOOKS] == [
        "01_quickstart.ipynb",
        "02_force_distillation.ipynb",
        "03_benchmark.ipynb",
    ]
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, (
                    f"{path.name} has committed outputs"
                )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, smoke_benchmark, monkeypatch, tmp_path):
    out, _ = smoke_benchmark
    monkeypatch.setenv("FDVLA_BENCHMARK_JSON", str(out / "benchmark.json"))
    monkeypatch.setenv("FDVLA_NOTEBOOK_IMAGE_SIZE", "48")
    monkeypatch.setenv("FDVLA_NOTEBOOK_EPISODES", "1")
    monkeypatch.setenv("FDVLA_NOTEBOOK_STEPS", "5")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
