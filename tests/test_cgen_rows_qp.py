"""MPC-DF's QP with soft rows in C (flatmpc.cgen.rows_qp.CompiledSoftQP) against the Python step's solve.

Every ``solve`` of the controller's QP backend (SoftRowsQP over the daqp wheel) during a closed loop
is repeated on the C solver (built from the controller's constructed QP, soft mask and penalty)
with the same data and its own working set; the plans must agree to
1e-9 relative at every solve, with the same success. Systems: the quarter car's highway_bump
(linear state map, soft travel rows, actuator rows), the tests' tanh motor (nonlinear state map: the
soft rows rescaled and their penalty changed per step) and the half car (MIMO, two soft travel rows
and two actuators per stage).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.rows_qp import CompiledSoftQP
from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

MODELS = Path(__file__).with_name("natural_models")

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


class _Twin:
    """The controller's QP backend with the C solver run on every call (the backend's result returned),
    the C one built from the controller's constructed QP, soft mask and penalty."""

    def __init__(self, qp, c) -> None:  # a SoftRowsQP and its MPCDFController
        self.qp = qp
        p, s = c._qp_problem0, c.options.qp_settings()
        self.c = CompiledSoftQP(p.n, p.m, c.rows.layout.soft_mask, p.lb, p.ub, *c._soft_weights(), p.H, p.g, p.A,
                                p.l, p.u,
                                s.eps_abs, s.max_iter)
        self.worst, self.solves, self.failed = 0.0, 0, 0

    def __getattr__(self, name: str):  # everything else is the backend's
        return getattr(self.qp, name)

    def set_penalty(self, linear: np.ndarray, quadratic: np.ndarray) -> None:
        self.qp.set_penalty(linear, quadratic)
        self.c.penalty(linear, quadratic)

    def reset_warm_start(self) -> None:
        self.qp.reset_warm_start()
        self.c.cold()

    def solve(self, g=None, *, x0=None, A=None, l=None, u=None, H=None):
        res = self.qp.solve(g, x0=x0, A=A, l=l, u=u, H=H)
        flag, _ = self.c.solve(g, H=H, A=A, l=l, u=u)
        self.solves += 1
        assert (flag in (1, 2)) == res.ok, (flag, res.status)
        if res.ok:
            err = float(np.max(np.abs(self.c.x - res.x)) / (1.0 + np.max(np.abs(res.x))))
            self.worst = max(self.worst, err)
        else:
            self.failed += 1
        return res


def twin_qp(c) -> list[_Twin]:  # an MPCDFController
    """Every QP backend the controller builds (construction, reset) replaced by its twin."""
    twins = [_Twin(c.qp, c)]
    c.qp = twins[0]
    make = c._make_qp

    def make_twin() -> None:
        make()
        twins.append(_Twin(c.qp, c))
        c.qp = twins[-1]

    c._make_qp = make_twin
    return twins


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), [  # the rows' twin (test_cgen_force_qp.py) covers these too
    pytest.param("quarter_car", "highway_bump", {}, marks=pytest.mark.slow),
    pytest.param(str(MODELS / "tanh_motor.py"), "speed_limit", {}, marks=pytest.mark.slow),
    pytest.param("half_car", None, {"Np": 10}, marks=pytest.mark.slow),
])
def test_the_c_qp_equals_the_python_solve_along_a_closed_loop(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    c = exp.make_controller("mpc-df", engine="python", **opts)
    assert type(c.qp).__name__ == "SoftRowsQP" and c.qp.name == "daqp"
    twins = twin_qp(c)
    exp.run(c)
    assert sum(t.solves for t in twins) >= 150
    worst = max(t.worst for t in twins)
    assert worst <= 1e-9, worst


@needs_cc
def test_a_soft_row_gives_way_where_a_hard_one_is_infeasible() -> None:
    """x in [-1, 1]: the soft row x >= 3 costs a slack of 2 (penalty q = 1, h = 1: x moves to where
    the marginal costs balance); the same row hard makes DAQP report infeasibility."""
    one = np.ones(1)
    A, l, u = np.ones((1, 1)), np.array([3.0]), np.array([np.inf])
    soft = CompiledSoftQP(1, 1, np.array([True]), -one, one, one, one, np.eye(1), np.zeros(1), A, l, u, 1e-9, 50)
    flag, _ = soft.solve(np.zeros(1))
    assert flag in (1, 2) and soft.x[0] == pytest.approx(1.0, abs=1e-12)  # the box binds, the slack takes the rest
    soft.penalty(np.full(1, 1e-3), np.full(1, 1e-3))
    flag, _ = soft.solve(np.zeros(1))
    assert flag in (1, 2) and abs(soft.x[0]) < 0.01  # a cheap slack: x stays near its own optimum
    hard = CompiledSoftQP(1, 1, np.array([False]), -one, one, np.zeros(0), np.zeros(0), np.eye(1), np.zeros(1),
                          A, l, u, 1e-9, 50)
    assert hard.solve(np.zeros(1))[0] < 0
    flag, _ = hard.solve(np.zeros(1), l=np.array([0.5]))  # only l changes: feasible again, from the same workspace
    assert flag == 1 and hard.x[0] == pytest.approx(0.5, abs=1e-12)
