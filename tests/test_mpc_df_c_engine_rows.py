"""MPC-DF's step with QP rows in C (controllers/mpc_df/c_engine_rows.py, flatmpc/cgen/rows_step.py).

``engine="auto"`` runs the step with input limits and soft state limits in C on a linear state map
with the hold re-discretized along the plan; the Python step stays the reference: every closed-loop
input equals the Python step's to 1e-9 relative, with the same QP solves, re-discretizations and
fallbacks, on the quarter car's highway_bump, the half car (MIMO) and our own drag cart
(tests/models_rows/drag_cart.py: force and speed limits binding, a previewed gust).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.errors import ConfigurationError
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled  # the generated-C path (tests/conftest.py)


def _same_loop(exp: Experiment, **opts: object) -> tuple[object, object, float]:
    cp = exp.make_controller("mpc-df", engine="python", **opts)
    cc = exp.make_controller("mpc-df", engine="c", **opts)
    rp, rc = exp.run(cp), exp.run(cc)
    du = float(np.max(np.abs(rc.u - rp.u) / (1.0 + np.abs(rp.u))))
    return cp, cc, du


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), [
    ("quarter_car", "highway_bump", {}),
    (str(HERE / "models_rows" / "drag_cart.py"), None, {}),
    pytest.param("half_car", None, {"Np": 10, "hold_update_along": "plan"}, marks=pytest.mark.slow),
])
def test_the_c_step_with_rows_equals_the_python_step(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    cp, cc, du = _same_loop(exp, **opts)
    assert cc.engine == "c" and cp.engine == "python"
    assert du <= 1e-9, du
    assert cc.n_qp == cp.n_qp > 100 and cc.n_hold_updates == cp.n_hold_updates > 0
    assert cc.n_fallbacks == cp.n_fallbacks and len(cc.events) == len(cp.events)


@needs_cc
def test_a_reset_engine_reproduces_its_first_run() -> None:
    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    c = exp.make_controller("mpc-df")
    assert c.engine == "c"
    r1 = exp.run(c)
    r2 = exp.run(c)
    assert np.max(np.abs(r2.u - r1.u) / (1.0 + np.abs(r1.u))) <= 1e-12
    assert "C with QP rows" in c.describe() and c.last_qp is not None and c.last_qp.ok


@needs_cc
def test_unsupported_configurations_say_why() -> None:
    """A nonlinear state map keeps the Python step with the reason; engine='c' refuses it."""
    exp = Experiment.from_model(str(HERE / "natural_models" / "tanh_motor.py"), scenario="speed_limit")
    c = exp.make_controller("mpc-df")
    assert c.engine == "python" and "nonlinear state map" in c.engine_reason
    with pytest.raises(ConfigurationError, match="nonlinear state map"):
        exp.make_controller("mpc-df", engine="c")


@needs_cc
def test_infeasible_hard_rows_take_the_same_recovery() -> None:
    """The travel limit as a hard row of +-3 mm: the QP is infeasible on most steps of the bump, and the
    controller's all-soft recovery (Python, on the C step's rows and row scales) gives the same loop."""
    import dataclasses

    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    sc = exp.make_controller("mpc-df", engine="python").options.soft_constraints[0]
    hard = {"state_constraints": (dataclasses.replace(sc, lo=-0.003, hi=0.003),), "soft_constraints": ()}
    cp, cc, du = _same_loop(exp, **hard)
    assert cc.engine == "c" and cc.n_recoveries == cp.n_recoveries > 50
    assert [(e.step, e.kind) for e in cc.events] == [(e.step, e.kind) for e in cp.events]
    assert du <= 1e-9, du
