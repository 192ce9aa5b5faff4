"""References in MPC-DF's C step with QP rows (controllers/mpc_df/c_engine_rows.py, templates/flatmpc_rows_ref.c).

A setpoint (constant, or stepped mid-run) or a planned trajectory on a linear state map with input limits
and soft state rows: the C step computes the reference terms of gs from the reference over the horizon
(the C state's ``ref``, written by the engine when the reference moves) at the prediction in use, again
after each re-condensing. Every closed-loop input equals the Python step's (engine="python") to 1e-9
relative, with the same QP solves, re-discretizations and events, on the quarter car's highway_bump with
a planned ride-height change, our own drag cart (tests/models_rows/drag_cart.py: force limits binding) with
a position setpoint change and a constant setpoint, and our own stroke actuator
(tests/natural_models/stroke_actuator.py) with a stroke setpoint change; the re-condensing steps include
steps after the reference moved.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df.c_engine_rows import rows_step_unsupported
from flatmpc.experiment import Experiment
from flatmpc.references import Setpoint, plan_point_to_point

HERE = Path(__file__).parent
DRAG = str(HERE / "models_rows" / "drag_cart.py")
STROKE = str(HERE / "natural_models" / "stroke_actuator.py")

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled  # the generated-C path (tests/conftest.py)


def _reference(exp: Experiment, kind: str) -> tuple[object, float]:
    """The reference of a case and the time [s] it starts to move (0: constant)."""
    if kind == "ride_height":  # the quarter car raised by 1 cm over 0.3 s, during the bump
        return plan_point_to_point(exp.maps, {"L": 0.0}, {"L": 0.01}, T=0.3, t0=0.2), 0.2
    if kind == "front_height":  # the half car's front raised by 1 cm over 0.2 s, the rear held
        return plan_point_to_point(exp.maps, {"y_f": 0.0, "y_r": 0.0}, {"y_f": 0.01, "y_r": 0.0}, T=0.2, t0=0.1), 0.1
    if kind == "position_step":
        return Setpoint({"position": [(0.0, 0.0), (1.0, 0.3)]}), 1.0
    if kind == "position":
        return Setpoint({"position": 0.1}), 0.0
    if kind == "stroke_step":
        return Setpoint({"position": [(0.0, 0.0), (0.5, 0.01)]}), 0.5
    raise ValueError(kind)


def _recording(c: object) -> list[tuple[float, bool]]:
    """(t, re-condensed) of every step of the C step with rows of ``c``."""
    eng, seen = c._engine, []
    step = eng.step

    def recorded(t: float = 0.0) -> int:
        flag = step(t)
        seen.append((t, bool(eng.info[2])))
        return flag

    eng.step = recorded
    return seen


def _check_reference_terms(c: object, moving: bool, weighted: bool) -> None:
    """The C state's g_ref is the Python step's reference terms ``-Dv [W' Qbar blockdiag(S), Rbar] [Zref; Vref] / c``
    (ReferenceTracker.set_terms) at the C state's own W3 (the last re-condensing's) and reference."""
    f, Np, nx, NU = c._engine.k.fields, c.Np, c.nx, c.NU
    WQ = np.matmul(c._Q3, f["W3"].reshape(Np, nx, NU)).reshape(Np * nx, NU).T
    WQS = np.matmul(WQ.reshape(NU, Np, nx), c.S).reshape(NU, Np * nx)
    g = (-(c.Dv[:, None] * np.hstack([WQS, c.Rbar])) / c.cost_scale) @ f["ref"]
    np.testing.assert_allclose(f["g_ref"], g, rtol=1e-12, atol=1e-13 * np.max(np.abs(g)))
    np.testing.assert_array_equal(f["ref"], c._tracker.buf)
    assert f["ref_flags"][0] == 1.0 and f["ref_flags"][1] == 0.0
    assert not weighted or np.max(np.abs(g)) > 0  # (Q = 0: the terms are R v_ref, zero after the motion)
    assert not moving or not np.array_equal(f["W3"], c.hess.W.reshape(-1))  # the last W3 is a re-condensed one


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "kind", "opts", "min_after"), [
    # highway_bump weighs quantities only: a weight on the chassis position makes the state part of the terms count
    ("quarter_car", "highway_bump", "ride_height", {"Q": {"zs": 1e4}}, 5),
    ("quarter_car", "highway_bump", "ride_height", {}, 5),
    (DRAG, None, "position_step", {}, 5),
    (DRAG, None, "position", {}, 0),
    (STROKE, None, "stroke_step", {}, 5),
    pytest.param("half_car", None, "front_height", {"Np": 40, "hold_update_along": "plan"}, 5,
                 marks=pytest.mark.slow),
])
def test_the_c_step_with_a_reference_equals_the_python_step(model: str, scenario: str | None, kind: str, opts: dict,
                                                            min_after: int) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    ref, t_move = _reference(exp, kind)
    cp = exp.make_controller("mpc-df", engine="python", reference=ref, **opts)
    cc = exp.make_controller("mpc-df", engine="c", reference=ref, **opts)
    assert cc.engine == "c" and cp.engine == "python"
    seen = _recording(cc)
    rp, rc = exp.run(cp), exp.run(cc)
    du = float(np.max(np.abs(rc.u - rp.u) / (1.0 + np.abs(rp.u))))
    assert du <= 1e-9, du
    assert cc.n_qp == cp.n_qp > 100 and cc.n_hold_updates == cp.n_hold_updates
    assert cc.n_fallbacks == cp.n_fallbacks and len(cc.events) == len(cp.events)
    assert np.sum(np.abs(rp.u) >= cp.u_max - 1e-6) >= 2  # the input limits bind
    assert sum(1 for t, r in seen if r and t >= t_move) >= min_after  # re-condensed after the reference moved
    _check_reference_terms(cc, moving=kind != "position", weighted=bool(np.any(cc._Q3)))
    # a reset controller reproduces its first run (the reference reloaded, its terms recomputed)
    again = exp.run(cc)
    assert np.max(np.abs(again.u - rc.u) / (1.0 + np.abs(rc.u))) <= 1e-12


@needs_cc
def test_the_reference_moves_the_loop() -> None:
    """The reference terms change u (the same loop without them differs by tens of N); the C step takes it."""
    exp = Experiment.from_model(DRAG)
    ref, _ = _reference(exp, "position_step")
    cc = exp.make_controller("mpc-df", engine="c", reference=ref)
    c0 = exp.make_controller("mpc-df", engine="c")
    rc, r0 = exp.run(cc), exp.run(c0)
    assert np.max(np.abs(rc.u - r0.u)) > 10.0
    assert abs(rc.x[-1, 0] - 0.3) < 0.01 and abs(r0.x[-1, 0]) < 0.01
    assert rows_step_unsupported(cc) is None and cc.engine == "c"


@needs_cc
def test_recoveries_before_the_first_plan_take_the_same_loop() -> None:
    """The stroke actuator from 30 mm with a hard stroke row of +-12 mm and a setpoint step to 11 mm: the QP is
    infeasible from the first step, so the controller's all-soft recovery (Python, on the C step's rows) makes
    the first plans; the C step's next feedback along the plan and rows start from them (its have_plan follows
    the controller's), and the loop equals the Python step's."""
    from flatmpc.controllers.mpc_df.options import StateConstraint

    exp = Experiment.from_model(STROKE)
    hard = {"state_constraints": (StateConstraint({"y": 1.0}, lo=-0.012, hi=0.012, name="stroke"),),
            "reference": Setpoint({"position": [(0.0, 0.0), (0.5, 0.011)]})}
    cp = exp.make_controller("mpc-df", engine="python", **hard)
    cc = exp.make_controller("mpc-df", engine="c", **hard)
    rp, rc = exp.run(cp), exp.run(cc)
    du = float(np.max(np.abs(rc.u - rp.u) / (1.0 + np.abs(rp.u))))
    assert cc.engine == "c" and du <= 1e-9, du
    assert cc.n_recoveries == cp.n_recoveries >= 10 and cc.n_hold_updates == cp.n_hold_updates
    assert [(e.step, e.kind) for e in cc.events] == [(e.step, e.kind) for e in cp.events]
    assert cp.events[0].step == 0 and cp.events[0].kind == "soft_recovery"
