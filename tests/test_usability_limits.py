"""Tester's defects C and D: plans checked against the physical limits, unreachable setpoints warned.

On the tests' own model file ``usability_model.py`` (input limits 0..1 m/s inside the
verification range -2..4 m/s; a level h needs u_ref = 0.5 sqrt(h), so h > 4 m cannot be held).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from flatmpc.cli import main
from flatmpc.errors import ConfigurationError
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import load_model
from flatmpc.references import plan_point_to_point

MODEL = str(Path(__file__).with_name("usability_model.py"))


@pytest.fixture(scope="module")
def maps():
    return derive_flatness(load_model(MODEL).system)


def test_check_uses_the_declared_limits_then_the_range(maps):
    # 1 m -> 3 m in 4 s: u peaks above the 1 m/s limit but inside the -2..4 m/s range
    plan = plan_point_to_point(maps, {"y1": 1.0, "y2": 1.0}, {"y1": 3.0, "y2": 1.0}, T=4.0)
    _, U = plan.state_input([plan.t_start + k * 0.01 for k in range(401)])
    assert 1.0 < U[:, 0].max() < 4.0
    found = {v.signal: v for v in plan.check()}
    assert set(found) == {"u1"} and (found["u1"].lo, found["u1"].hi) == (0.0, 1.0)
    assert found["u1"].source == "limit" and "[limit]" in str(found["u1"])
    # a scenario's limit overrides the declared one; explicit limits are checked alone
    sc = load_model(MODEL).scenario
    assert plan.check(scenario=replace(sc, limits={"u1": (0.0, 3.9)})) == []
    assert plan.check({"u2": (0.0, 1.0)}) == []
    with pytest.raises(ConfigurationError, match="NaN"):
        plan.check({"u1": (math.nan, 5.0)})


def test_plan_cli_reports_the_limit_and_takes_limit(capsys):
    args = ["plan", MODEL, "--from", "y1=1", "--from", "y2=1", "--to", "y1=3", "--to", "y2=1", "--T", "4"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "input u1 leaves [0, 1] m/s" in out and "[limit]" in out and "limits [0, 1]" in out
    assert main([*args, "--limit", "u1=0:3.9"]) == 0
    assert "stays inside" in capsys.readouterr().out
    assert main([*args, "--limit", "nope=0:1"]) == 2


def test_an_unreachable_setpoint_is_warned_in_the_result_and_the_cli(capsys):
    from flatmpc.experiment import Experiment
    from flatmpc.references import Setpoint, reference_limit_warnings

    exp = Experiment.from_model(MODEL, duration=1.0)
    high = Setpoint({"y1": 5.0, "y2": 1.0})  # u1_ref = 0.5 sqrt(5) = 1.118 m/s > 1 m/s
    msgs = reference_limit_warnings(high, exp.maps, exp.limits, t_end=1.0)
    assert len(msgs) == 1 and "input u1 = 1.118 m/s" in msgs[0] and "[0, 1] m/s" in msgs[0]
    assert reference_limit_warnings(Setpoint({"y1": 3.9, "y2": 1.0}), exp.maps, exp.limits) == []
    r = exp.run("mpc-df", reference=high)
    assert [e.kind for e in r.events if e.kind == "reference_limits"] == ["reference_limits"]
    assert not [e for e in exp.run("mpc-df", reference=Setpoint({"y1": 2.0, "y2": 1.0})).events
                if e.kind == "reference_limits"]
    # a step later in the run is checked at its value; one line per signal in the CLI
    assert main(["simulate", "--model", MODEL, "--controller", "dfff", "--setpoint", "y1=1",
                 "--setpoint", "y2=1@0,4.5@0.5", "--duration", "1"]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]  # on stderr
    assert len(lines) == 1 and "input u2 = 1.061 m/s at t = 0.5 s" in lines[0]


def test_compare_prints_the_unreachable_setpoint_warning_once(capsys):
    assert main(["compare", "--model", MODEL, "--controllers", "mpc-df,dfff", "--duration", "0.5",
                 "--setpoint", "y1=5", "--setpoint", "y2=1"]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]  # on stderr
    assert len(lines) == 1 and "input u1 = 1.118 m/s" in lines[0]


def test_a_setpoint_that_needs_a_limited_quantity_beyond_its_limit_is_warned_about() -> None:
    """The quarter car held at L = 10 kg m needs 46 mm of suspension travel: against a 3 mm travel limit
    the warning names the quantity, its value and the limit; inside the limit, no warning."""
    from flatmpc.experiment import Experiment
    from flatmpc.references import Setpoint, reference_limit_warnings

    exp = Experiment.from_model("quarter_car", limits={"suspension_deflection": (-0.003, 0.003)})
    (msg,) = reference_limit_warnings(Setpoint({"L": 10.0}), exp.maps, exp.limits, t_end=1.0)
    assert "quantity suspension_deflection = 0.04614 m" in msg and "[-0.003, 0.003] m" in msg, msg
    assert reference_limit_warnings(Setpoint({"L": 0.5}), exp.maps, exp.limits, t_end=1.0) == []


def test_the_warning_says_from_when_a_reference_is_outside_its_limit() -> None:
    """The tests' CSTR held at 0.5 mol/L needs a coolant temperature; limited below it, the held start is
    already out of reach, and a later step to 0.4 mol/L (hotter, less coolant) needs the most: the one line
    names the worst value and time and that the reference leaves the limit from t = 0."""
    from flatmpc.experiment import Experiment
    from flatmpc.references import Setpoint, reference_limit_warnings

    exp = Experiment.from_model(str(Path(__file__).with_name("natural_models") / "cstr.py"), duration=30.0)
    _, u_ref = Setpoint({"conc": 0.5}).bind(exp.maps).state_input(0.0)
    lo = float(u_ref[0]) + 2.0  # the held start needs 2 K less coolant than allowed
    lim = Experiment.from_model(str(Path(__file__).with_name("natural_models") / "cstr.py"), duration=30.0,
                                limits={"Tc": (lo, 350.0)}).limits
    steps = Setpoint({"conc": [(0.0, 0.5), (10.0, 0.4)]})
    (msg,) = reference_limit_warnings(steps, exp.maps, lim, t_end=30.0)
    assert "at t = 10 s" in msg and "(outside it from t = 0 s)" in msg, msg
    (held,) = reference_limit_warnings(Setpoint({"conc": 0.5}), exp.maps, lim, t_end=30.0)
    assert "outside it from" not in held, held  # worst and first coincide: said once


def test_a_reference_the_cost_does_not_weigh_is_warned(capsys):
    """The quarter car's highway_bump weighs quantities only (Q = 0): MPC-DF and NMPC do not follow a setpoint there,
    DF-FF (no cost) does; the first two are warned."""
    from flatmpc.experiment import Experiment
    from flatmpc.references import Setpoint

    exp = Experiment.from_model("quarter_car", scenario="highway_bump", duration=0.05)
    ref = Setpoint({"L": 0.5})
    for name, warned in (("mpc-df", True), ("dfff", False)):
        r = exp.run(name, reference=ref)
        assert [e.kind for e in r.events if e.kind == "reference_unweighted"] == (["reference_unweighted"] if warned
                                                                                 else [])
    assert not [e for e in exp.run("mpc-df").events if e.kind == "reference_unweighted"]  # no reference: nothing
