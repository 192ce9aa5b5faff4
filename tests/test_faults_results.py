"""Fault injection, result files: a damaged cell of a result CSV is an error naming its line and column.

A result CSV holds finite numbers only (empty cells only in the last row's per-step columns),
so a cell that is not a finite number is damage, never a silent nan.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from faults_model import MODEL_SRC_NO_D, write_model

from flatmpc.errors import FileError
from flatmpc.experiment import Experiment
from flatmpc.simulation import SimulationResult


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> SimulationResult:
    exp = Experiment.from_model(write_model(tmp_path_factory.mktemp("model"), MODEL_SRC_NO_D), duration=0.1)
    return exp.run("passive")


def _damage(path: Path, line: int, column: str, text: str) -> None:
    rows = path.read_text().splitlines()
    header = rows[0].split(",")
    cells = rows[line - 1].split(",")
    cells[header.index(column)] = text
    rows[line - 1] = ",".join(cells)
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.parametrize(("line", "column", "text"), [(5, "w", "abc"), (3, "force", "1.0.2"), (4, "p", "nan"),
                                                      (6, "t", "inf"), (2, "u", ""), (4, "status", "x")])
def test_non_numeric_cell_names_line_and_column(result: SimulationResult, tmp_path: Path, line: int, column: str,
                                                text: str) -> None:
    path = result.save(tmp_path / "r.csv")
    _damage(path, line, column, text)
    with pytest.raises(FileError, match=rf"line {line}: column '{column}' holds '{text}', expected a finite number"):
        SimulationResult.load(path)


def test_filled_last_row_and_a_short_row_are_damage(result: SimulationResult, tmp_path: Path) -> None:
    path = result.save(tmp_path / "r.csv")
    n = len(path.read_text().splitlines())
    _damage(path, n, "u", "1.5")
    with pytest.raises(FileError, match=rf"line {n}: column 'u' must be empty"):
        SimulationResult.load(path)
    path = result.save(tmp_path / "s.csv")
    rows = path.read_text().splitlines()
    rows[3] = ",".join(rows[3].split(",")[:-1])
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(FileError, match=r"line 4: expected .* cells"):
        SimulationResult.load(path)


def test_intact_csv_still_round_trips(result: SimulationResult, tmp_path: Path) -> None:
    back = SimulationResult.load(result.save(tmp_path / "r.csv"))
    for name in ("t", "x", "u", "d", "q", "step_time", "status"):
        np.testing.assert_array_equal(getattr(back, name), getattr(result, name))
