"""A minimum-time search says what each duration gave in words, and its verdict agrees with what it said.

A cart with quadratic drag and a lagged force, its command limited: from rest to 20 m/s. The
search's lines said "none found (Solve_Succeeded)" for a converged solve whose plan left the force
limit, and after the dense check sent the search again on a finer grid (unannounced) the verdict's
T_min was longer than durations the lines before had found a plan at. A refusal of
``plan_minimum_time`` (an end point outside the verification box, or not at rest) was prefixed
``plan_point_to_point:`` or ``plan:``.
"""

from __future__ import annotations

import re
from pathlib import Path

import casadi as ca
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.errors import ConfigurationError
from flatmpc.flatness import derive_flatness
from flatmpc.references import plan_minimum_time

_MODEL = '''
import casadi as ca
from flatmpc import FlatSystem, Parameter, Signal


def build():
    v, F, Fc = (ca.SX.sym(n) for n in ("v", "F", "F_cmd"))
    m, k, tau = (ca.SX.sym(n) for n in ("m", "k", "tau"))
    return FlatSystem(
        name="lag_cart",
        states=[Signal(v, "m/s", "speed", (-2.0, 40.0)), Signal(F, "N", "force", (-8000.0, 4000.0))],
        inputs=[Signal(Fc, "N", "commanded force", (-8000.0, 4000.0), limits=(-6000.0, 2500.0))],
        parameters=[Parameter(m, 1200.0, "kg", positive=True), Parameter(k, 0.4, "kg/m", positive=True),
                    Parameter(tau, 0.3, "s", positive=True)],
        dynamics=[(F - k * v * v) / m, (Fc - F) / tau],
        flat_output=[v],
        output_names=["speed"],
    )
'''

_STATUS = re.compile(r"\b[A-Z][a-z]+(?:_[A-Z][a-z]+)+\b")  # an IPOPT status name (Solve_Succeeded, ...)
_TRIED = re.compile(r"^T = ([0-9.e+-]+) s: (.*)$")


def _cart() -> FlatSystem:
    space: dict = {"ca": ca, "FlatSystem": FlatSystem, "Parameter": Parameter, "Signal": Signal}
    exec(_MODEL, space)  # the same model the command line reads from a file
    return space["build"]()


@pytest.fixture(scope="module")
def maps():
    return derive_flatness(_cart())


@pytest.fixture(scope="module")
def searched(maps):
    lines: list[str] = []
    plan = plan_minimum_time(maps, {"speed": 0.0}, {"speed": 20.0}, progress=lines.append)
    return plan, lines


def test_every_line_says_in_words_what_the_duration_gave(searched) -> None:
    _, lines = searched
    assert lines
    for line in lines:
        assert not _STATUS.search(line), line
        m = _TRIED.match(line)
        if m is None:  # the dense check sends the search again: it says why
            assert line.startswith("the plan at T = ") and "searching again" in line, line
            continue
        assert m.group(2).startswith(("a plan within every limit", "no plan within the limits: ",
                                      "no plan found: ")), line
    converged = [ln for ln in lines if "the solve converged" in ln]
    assert converged, lines
    assert all(re.search(r"leaves F_cmd \[-6000, 2500\] N by [0-9.e-]+ N", ln) for ln in converged), converged


def test_the_verdict_agrees_with_the_lines(searched) -> None:
    plan, lines = searched
    rep = plan.report
    assert rep is not None and rep.T_infeasible is not None and plan.check() == []
    again = max((k for k, ln in enumerate(lines) if "searching again" in ln), default=-1)
    tried = [(k, float(m.group(1)), m.group(2).startswith("a plan"))
             for k, m in ((k, _TRIED.match(ln)) for k, ln in enumerate(lines)) if m]
    last = [(T, good) for k, T, good in tried if k > again]
    # T_min is a duration the last search (on the grid the verdict comes from) found a plan at, its shortest
    assert any(good and T == pytest.approx(rep.T, rel=1e-5) for T, good in last), (rep, lines)
    assert all(T >= rep.T * (1 - 1e-5) for T, good in last if good), (rep, lines)
    # the infeasible end was said to have no plan, and no duration above T_min was
    assert any(not good and T == pytest.approx(rep.T_infeasible, rel=1e-5) for _, T, good in tried), (rep, lines)
    assert all(T < rep.T for _, T, good in tried if not good), (rep, lines)
    # a plan found below T_min was refused by the dense check afterwards, and the log says so
    below = [k for k, T, good in tried if good and T < rep.T * (1 - 1e-9)]
    assert below and all(k < again for k in below), (rep, lines)
    if again >= 0:
        assert "one found infeasible above stays so" in lines[again]


def test_a_refusal_names_plan_minimum_time(maps) -> None:
    with pytest.raises(ConfigurationError, match=r"^plan_minimum_time: end \(speed=50, speed_d1=0\) maps to v = 50 "
                       r"m/s, outside the verification box"):
        plan_minimum_time(maps, {"speed": 0.0}, {"speed": 50.0})
    with pytest.raises(ConfigurationError, match=r"^plan_minimum_time: the start point is not at rest"):
        plan_minimum_time(maps, {"v": 1.0, "F": 0.0}, {"speed": 20.0})


def test_the_command_line_refusal_names_plan_minimum_time(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    from flatmpc.cli import main

    model = tmp_path / "lag_cart.py"
    model.write_text(_MODEL)
    rc = main(["plan", str(model), "--from", "speed=0", "--to", "speed=50", "--min-time"])
    err = capfd.readouterr().err
    assert rc == 2
    assert "error: plan_minimum_time: end (speed=50, speed_d1=0)" in err and "plan_point_to_point" not in err, err
