"""A sweep row whose controller did not choose the applied input on many steps is ``fell_back``, not
``completed`` (flatmpc/sweep/task.py): the same rule as ``flatmpc simulate``'s exit 1 (more than 10 % of
the steps fell back or had their input replaced), the line in ``message``, and every row's
``fallback_steps`` / ``replaced_input_steps``.

Our own propeller carriage at rest (thrust kT n|n|: the decoupling vanishes at n = 0) without a torque
limit: MPC-DF and DF-FF have no safe input that moves it (test_singular_start_escape.py) and replace
their input; with the limit both leave the start on 1-2 replaced steps of 20 and complete.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from flatmpc.cli import main

_MODEL = '''
import casadi as ca
from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal

def build():
    x, v, n, tau = (ca.SX.sym(s) for s in ("x", "v", "n", "tau"))
    m, kT, Fc, vs, J, kQ = (ca.SX.sym(s) for s in ("m", "kT", "Fc", "vs", "J", "kQ"))
    return FlatSystem(
        name="prop_carriage",
        states=[Signal(x, "m", "position", (-5.0, 15.0)), Signal(v, "m/s", "speed", (-3.0, 3.0)),
                Signal(n, "rev/s", "propeller speed", (-60.0, 60.0))],
        inputs=[Signal(tau, "N m", "motor torque", (-5.0, 5.0)LIMITS)],
        parameters=[Parameter(m, 50.0, "kg"), Parameter(kT, 0.05, "N s^2"), Parameter(Fc, 5.0, "N"),
                    Parameter(vs, 0.05, "m/s"), Parameter(J, 0.01, "kg m^2"), Parameter(kQ, 0.002, "N m s^2")],
        dynamics=[v, (kT * n * ca.fabs(n) - Fc * ca.tanh(v / vs)) / m, (tau - kQ * n * ca.fabs(n)) / J],
        flat_output=[x],
        output_names=["pos"],
    )

def scenario():
    from flatmpc.references import Setpoint
    return Scenario(cost=CostWeights(Q={"x": 10.0, "v": 1.0, "n": 1e-3}, R=1.0), Ts=0.05, Np=10,
                    duration=1.0, x0={"x": 0.0, "v": 0.0, "n": 0.0}, road="zero",
                    reference=Setpoint({"pos": 5.0}))
'''


@pytest.mark.parametrize(("limits", "outcome"), [("", "fell_back"), (", limits=(-2.0, 2.0)", "completed")])
def test_rows_that_replaced_their_input_are_fell_back(tmp_path: Path, limits: str, outcome: str) -> None:
    model = tmp_path / "prop_carriage.py"
    model.write_text(_MODEL.replace("LIMITS", limits))
    spec = tmp_path / "sweep.toml"
    spec.write_text(f'model = "{model}"\ncontrollers = ["mpc-df", "dfff"]\n[sampling]\nmethod = "grid"\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--serial", "--no-progress"]) == 0
    t = pd.read_csv(out / "results.csv").set_index("controller")
    assert set(t["outcome"]) == {outcome}, t[["outcome", "message"]]
    if outcome == "fell_back":
        assert t.loc["mpc-df", "fallback_steps"] + t.loc["mpc-df", "replaced_input_steps"] >= 10
        assert "the closed loop is not the controller's" in t.loc["mpc-df", "message"]
        assert "the applied input was not the controller's own" in t.loc["dfff", "message"]
    else:
        assert t["replaced_input_steps"].max() <= 2 and t["message"].isna().all()
