"""The nonlinear-state-map path of MPC-DF (steps 1-4 of the package docstring, general case).

Call contract
-------------
Functions of the controller (``ctrl`` first), bound as its methods by :class:`~.controller.MPCDFController`
under the same names with a leading underscore (``linearize`` as ``_linearize``); they read its owners and
call their methods, and assign none of its attributes (tests/test_mpc_df_structure.py).
``linearize(ctrl, x, dbar, z_out)`` writes ``z = to_flat(x, dbar)`` and returns (S, Dr) of the inverse
map there (one FastFunction call); ``step_general(ctrl, t, x, dbar, preview)`` is ``step`` for a
nonlinear state map: linearize, rebuild the scaled g (and H when S moved by more than
``hessian_update_tol``, ``relinearized_terms``), rows, one solve, the input map. ``prediction(ctrl, S,
z)`` (cached per S in ``ctrl.state``) and ``offsets(ctrl, ...)`` give ``x_i = W3_i V + free_i + c_i``,
also used by the rows (:mod:`.rows`); c_i includes the drift of a u-held prediction
(``drift_z``, :mod:`.hold`).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from flatmpc.controllers.mpc_df.nonlinear_compiled import step_compiled
from flatmpc.errors import DimensionError

if TYPE_CHECKING:
    from flatmpc.controllers.mpc_df.controller import MPCDFController

__all__ = ["condensed_cost", "drift_z", "linearization_function", "linearize", "offsets", "prediction", "read_preview",
           "ref_states", "relinearized_terms", "step_general", "step_iterated"]


def linearization_function(ctrl: MPCDFController) -> ca.Function:
    m, s = ctrl.maps, ctrl.system
    z = m.z_expr
    return ca.Function(
        "mpcdf_flat_lin",
        [s.x, m.dbar, s.p],
        [z, ca.jacobian(z, s.x), ca.jacobian(z, m.dbar)],
        ["x", "dbar", "p"],
        ["z", "Jx", "Jd"],
    )


def linearize(ctrl: MPCDFController, x: np.ndarray, dbar: np.ndarray, z_out: np.ndarray) -> tuple[np.ndarray,
              np.ndarray]:
    """z = to_flat(x, dbar) into z_out, and (S, Dr) of the inverse map at that point."""
    lin = ctrl._lin
    lin.arg["x"][:] = x
    lin.arg["dbar"][:] = dbar
    lin()
    z_out[:] = lin.res["z"]
    Jx = lin.res["Jx"]
    try:
        S = np.linalg.inv(Jx)
    except np.linalg.LinAlgError:
        S = np.full((ctrl.nx, ctrl.nx), np.nan)
    # Jd is (nx, n_dbar); a single dbar column comes back 1-D from the buffer
    Dr = -S @ lin.res["Jd"].reshape(ctrl.nx, ctrl.n_dbar) if ctrl.n_dbar else np.zeros((ctrl.nx, 0))
    return S, Dr


def read_preview(ctrl: MPCDFController, preview: np.ndarray) -> None:
    """The previewed dbar (Np, n_dbar) into ``ctrl.ws.dpred``, or DimensionError naming the shapes."""
    if preview.shape != (ctrl.Np, ctrl.n_dbar):
        raise DimensionError(
            f"{ctrl.name}.step: preview must have shape ({ctrl.Np}, {ctrl.n_dbar}), received "
            f"{preview.shape}; the simulator must honour controller.n_preview."
        )
    ctrl.ws.dpred[:] = preview.reshape(-1)


def ref_states(ctrl: MPCDFController) -> None:
    """Nonlinear state map: x_ref over the horizon (:meth:`~.references.ReferenceTracker.fill_states`) at
    the prediction's dbar_i: the previewed one (a preview model with dbar), else the held current one."""
    nb = ctrl.n_dbar
    ctrl._tracker.fill_states(ctrl.ws.dpred.reshape(ctrl.Np, nb) if (ctrl.preview_model and nb) else None)


