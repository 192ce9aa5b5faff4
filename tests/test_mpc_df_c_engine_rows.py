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
    """The hold kept at its constructed feedback keeps the Python step with the reason; engine='c' refuses it."""
    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    c = exp.make_controller("mpc-df", hold_update_tol=None)
    assert c.engine == "python" and "hold not re-discretized" in c.engine_reason
    with pytest.raises(ConfigurationError, match="hold not re-discretized"):
        exp.make_controller("mpc-df", engine="c", hold_update_tol=None)


@needs_cc
def test_infeasible_hard_rows_take_the_same_recovery() -> None:
    """The travel limit as a hard row of +-3 mm: the QP is infeasible on most steps of the bump, and the
    controller's all-soft recovery (Python, on the C step's rows and row scales) gives the same loop.

    The least-violation plans of that loop reach 1e8 in v and are ill-determined: the Python step with
    its hold exponential computed by scipy's expm instead of its own Pade (both exact to 1e-15) moves u
    by 1.7e-4 (relative) from step 88 on, as much as the C step does (measured). So the C step is held
    to 1e-9 up to the first step where the Python step's two exponentials part by more than 1e-9, and
    to twice their spread after it."""
    import dataclasses

    from flatmpc.controllers.mpc_df.hold import discretize_feedback

    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    sc = exp.make_controller("mpc-df", engine="python").options.soft_constraints[0]
    hard = {"state_constraints": (dataclasses.replace(sc, lo=-0.003, hi=0.003),), "soft_constraints": ()}
    cp = exp.make_controller("mpc-df", engine="python", **hard)
    cs = exp.make_controller("mpc-df", engine="python", **hard)
    cs._hold_exp.discretize = lambda K, Kd: discretize_feedback(cs.maps, cs.options.Ts, K, Kd)
    cc = exp.make_controller("mpc-df", engine="c", **hard)
    rp, rs, rc = exp.run(cp), exp.run(cs), exp.run(cc)
    scale = 1.0 + np.max(np.abs(rp.u), axis=1)
    spread = np.max(np.abs(rs.u - rp.u), axis=1) / scale
    du = np.max(np.abs(rc.u - rp.u), axis=1) / scale
    assert cc.engine == "c" and cc.n_recoveries == cp.n_recoveries > 50
    assert [(e.step, e.kind) for e in cc.events] == [(e.step, e.kind) for e in cp.events]
    ill = int(np.argmax(spread > 1e-9)) if np.any(spread > 1e-9) else len(spread)
    assert ill > 50 and np.max(du[:ill]) <= 1e-9, (ill, np.max(du[:ill]))
    assert np.max(du) <= max(1e-9, 2.0 * np.max(spread)), (np.max(du), np.max(spread))
