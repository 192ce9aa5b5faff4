"""Reading the numeric table of a result CSV cell by cell, so that a damaged cell is named.

Call contract
-------------
``read_numeric_csv(path, columns, optional_last) -> ndarray (rows, len(columns))`` reads the
rows after the header line. Every cell must be a finite number, except the cells of the
columns in ``optional_last`` in the last row, which must be empty (read as nan there: the
per-step columns of a result have no value at t_N). Anything else (a non-numeric, non-finite,
missing or extra cell, an empty cell elsewhere) raises :class:`~flatmpc.errors.FileError`
naming the line and the column.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from flatmpc.errors import FileError

__all__ = ["read_numeric_csv"]


def _damaged(path: Path, line: int, what: str) -> FileError:
    return FileError(f"{path}: line {line}: {what}; the file is damaged or was edited. Write it again with "
                     "SimulationResult.save.")


def read_numeric_csv(path: Path, columns: Sequence[str], optional_last: Sequence[str] = ()) -> np.ndarray:
    """The numeric table below the header of ``path`` (module docstring)."""
    with open(path, newline="") as fh:
        lines = list(csv.reader(fh))[1:]
    while lines and not lines[-1]:  # a trailing blank line
        lines.pop()
    width = len(columns)
    optional = {columns.index(c) for c in optional_last}
    table = np.empty((len(lines), width))
    for r, cells in enumerate(lines):
        line = r + 2  # 1-based, after the header
        if len(cells) != width:
            raise _damaged(path, line, f"expected {width} cells, received {len(cells)}")
        last = r == len(lines) - 1
        for c, cell in enumerate(cells):
            text = cell.strip()
            if last and c in optional:
                if text:
                    raise _damaged(path, line, f"column {columns[c]!r} must be empty in the last row (no step after "
                                   f"the last sample), received {cell!r}")
                table[r, c] = math.nan
                continue
            try:
                value = float(text)
            except ValueError:
                value = math.nan
                ok = False
            else:
                ok = math.isfinite(value)
            if not ok:
                raise _damaged(path, line, f"column {columns[c]!r} holds {cell!r}, expected a finite number")
            table[r, c] = value
    return table
