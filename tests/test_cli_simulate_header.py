"""simulate's one-line header: a system without a disturbance input is not said to run 'over road zero',
and the event count is broken down by kind (a count alone does not say whether the loop saturated)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from flatmpc.cli import main

MODELS = Path(__file__).with_name("natural_models")


def _header(out: str, model: str) -> str:
    (line,) = [ln for ln in out.splitlines() if ln.startswith(f"{model}: ")]
    return line


def test_no_disturbance_and_events_by_kind(capfd: pytest.CaptureFixture[str]) -> None:
    """The tests' CSTR with its coolant limited to 299..301 K: DF-FF saturates while the planned step runs."""
    assert main(["simulate", "--model", str(MODELS / "cstr.py"), "--controller", "dfff",
                 "--limit", "Tc=299:301", "--duration", "30"]) == 0
    line = _header(capfd.readouterr().out, "cstr")
    assert "(no disturbance input)" in line and "over road" not in line, line
    n, kinds = re.search(r"events (\d+) \(([^)]*)\)", line).groups()
    counts = dict(re.findall(r"([a-z_]+) (\d+)", kinds))
    assert int(counts["saturated"]) > 0 and sum(map(int, counts.values())) == int(n), line


def test_a_disturbed_model_still_names_its_road(capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--model", "quarter_car", "--controller", "passive", "--duration", "0.1"]) == 0
    line = _header(capfd.readouterr().out, "quarter_car")
    assert "over road 'paper'" in line and line.endswith("events 0"), line
