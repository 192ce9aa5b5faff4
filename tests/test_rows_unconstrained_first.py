"""The C step with rows decides a QP without DAQP when its unconstrained minimizer is inside every bound
(templates/flatmpc_force_qp.c, ``fqp_unc``): the same closed loop as DAQP at every solve.

A strictly convex QP whose unconstrained minimizer -H^-1 g satisfies all bounds (the simple ones, the state rows,
soft ones too, and the actuator rows) by more than the primal tolerance has that point as its unique solution with
zero multipliers. DAQP's updates the shortcut skipped (a new Hessian, new state rows) are made at its next call.
Closed loops with re-condensing steps (new Hessians and state rows among the skipped solves), re-linearized solves
and binding limits: the quarter car's ``highway_bump``, our own drag cart and our own stroke actuator with a hard
stroke row.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df.options import StateConstraint
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent
needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled

HARD_STROKE = {"state_constraints": (StateConstraint({"y": 1.0}, lo=-0.031, hi=0.031, name="stroke"),)}


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), [
    ("quarter_car", "highway_bump", {}),
    (str(HERE / "models_rows" / "drag_cart.py"), None, {}),
    (str(HERE / "natural_models" / "stroke_actuator.py"), None, HARD_STROKE),
])
def test_unconstrained_first_gives_the_closed_loop_of_daqp(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    fast = exp.make_controller("mpc-df", engine="c", **opts)
    daqp = exp.make_controller("mpc-df", engine="c", **opts)
    daqp._engine.k.unconstrained_first(False)
    rf, rd = exp.run(fast), exp.run(daqp)
    scale = float(np.max(np.abs(rd.u)))
    assert np.max(np.abs(rf.u - rd.u)) <= 1e-11 * scale
    assert fast.n_qp == daqp.n_qp > len(rf.u) > 100  # re-linearized solves among them, counted alike
    assert fast.n_hold_updates == daqp.n_hold_updates > 0
    assert daqp._engine.k.unconstrained_solves == 0
    n_unc = fast._engine.k.unconstrained_solves
    assert 0 < n_unc < fast.n_qp  # both paths taken: some solves need DAQP (the limits bind)
    assert np.sum(np.abs(rf.u) >= fast.u_max - 1e-6) >= 2


def test_causal_tells_a_stage_that_reads_a_later_plan_entry() -> None:
    from flatmpc.controllers.mpc_df.c_engine_rows import causal

    W = np.tril(np.ones((3, 3)))  # three stages, nx = nu = 1
    assert causal(W, 1, 1)
    W[0, 2] = 1e-300
    assert not causal(W, 1, 1)
    assert causal(np.kron(np.tril(np.ones((3, 3))), np.ones((2, 1))), 2, 1)  # nx = 2