def step_general(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
    """The step of a nonlinear state map: linearize at (x, dbar), rebuild g (and H), solve."""
    if ctrl._nl_call is not None:  # no rows: the same step in one compiled call (.nonlinear_compiled)
        return step_compiled(ctrl, ctrl._nl_call, t, x, dbar, preview)
    # A prediction that overflows over the horizon (a steep re-discretized chain) is caught by the step's
    # finiteness checks (the fallback and its event say so), not by numpy's warnings.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return ctrl._step_iterated(t, x, dbar, preview)


def step_iterated(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
    """``_step_general`` with rows or the iterated linearization, in Python."""
    t0 = time.perf_counter()
    if ctrl._slice_dbar:
        dbar = dbar[: ctrl.n_dbar]
        preview = preview[:, : ctrl.n_dbar]
    z = ctrl.ws.z
    ctrl.state.x_step = x  # the measured state of this step, for the fallback's box test (.apply)
    ctrl.state.dbar_step = dbar
    S, Dr = ctrl._linearize(x, dbar, z)
    if ctrl.preview_model:
        ctrl._read_preview(preview)
    if ctrl._tracker is not None and ctrl._tracker.moved(t, dbar):
        ctrl._ref_states()
    t1 = time.perf_counter()
    ctrl.state.last_unconstrained = False
    ctrl.state.qp_seconds = 0.0
    if ctrl._plan_lin is not None:  # every stage linearized along the plan, iterated (.iterated)
        res = None
        if np.all(np.isfinite(z)):
            from flatmpc.controllers.mpc_df.iterated import iterate

            res, ctrl.state.last_iterations = iterate(ctrl, x, dbar, z, S, Dr)
            ctrl.state.n_iterations += ctrl.state.last_iterations
        t2 = time.perf_counter()
    else:
        gs = ctrl.ws.gs
        H_new = ctrl._relinearized_terms(S, Dr, x, dbar, z, gs)
        rows: dict[str, np.ndarray] = {}
        if ctrl.n_state_rows:
            rows.update(ctrl._state_rows(S, Dr, x, dbar, z))
        if ctrl.force_limits:
            rows.update(ctrl._force_rows(S, Dr, x, dbar, z))
        t2 = time.perf_counter()
        res = None
        if np.isfinite(gs.sum() + z.sum()):
            res = ctrl._solve_qp(rows, H=H_new)
            ctrl.state.last_iterations = 1
            ctrl.state.n_iterations += 1
            if ctrl.force_limits:
                res = ctrl._relinearize(res, rows, S, Dr, x, dbar, z)
    t3 = time.perf_counter()
    ctrl._apply(t, res)
    u = ctrl._input_map(x, dbar)
    ctrl._finish_u(t, x, dbar, u)
    ctrl.state.u_out = u
    t4 = time.perf_counter()
    if ctrl._profile:  # the iterations solve inside the g update: their backend time is booked as solve
        inner = ctrl.state.qp_seconds if ctrl._plan_lin is not None else 0.0
        ctrl.timing[:] = (t1 - t0, t2 - t1 - inner, t3 - t2 + inner, t4 - t3)
    ctrl.state.last_v = ctrl.ws.v
    ctrl.state.k += 1
    return u


def offsets(ctrl: MPCDFController, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
             for_cost: bool) -> np.ndarray:
    """c_i (Np, nx): the disturbance/linearization part of x_i = S Z_i + c_i."""
    Np = ctrl.Np
    c = np.zeros((Np, ctrl.nx))
    if not ctrl.linear:
        c += x - S @ z - (Dr @ dbar if ctrl.n_dbar else 0.0)
    elif not for_cost:
        c += ctrl._x_off  # the linear state map's offset (the cost is on z: it regulates to z = 0 without it)
    if ctrl.n_dbar:
        if ctrl.preview_model:
            c += ctrl.ws.dpred.reshape(Np, ctrl.n_dbar) @ Dr.T
        elif not for_cost or (ctrl._tracker is not None and ctrl._tracker.holds_dbar):
            # the paper model's rows, and its cost where x_ref holds dbar: the current dbar held over the horizon
            c += Dr @ dbar
    if ctrl.terms.Pd is not None or ctrl.pred.Zr is not None:  # the u-held drift (.hold), in x through S
        c += ctrl._drift_z(dbar) @ S.T
    return c


def drift_z(ctrl: MPCDFController, dbar: np.ndarray) -> np.ndarray:
    """(Np, nz): the u-held prediction's drift and the residual along the plan at this step's preview
    (:meth:`~.prediction.RunningPrediction.drift_z`)."""
    return ctrl.pred.drift_z(dbar, ctrl.ws.dpred)


def prediction(ctrl: MPCDFController, S: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(W3, free) of x(k+i) = W3_i V + free_i + c_i at this step's linearization S (computed once per S).

    W3 (Np, nx, NU) = S Psi_i and free (Np, nx) = S Phi_i z, as matmuls (the three-operand
    einsums they replace took ~2 ms of a 6 ms step at Np = 30).
    """
    cache = ctrl.state.pred_cache
    if cache is not None and cache[0] is S:
        return cache[1], cache[2]
    W3 = np.matmul(S, ctrl.terms.Psi3)
    free = np.matmul(ctrl.terms.Phi3, z) @ S.T
    ctrl.state.pred_cache = (S, W3, free)
    return W3, free


def relinearized_terms(ctrl: MPCDFController, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray,
                        z: np.ndarray, gs: np.ndarray) -> np.ndarray | None:
    """Nonlinear state map: scaled g into gs; a new scaled H when S moved (else None)."""
    ctrl.state.pred_cache = None  # a new step: S and z are new
    W3, free = ctrl._prediction(S, z)  # (Np, nx, NU), (Np, nx)
    e = free + ctrl._offsets(S, Dr, x, dbar, z, for_cost=True)
    if ctrl._tracker is not None:
        e -= ctrl._tracker.X  # the predicted states' error to x_ref = from_flat(z_ref, dbar_i)
    build_H = ctrl.hess.moved_from(S, ctrl.options.hessian_update_tol)
    return ctrl._condensed_cost(W3, e, gs, build_H)


def condensed_cost(ctrl: MPCDFController, W3: np.ndarray, e: np.ndarray, gs: np.ndarray,
                   build_H: bool) -> np.ndarray | None:
    """The condensed cost of ``x_i = W3_i V + e_i`` (e_i the error to the reference without the plan's part):
    the scaled ``g = sum_i W_i' Q_i e_i - Rbar v_ref`` into gs, and with ``build_H`` the Hessian
    ``H = sum_i W_i' Q_i W_i + Rbar``, its scaled form (returned) and W (:class:`~.hessian.RunningHessian`);
    else None."""
    W = W3.reshape(-1, ctrl.NU)
    g = W.T @ np.matmul(ctrl._Q3, e[:, :, None]).reshape(-1)
    if ctrl._tracker is not None:
        g -= ctrl.Rbar @ ctrl._tracker.V
    np.multiply(ctrl.Dv, g, out=gs)
    gs /= ctrl.cost_scale
    if not build_H:
        return None
    H = W.T @ np.matmul(ctrl._Q3, W3).reshape(-1, ctrl.NU) + ctrl.Rbar
    Hs = ctrl.hess.rebuild(W, H, ctrl.Dv, ctrl.cost_scale)
    ctrl.state.H_moved = True
    return Hs
