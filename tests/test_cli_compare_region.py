"""``compare`` applies simulate's operating-region rule: a loop whose state leaves its range by more than the
range's width (without diverging) is a failure, exit 1 with one error line, the table and files kept.

An unstable lag of our own, x' = a x + u with a = 1/s from x = 0.5 m: the passive loop (u = 0) reaches
0.5 e^2 = 3.7 m in 2 s, beyond [-1, 1] m by more than its width; the LQR holds it.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from flatmpc.cli import main

LAG = '''
import casadi as ca

from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem, Parameter, Signal


def build():
    x, u, a = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("a")
    return FlatSystem(name="unstable_lag", states=[Signal(x, "m", "level", (-1.0, 1.0))],
                      inputs=[Signal(u, "m/s", "inflow", (-5.0, 5.0))], parameters=[Parameter(a, 1.0, "1/s", "rate")],
                      dynamics=[a * x + u], flat_output=[x], output_names=["y"])


def scenario():
    return Scenario(cost=CostWeights(Q={"x": 1.0}, R=0.1), Ts=0.05, Np=10, duration=2.0, x0={"x": 0.5})
'''


def test_a_loop_that_leaves_its_region_fails_compare_as_it_fails_simulate(tmp_path: Path,
                                                                         capfd: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "unstable_lag.py"
    model.write_text(LAG)
    assert main(["compare", "--model", str(model), "--controllers", "passive,lqr", "--out", str(tmp_path)]) == 1
    out, err = capfd.readouterr()
    assert "warning: passive: the closed loop left the operating region: x reached 3.6" in err, err
    assert "warning:" not in out  # every warning on stderr, the table on stdout
    errors = [ln for ln in err.splitlines() if ln.startswith("flatmpc compare: error:")]
    assert len(errors) == 1 and "passive left the operating region" in errors[0] and "lqr" not in errors[0], err
    assert list(tmp_path.glob("compare_*.csv"))  # the table is kept
    assert main(["simulate", "--model", str(model), "--controller", "passive"]) == 1  # the same rule
    assert main(["compare", "--model", str(model), "--controllers", "lqr"]) == 0
