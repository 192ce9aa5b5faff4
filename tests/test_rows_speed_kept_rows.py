"""The C step with rows forms DAQP's M for the new actuator rows only (templates/flatmpc_softqp.c,
``flatmpc_softqp_solve_rows``): the same solves bit for bit as forming all of M at every solve. And it decides a QP
without DAQP when its unconstrained minimizer is inside every bound (templates/flatmpc_force_qp.c, ``fqp_unc``):
the QP's unique solution (no constraint active, a soft row inside its bounds needs no slack), DAQP's updates it
skipped (a new Hessian, new state rows) made at its next call: the closed loop of DAQP at every solve.

The state rows' part of M changes only with a new prediction (and once more after it: DAQP forms M with
the new factor of H before it normalizes it, and again after); every other solve re-forms the actuator
rows' part alone, with DAQP's own sums. Closed loops with re-condensing steps, re-linearized solves and
binding limits on the quarter car (Np 20, an even number of variables), our own drag cart (Np 15: an odd
one, and a last block of rows that DAQP pads) and our own stroke actuator with a hard stroke row.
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


CASES = [
    ("quarter_car", "highway_bump", {}),
    (str(HERE / "models_rows" / "drag_cart.py"), None, {}),
    (str(HERE / "natural_models" / "stroke_actuator.py"), None, HARD_STROKE),
]


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), CASES)
def test_kept_rows_give_the_solves_of_the_whole_m(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    kept = exp.make_controller("mpc-df", engine="c", **opts)
    whole = exp.make_controller("mpc-df", engine="c", **opts)
    whole._engine.k.keep_rows(False)
    rk, rw = exp.run(kept), exp.run(whole)
    assert np.array_equal(rk.u, rw.u)
    assert kept.n_qp == whole.n_qp > len(rk.u) > 100  # re-linearized solves among them
    assert kept.n_hold_updates == whole.n_hold_updates > 0
    assert np.sum(np.abs(rk.u) >= kept.u_max - 1e-6) >= 2  # the input limits bind


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), CASES)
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
