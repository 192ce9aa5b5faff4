"""What follows MPC-DF's running prediction: its consumers, told when it moves.

Call contract
-------------
Functions of the controller (``ctrl`` first), bound as its methods by :class:`~.controller.MPCDFController`
under the same names with a leading underscore (``update_hold`` as ``_update_hold``). The running
prediction (:class:`~.prediction.RunningPrediction`) updates itself and says whether it re-condensed;
``update_hold(ctrl, x, dbar, S, Dr)`` (a linear map's Python step, ``hold_update_tol``) and
``stage_feedback(ctrl, X, Vp, D, S, Dr)`` (the nonlinear path's iterations) ask it, and on a re-condensing
``recondensed(ctrl)`` passes the new terms on: the running Hessian (:class:`~.hessian.RunningHessian`) and
the QP's with the next solve, the counters, and ``after_condense(ctrl)``'s consumers: the step function's
inputs (:class:`~.hot_path.StepFunction`), the state rows (:class:`~.rows.QPRows`), the reference's terms
(:class:`~.references.ReferenceTracker`) and the step's g0s (``write_g0s``: the constant part, the
reference's terms and the residual's gradient along the plan).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from flatmpc.controllers.mpc_df.controller import MPCDFController

__all__ = ["after_condense", "recondensed", "refresh_reference_terms", "set_reference_terms", "stage_feedback",
           "update_hold", "use_running_terms", "write_g0s"]


def use_running_terms(ctrl: MPCDFController) -> None:
    """The running Hessian from the running prediction's terms (H, Hs, W: the nonlinear path re-linearizes
    them per step)."""
    ctrl.hess.use(ctrl.pred.terms)


def update_hold(ctrl: MPCDFController, x: np.ndarray, dbar: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> bool:
    """``hold_update_tol``: the running prediction's update at the start of a Python step (at x, or along the
    shifted previous plan with the residual there); its consumers follow. Returns whether it re-condensed."""
    pred, along_plan = ctrl.pred, ctrl.options.hold_update_along == "plan"
    if along_plan:
        moved = pred.update_along_plan(x, dbar, S, Dr, ctrl._shifted_plan(), ctrl.ws.dpred)
    else:  # at x and the last applied u (none yet: 0, as at reset)
        moved = pred.update_at_state(x, dbar, S, Dr, ctrl.state.u_out if ctrl.state.k else 0.0)
    if moved:
        ctrl._recondensed()
    if pred.residual and along_plan:  # every step: the residual moved
        ctrl._write_g0s()
    return moved


def stage_feedback(ctrl: MPCDFController, X: np.ndarray, Vp: np.ndarray, D: np.ndarray, S: np.ndarray,
                   Dr: np.ndarray) -> bool:
    """:meth:`~.prediction.RunningPrediction.stage_feedback`, its consumers following a re-condensing."""
    if not ctrl.pred.stage_feedback(X, Vp, D, S, Dr):
        return False
    ctrl._recondensed()
    return True


def recondensed(ctrl: MPCDFController) -> None:
    """After the running prediction re-condensed: the running Hessian, the QP's with the next solve, the
    counters and the terms' consumers."""
    ctrl._use_running_terms()
    st = ctrl.state
    st.H_moved = True
    st.H_pending = True  # the backend gets the new Hessian with this step's solve
    st.n_hold_updates += 1
    ctrl._after_condense()


def after_condense(ctrl: MPCDFController) -> None:
    """Push the running terms into their consumers (the step function's inputs, the rows, the references)."""
    terms, sf = ctrl.pred.terms, ctrl._sf
    if sf is not None:
        sf.load_terms(terms, ctrl.Hs)
    if ctrl.n_state_rows and ctrl.linear:
        ctrl.rows.build_state_rows(ctrl.hess.W, terms.Phi3, rescale=False)
    if ctrl._tracker is not None and ctrl.linear:
        ctrl._set_reference_terms()  # writes g0s with the new reference terms
    elif sf is not None:
        ctrl._write_g0s()
    ctrl.state.pred_cache = None


def write_g0s(ctrl: MPCDFController) -> None:
    """Linear state map: the step's g0s input (the step function's, or the C step's): the constant part,
    the reference terms (:class:`~.references.ReferenceTracker`) and the gradient of the residual along
    the plan."""
    arg, pred = ctrl.ws.g0s, ctrl.pred
    if ctrl._tracker is not None:
        np.add(pred.terms.g0s, ctrl._tracker.g, out=arg)
    else:
        arg[:] = pred.terms.g0s
    if pred.Zr is not None:
        arg += pred.g_res


def set_reference_terms(ctrl: MPCDFController) -> None:
    """Linear state map: the reference's terms from the running condensed terms, then g0s with them."""
    ctrl._tracker.set_terms(ctrl.pred.terms.WQS, ctrl.Rbar, ctrl.Dv, ctrl.cost_scale)
    ctrl._write_g0s()


def refresh_reference_terms(ctrl: MPCDFController) -> None:
    """Linear state map: the reference's terms at its moved horizon, then g0s with them."""
    ctrl._tracker.refresh_terms()
    ctrl._write_g0s()
