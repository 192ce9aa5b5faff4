"""MPC-DF's runtime stages alone: the running prediction, the rows, the Hessian and the workspace.

Each is built from the frozen stages (FlatOCP, CondensedProblem) without a controller, driven with the
inputs a controller's steps gave it, and compared with that controller's own part bitwise: the controller
is these stages and nothing else. System: the quarter car's highway_bump (u-held prediction
re-discretized along the plan with the plant's residual, actuator rows and soft travel rows).
"""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc import Experiment
from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.input_guard import InputGuard
from flatmpc.controllers.mpc_df.hessian import RunningHessian
from flatmpc.controllers.mpc_df.ocp import FlatOCP
from flatmpc.controllers.mpc_df.prediction import RunningPrediction
from flatmpc.controllers.mpc_df.problem import CondensedTerms, build_problem
from flatmpc.controllers.mpc_df.rows import QPRows, row_layout
from flatmpc.controllers.mpc_df.state import Workspace
from flatmpc.export.replay import record


@pytest.fixture(scope="module")
def bump() -> Experiment:
    return Experiment.from_model("quarter_car", scenario="highway_bump", duration=0.4)


def _stages(c: object) -> tuple[FlatOCP, object]:
    ocp = FlatOCP.build(c.system, c.maps, c.options, c.p, c.name)
    return ocp, build_problem(ocp)


def _terms_equal(a: CondensedTerms, b: CondensedTerms) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("Phi", "Psi", "H", "Hs", "Fs", "Gs", "g0s"))


def test_the_running_prediction_alone_follows_the_controllers(bump: Experiment) -> None:
    c = bump.make_controller("mpc-df", engine="python")
    rec, _ = record(bump, c)
    ocp, prob = _stages(c)
    pred = RunningPrediction(ocp, prob, fast_mode=c.options.fast_mode, lazy=False, substeps=c._sample_substeps)
    assert pred.terms is prob.terms and pred.residual and pred.rediscretizes
    c.reset()
    t = np.arange(rec.n_steps) * bump.scenario.Ts
    preview = rec.preview.reshape(rec.n_steps, c.n_preview, -1)
    moved = 0
    for k in range(rec.n_steps):
        Vp = c._shifted_plan()  # what the step hands the prediction: the shifted plan and this step's preview
        moved += pred.update_along_plan(rec.x[k], rec.dbar[k], prob.S, prob.Dr, Vp, preview[k].reshape(-1))
        c.step(t[k], rec.x[k], rec.dbar[k], preview[k])
        assert _terms_equal(pred.terms, c.pred.terms), k
        assert (pred.Zr is None) == (c.pred.Zr is None) and (pred.Zr is None or np.array_equal(pred.Zr, c.pred.Zr))
        assert np.array_equal(pred.g_res, c.pred.g_res)
    assert moved == c.n_hold_updates > 0
    assert pred.reset() and pred.terms is prob.terms and pred.stage_hold is None and pred.Zr is None
    assert not pred.reset()  # nothing left to restore


def test_the_rows_alone_are_the_controllers(bump: Experiment) -> None:
    c = bump.make_controller("mpc-df", engine="python")
    ocp, prob = _stages(c)
    guard = InputGuard(c.system, c.maps, ocp.u_min, ocp.u_max, c.name, ocp.p)
    layout = row_layout(ocp, guard)
    rows = QPRows(layout, prob, lambda f: FastFunction(f, mode=c.options.fast_mode))
    ref = c.rows
    assert layout.names == ref.layout.names and layout.n_force_rows == ref.layout.n_force_rows == c.Np
    assert np.array_equal(layout.soft_mask, ref.layout.soft_mask) and layout.soft_mask.sum() == 20
    assert np.array_equal(layout.row_width, ref.layout.row_width)
    c.reset()
    for a, b in ((rows.A, ref.A), (rows.l, ref.l), (rows.u, ref.u), (rows.row_scale, ref.row_scale)):
        assert np.array_equal(a, b)
    # the actuator rows along a plan: the same arrays from the same linearization
    U = np.linspace(-500.0, 500.0, c.Np)[:, None]
    Jx = np.full((1, c.nx, c.Np), 0.5)
    Jv = np.full((1, 1, c.Np), 2.0)
    W3 = prob.terms.W.reshape(c.Np, c.nx, c.NU)
    rows.Vlin = ref.Vlin = np.linspace(0.0, 1.0, c.NU)
    out = rows.force_rows_from(U, Jx, Jv, W3)
    out_ref = ref.force_rows_from(U, Jx, Jv, W3)
    assert all(np.array_equal(out[k], out_ref[k]) for k in ("A", "l", "u"))
    # the input limits (the quarter car's +-1.5 kN) on the unscaled row: l <= A_r (Dv V) / scale <= u
    r0 = layout.n_state_rows
    lo = rows.l[r0:] * rows.force_row_div
    assert np.allclose(lo + (U[:, 0] - (rows.A[r0:] * rows.force_row_div[:, None]) @ (rows.Vlin / c.Dv)), -1500.0)


def test_the_hessian_alone_moves_only_through_its_methods(bump: Experiment) -> None:
    c = bump.make_controller("mpc-df", engine="python")
    _, prob = _stages(c)
    h = RunningHessian(prob.terms, prob.S)
    h.keep_constructed()
    assert not h.moved_from(prob.S.copy(), 1e-3)
    S2 = prob.S * (1 + 1e-2)
    assert h.moved_from(S2, 1e-3) and np.array_equal(h.S_H, S2)
    H = np.arange(c.NU**2, dtype=float).reshape(c.NU, c.NU)
    Hs = h.rebuild(prob.terms.W, H, prob.terms.Dv, prob.terms.cost_scale)
    assert np.array_equal(h.H, h.H.T) and Hs is h.Hs
    h.restore()
    assert np.array_equal(h.Hs, prob.terms.Hs) and h.Hs is not prob.terms.Hs and np.array_equal(h.S_H, prob.S)


def test_the_workspace_binds_its_buffers_whole() -> None:
    ws = Workspace.zeros(4, 2, 10, 6)
    assert ws.v.base is ws.plan and ws.v.size == 2
    plan = np.arange(10.0)
    ws2 = ws.bound(plan=plan)
    assert ws2.plan is plan and np.array_equal(ws2.v, [0.0, 1.0]) and ws2.v.base is plan and ws2.z is ws.z
    ws2.clear()
    assert not plan.any()
    with pytest.raises(AttributeError):
        ws2.plan = np.zeros(10)  # frozen: a new binding is a new record
