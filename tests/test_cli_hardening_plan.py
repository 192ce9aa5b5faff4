"""Optimal plans under limits: the "no plan over T" verdict, the shortest T its message names and the
minimum-time search agree (tests/natural_models/cstr.py, the coolant limited to [285, 305] K).

* the duration the message names plans when given back to ``plan_optimal`` (and to ``flatmpc plan``);
* it is the minimum-time search's shortest T under the same end conditions (within its bracket);
* the default collocation grid holds every B-spline break (where v^(r) kinks and the input peaks);
* a back-off a dense check added that makes the NLP infeasible is dropped instead of refusing T.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.cli import main
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import load_model
from flatmpc.references import PlanInfeasibleError, plan_minimum_time, plan_optimal
from flatmpc.references.basis import Basis
from flatmpc.references.optimal import PlanSetup, default_intervals, solve_optimal

CSTR = Path(__file__).with_name("natural_models") / "cstr.py"
LIMITS = {"Tc": (285.0, 305.0)}
START, END = {"conc": 0.5}, {"conc": 0.4}


@pytest.fixture(scope="module")
def maps():
    return derive_flatness(load_model(str(CSTR)).system)


@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_the_shortest_T_the_refusal_names_plans_and_is_the_minimum_time(maps):
    with pytest.raises(PlanInfeasibleError) as info:
        plan_optimal(maps, START, END, T=25.0, limits=LIMITS)
    exc = info.value
    assert exc.limit == "Tc" and exc.T_min is not None and exc.T_min > 25.0
    assert f"T = {exc.T_min:.4g} s" in str(exc) and "free_end_inputs=True" in str(exc)
    plan = plan_optimal(maps, START, END, T=exc.T_min, limits=LIMITS)  # the named T plans, densely checked
    assert plan.check() == []
    tmin = plan_minimum_time(maps, START, END, free_end_inputs=False, limits=LIMITS)
    assert tmin.report.T_infeasible < exc.T_min <= tmin.report.T * 1.005
    # a refusal closer to it names the same duration (one search, not a bracket from each T asked)
    with pytest.raises(PlanInfeasibleError) as again:
        plan_optimal(maps, START, END, T=0.995 * tmin.report.T_infeasible, limits=LIMITS)
    assert again.value.T_min == pytest.approx(exc.T_min, rel=2e-3)


def test_the_default_grid_collocates_every_break():
    for n in (8, 13, 20, 33):
        b = Basis.make("bspline", n, 3)
        m = default_intervals(b)
        assert m >= 40
        for k in (1, 2, 4):  # the first grid and the refined ones
            grid = np.linspace(0.0, 1.0, k * m + 1)
            assert np.all(np.min(np.abs(grid[:, None] - b.breaks[None, :]), axis=0) < 1e-12)


def test_a_backoff_that_makes_the_plan_infeasible_is_dropped(maps):
    setup = PlanSetup.make(maps, START, END, 0.0, after="hold", start_input=None, end_input=None, cost=None,
                           scenario=None, limits=LIMITS, basis="bspline", n_coefficients=20, degree=None,
                           n_intervals=None, p=None, dbar=None, box=None, where="test")
    setup.backoff["Tc"] = 0.6  # 60 % of the coolant's width off both ends: nothing is feasible
    assert not setup.solve(60.0, "feasibility").feasible
    plan = solve_optimal(setup, 60.0, "test")
    assert plan.check() == [] and plan.t_end == pytest.approx(60.0)
    # the 60 % back-off is gone, the grid refined instead (a dense check may add a small one again)
    assert setup.backoff.get("Tc", 0.0) < 0.01 and setup.n_intervals >= 2 * setup.base_intervals


@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_plan_cli_names_a_T_that_plans_and_the_end_input_flag(capsys):
    common = ["plan", str(CSTR), "--from", "conc=0.5", "--to", "conc=0.4", "--optimal", "--cost", "effort",
              "--limit", "Tc=285:305"]
    assert main([*common, "--T", "25"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--free-end-inputs" in err
    named = err.split("The shortest feasible duration is T = ")[1].split(" s")[0]
    assert main([*common, "--T", named]) == 0
    assert "stays inside every state's, input's and quantity's limits" in capsys.readouterr().out
    # letting the coolant step at the ends plans faster than the continuous-input shortest
    assert main([*common, "--T", f"{0.97 * float(named):.4g}", "--free-end-inputs"]) == 0


def test_several_names_in_one_option_are_told_to_repeat_it(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["plan", "two_tank", "--from", "h2=10,h1=3", "--to", "h2=15", "--T", "100"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "repeat the option, one NAME=VALUE each (e.g. --from y1=0 --from y2=1)" in err
