"""MPC-DF's step with QP rows in C (controllers/mpc_df/c_engine_rows.py, flatmpc/cgen/rows_step.py).

``engine="auto"`` runs the step with input limits and soft state limits in C on a linear state map
with the hold re-discretized along the plan, one C call per step (the re-discretization and the
re-condensing included); the Python step stays the reference: every closed-loop input equals the
Python step's to 1e-9 relative, with the same QP solves, re-discretizations and fallbacks, on the
quarter car's highway_bump, the half car (MIMO, Np 40, binding limits), our own drag cart
(tests/models_rows/drag_cart.py: force and speed limits binding, a previewed gust) and our own stroke
actuator (tests/natural_models/stroke_actuator.py: voltage and speed limits binding, weighted quantities
with an offset, a previewed force pulse; also with a hard stroke row, and without the disturbance).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df.options import StateConstraint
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


STROKE = str(HERE / "natural_models" / "stroke_actuator.py")


def _stroke_undisturbed() -> object:
    """The stroke actuator without its disturbance (no dbar: no drift, no N, no Dr)."""
    import dataclasses

    from flatmpc.model_loader import load_model

    m = load_model(STROKE)
    return dataclasses.replace(m, system=m.module.build(disturbed=False), scenario=m.module.scenario(disturbed=False))
HARD_STROKE = {"state_constraints": (StateConstraint({"y": 1.0}, lo=-0.031, hi=0.031, name="stroke"),)}


def _no_python_condensing(c: object) -> None:
    """The controller's Python re-discretization and re-condensing made to fail (the C step must not call them)."""
    def refuse(*_: object, **__: object) -> None:
        raise AssertionError("the C step called the Python re-condensing")

    c.pred.hold_exp.discretize = refuse
    c.pred.condense = refuse
    c._recondensed = refuse


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts", "min_holds"), [
    ("quarter_car", "highway_bump", {}, 20),
    (str(HERE / "models_rows" / "drag_cart.py"), None, {}, 5),
    (STROKE, None, {}, 40),
    (STROKE, None, HARD_STROKE, 40),
    pytest.param("stroke_undisturbed", None, {}, 10, marks=pytest.mark.slow),  # its own compile: about 8 s
    pytest.param("half_car", None, {"Np": 40, "hold_update_along": "plan"}, 20, marks=pytest.mark.slow),
    # one feedback for the horizon at x and the last u (hold_update_along="state"): its own kernel
    ("quarter_car", "highway_bump", {"hold_update_along": "state"}, 20),
    ("quarter_car", "highway_bump", {"hold_update_along": "state", "disturbance_model": "paper"}, 20),
    (str(HERE / "models_rows" / "drag_cart.py"), None, {"hold_update_along": "state"}, 40),
    (STROKE, None, {"hold_update_along": "state", **HARD_STROKE}, 30),
    pytest.param("half_car", None, {"Np": 40}, 60, marks=pytest.mark.slow),  # the scenario's own: "state"
])
def test_the_c_step_with_rows_equals_the_python_step(model: str, scenario: str | None, opts: dict,
                                                     min_holds: int) -> None:
    """Closed loops with re-condensing steps (min_holds of them at least), the C step's all in C."""
    loaded = _stroke_undisturbed() if model == "stroke_undisturbed" else model
    exp = Experiment.from_model(loaded, **({"scenario": scenario} if scenario else {}))
    cp = exp.make_controller("mpc-df", engine="python", **opts)
    cc = exp.make_controller("mpc-df", engine="c", **opts)
    _no_python_condensing(cc)
    rp, rc = exp.run(cp), exp.run(cc)
    du = float(np.max(np.abs(rc.u - rp.u) / (1.0 + np.abs(rp.u))))
    assert cc.engine == "c" and cp.engine == "python"
    assert du <= 1e-9, du
    assert cc.n_qp == cp.n_qp > 100 and cc.n_hold_updates == cp.n_hold_updates >= min_holds
    assert cc.n_fallbacks == cp.n_fallbacks and len(cc.events) == len(cp.events)
    assert np.sum(np.abs(rp.u) >= cp.u_max - 1e-6) >= 2  # the input limits bind


@needs_cc
def test_a_reset_engine_reproduces_its_first_run() -> None:
    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    c = exp.make_controller("mpc-df")
    assert c.engine == "c"
    r1 = exp.run(c)
    r2 = exp.run(c)
    assert np.max(np.abs(r2.u - r1.u) / (1.0 + np.abs(r1.u))) <= 1e-12
    assert "one C call with QP rows" in c.describe() and c.last_qp is not None and c.last_qp.ok


@needs_cc
def test_unsupported_configurations_say_why() -> None:
    """The hold kept at its constructed feedback keeps the Python step with the reason; engine='c' refuses it."""
    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    c = exp.make_controller("mpc-df", hold_update_tol=None)
    assert c.engine == "python" and "hold not re-discretized" in c.engine_reason
    with pytest.raises(ConfigurationError, match="hold not re-discretized"):
        exp.make_controller("mpc-df", engine="c", hold_update_tol=None)


@needs_cc
@pytest.mark.parametrize(("opts", "cause"), [
    ({"disturbance_model": "paper"}, "disturbance_model='paper'"),
    ({"prediction_hold": "v", "hold_update_tol": None}, "prediction_hold='v'"),
])
def test_the_reason_names_the_option_that_keeps_the_python_step(opts: dict, cause: str) -> None:
    """Each cause is named with the setting that takes the C step; following it gives the C step."""
    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    c = exp.make_controller("mpc-df", **opts)
    assert c.engine == "python" and cause in c.engine_reason, c.engine_reason
    fixed = {"disturbance_model": "preview", "prediction_hold": "u", "hold_update_tol": 0.05,
             "hold_update_along": "plan"}
    assert exp.make_controller("mpc-df", engine="c", **{k: fixed[k] for k in opts}).engine == "c"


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
    cs.pred.hold_exp.discretize = lambda K, Kd: discretize_feedback(cs.maps, cs.options.Ts, K, Kd)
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


@needs_cc
def test_the_step_is_its_three_parts() -> None:
    """``begin``, ``recondense`` (when the feedback moved) and ``finish`` one by one give the one call's loop
    bitwise, and the info field counts what the step did."""
    from flatmpc.cgen.rows_step import NEED_HOLD

    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    one = exp.make_controller("mpc-df", engine="c")
    parts = exp.make_controller("mpc-df", engine="c")
    eng = parts._engine
    moved = []

    def by_parts(t: float = 0.0) -> int:
        k = eng.k
        accepted = False
        if k.begin() == NEED_HOLD:
            accepted = k.recondense()
            moved.append(accepted)
        eng.last_flag, eng.last_solves = k.finish(accepted)
        parts.state.n_hold_updates += int(accepted)
        return eng.last_flag

    eng.step = by_parts
    r1, r2 = exp.run(one), exp.run(parts)
    assert np.array_equal(r1.u, r2.u)
    assert one.n_hold_updates == parts.n_hold_updates == sum(moved) > 20
    assert one._engine.info[1] in (0.0, 1.0) and one.n_qp == parts.n_qp
