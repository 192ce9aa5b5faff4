"""``compare`` with a ``--road`` other than the scenario's and no ``--duration`` runs the road's natural
length and says so; progress lines count the controllers and give the time left."""

from __future__ import annotations

import pytest

from flatmpc.compare import compare
from flatmpc.roads import make_road
from flatmpc.roads.length import SETTLE_S, natural_duration


def test_natural_duration_of_the_roads() -> None:
    assert natural_duration(make_road("paper")) == pytest.approx(14.0)  # the paper's own duration
    bump = make_road("bump")
    assert natural_duration(bump) == pytest.approx(bump.support[1] + SETTLE_S)
    assert natural_duration(make_road("zero")) is None


def test_paper_road_on_the_engineering_scenario_runs_its_length() -> None:
    lines: list[str] = []
    res = compare("quarter_car", ["passive", "dfff"], "paper", progress=lines.append)
    assert res.duration == pytest.approx(14.0)  # highway_bump's own 1 s never reaches the bump at 3.5 s
    assert any("natural length of road 'paper'" in h and "1 s" in h for h in res.header)
    assert lines[0] == "  [1/2] passive: building, then 2800 steps ..."
    assert lines[1].startswith("  [1/2] passive: built")
    assert lines[2].startswith("  [2/2] dfff: building") and lines[3].startswith("  [2/2] dfff: built")
    short = compare("quarter_car", ["passive"], "paper", duration=2.0)  # an explicit duration wins, silently
    assert short.duration == pytest.approx(2.0) and not any("natural length" in h for h in short.header)


def test_a_road_without_a_length_keeps_the_scenario_duration_and_says_so() -> None:
    res = compare("quarter_car", ["passive"], "zero")
    assert res.duration == pytest.approx(1.0)
    assert any("has no natural length" in h for h in res.header)
    own = compare("quarter_car", ["passive"], "bump")  # highway_bump's own road: its own duration
    assert own.duration == pytest.approx(1.0) and not any("duration" in h for h in own.header[3:])


def test_simulate_with_another_road_runs_its_length_and_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    from flatmpc.cli import main

    assert main(["simulate", "--scenario", "highway_bump", "--controller", "passive", "--road", "paper"]) == 0
    out = capsys.readouterr().out
    assert "note: duration 14 s: the natural length of road 'paper'" in out and "14 s (2800 steps" in out
    assert main(["simulate", "--scenario", "highway_bump", "--controller", "passive", "--road", "paper",
                 "--duration", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "natural length" not in out and "0.5 s (100 steps" in out
