"""benchmarks/side_by_side.py: rows on the same seeds, paired differences, one-line errors."""

import json
from pathlib import Path

import pytest
from _scripts import load_script


@pytest.fixture(scope="module")
def sbs():
    return load_script("benchmarks/side_by_side.py")


def _write(path: Path, wins: list[bool], **extra) -> str:
    path.write_text(json.dumps({"success_by_seed": {str(100 + i): w for i, w in enumerate(wins)},
                                **extra}))  # fmt: skip
    return str(path)


def test_identical_rows_differ_by_zero_and_a_dominating_row_excludes_zero(sbs, tmp_path, capsys):
    ref = _write(tmp_path / "ref.json", [True] * 10 + [False] * 30, protective_stops=3)
    same = _write(tmp_path / "same.json", [True] * 10 + [False] * 30)
    better = _write(tmp_path / "better.json", [True] * 30 + [False] * 10, trainable=180000,
                    samples_per_s=240.0)  # fmt: skip
    out = tmp_path / "table.json"
    assert sbs.main(["--ref", f"peer={ref}", f"same={same}", f"better={better}",
                     "--out", str(out)]) == 0  # fmt: skip
    rows = {r["label"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["same"]["paired"] == [0.0, 0.0, 0.0]  # every pair agrees
    diff, low, high = rows["better"]["paired"]
    assert diff == 50.0 and 0 < low <= diff <= high
    table = capsys.readouterr().out
    assert "| better | 0.180 M | 240 | 30/40" in table and "*" in table.splitlines()[-1]


def test_rows_on_other_seeds_are_a_one_line_error(sbs, tmp_path, capsys):
    ref = _write(tmp_path / "ref.json", [True, False])
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"success_by_seed": {"7": True, "8": False}}))
    assert sbs.main(["--ref", f"peer={ref}", f"other={other}"]) == 2
    assert "different seeds" in capsys.readouterr().err
    assert sbs.main(["--ref", f"peer={ref}", "no-equals-sign"]) == 2
