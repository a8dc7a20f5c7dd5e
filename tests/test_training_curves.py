"""benchmarks/training_curves.py reads a run's train_log.csv and says how far its loss fell."""

from pathlib import Path

import pytest
from _scripts import load_script


@pytest.fixture(scope="module")
def curves():
    return load_script("benchmarks/training_curves.py")


def _write_log(path: Path, columns: dict[str, list[float]]) -> None:
    path.parent.mkdir(parents=True)
    names = list(columns)
    lines = [",".join(names)] + [",".join(str(v) for v in row) for row in zip(*columns.values())]
    path.write_text("\n".join(lines) + "\n")


def test_first_and_last_tenth_of_an_fdm_run(curves, tmp_path):
    steps = list(range(10, 210, 10))  # 20 rows: the first and last tenth are 2 rows each
    flow = [1.0, 3.0] + [0.5] * 16 + [0.2, 0.4]
    _write_log(tmp_path / "checkpoints" / "fdvla" / "InsertPlug" / "seed1" / "train_log.csv",
               {"step": steps, "loss_flow": flow, "loss": [9.0] * 20,
                "loss_dist": [0.5] * 18 + [0.25, 0.25], "target_var": [1.0] * 20,
                "elapsed_s": [float(s) for s in steps]})  # fmt: skip
    (row,) = curves.collect(tmp_path)
    assert (row["agent"], row["task"], row["seed"], row["steps"]) == ("fdvla", "InsertPlug", 1, 200)
    # the action loss, not the total with the distillation terms (9.0)
    assert row["loss_first"] == pytest.approx(2.0) and row["loss_last"] == pytest.approx(0.3)
    assert row["loss_ratio"] == pytest.approx(0.15)
    assert row["fdm_explained"] == pytest.approx(0.75)
    assert row["train_s"] == 200.0


def test_a_run_without_fdm_has_no_explained_share(curves, tmp_path):
    _write_log(tmp_path / "checkpoints" / "dp3" / "PressButton" / "seed0" / "train_log.csv",
               {"step": [10, 20], "loss": [0.4, 0.1], "elapsed_s": [1.0, 2.0]})  # fmt: skip
    (row,) = curves.collect(tmp_path)
    assert row["loss_first"] == 0.4 and row["loss_last"] == 0.1
    assert "fdm_explained" not in row
