"""What ``flatmpc reproduce`` prints: aligned progress rows, the expected non-completing run as a
finding in one sentence, and only folders that exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from flatmpc.cli import main


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    out_dir = tmp_path_factory.mktemp("rep") / "results"
    capture = pytest.MonkeyPatch()
    lines: list[str] = []
    capture.setattr("builtins.print", lambda *a, **k: lines.append(" ".join(str(x) for x in a)))
    try:
        assert main(["reproduce", "--duration", "2.0", "--out", str(out_dir)]) == 0
    finally:
        capture.undo()
    return "\n".join(lines), out_dir


def test_progress_rows_are_aligned(console: tuple[str, Path]) -> None:
    text, _ = console
    rows = [line for line in text.splitlines() if re.match(r"\[\s*\d+/\d+\]", line)]
    assert len(rows) == 14
    assert len({line.index(" steps ") for line in rows}) == 1, "\n".join(rows)


def test_the_expected_divergence_is_a_finding_in_one_sentence(console: tuple[str, Path]) -> None:
    text, _ = console
    assert "FAILED" not in text
    row = next(line for line in text.splitlines() if "wheel at rest" in line and "steps" in line and "MPC-DF" in line)
    # the divergence limit is 10x the state ranges: the chassis leaves it 0.56 s in
    assert row.endswith("did not complete at t = 0.560 s (a finding)"), row
    head = text.index("Findings: runs that do not complete, as expected")
    assert text.index("DivergenceError") > head  # the note comes first
    tail = text[head:]
    assert "Check the controller's gains" not in tail and "DivergenceError.result" not in tail


def test_only_the_published_folder_is_named(console: tuple[str, Path]) -> None:
    text, out_dir = console
    assert ".partial" not in text
    assert f"published report.md, results.json, 6 figures and 14 run logs in {out_dir}" in text
    assert "\nwrote 6 figures\n" in text  # made in the staging folder, which it does not name
    assert len(list(out_dir.glob("*.png"))) == 6
