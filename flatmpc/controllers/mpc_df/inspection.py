"""Read-only views of an MPC-DF controller: its QP, condition numbers and a readable summary.

Call contract
-------------
Functions of the controller (``ctrl`` first), bound as its public methods by
:class:`~.controller.MPCDFController` (``describe``, ``qp_problem``, ``condition_numbers``,
``divergence_advice``, ``__repr__``); nothing here changes the controller's state. ``qp_problem(ctrl,
scaled=True)`` is the last step's QP, ``condition_numbers()``
those of H and Hs, ``describe()`` the formulation, the hot path and the solver as text.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from flatmpc.qp import QPProblem

if TYPE_CHECKING:
    from flatmpc.controllers.mpc_df.controller import MPCDFController

__all__ = ["condition_numbers", "controller_repr", "describe", "divergence_advice", "force_rows_kind", "qp_problem"]


def qp_problem(ctrl: MPCDFController, scaled: bool = True) -> QPProblem:
    """The QP of the last step (scaled as the solver sees it, or in V's units).

    Built from the controller's own data (H, the last gs, the box and rows), so it is the
    step's QP also when the unconstrained path did not call the backend.
    """
    p = QPProblem(ctrl.Hs, ctrl.ws.gs, ctrl._lbs, ctrl._ubs, ctrl.rows.A, ctrl.rows.l, ctrl.rows.u)
    if scaled:
        return p
    dv, c = ctrl.Dv, ctrl.cost_scale
    A = p.A / dv[None, :]
    return QPProblem(ctrl.H, p.g * c / dv, p.lb * dv, p.ub * dv, A, p.l, p.u)


def condition_numbers(ctrl: MPCDFController) -> dict[str, float]:
    """2-norm condition numbers and diagonal ranges of H unscaled and scaled."""
    return {
        "cond_H": float(np.linalg.cond(ctrl.H)),
        "cond_Hs": float(np.linalg.cond(ctrl.Hs)),
        "H_minus_R_max": float(np.max(np.abs(ctrl.H - ctrl.Rbar))),
        "H_diag_max": float(np.max(np.diag(ctrl.H))),
        "Hs_diag_max": float(np.max(np.diag(ctrl.Hs))),
    }


def divergence_advice(ctrl: MPCDFController) -> str | None:
    """What in this formulation can let a closed loop diverge, with the fix; None when nothing is known.

    Asked by the simulator when a run diverges. A u-held prediction whose within-sample feedback
    K = dv/dx varies with the state (decided symbolically) but is frozen at the operating point
    predicts the chain wrongly away from it, by as much as K changes (a tanh friction's slope at
    rest is many times its slope in motion).
    """
    o = ctrl.options
    if o.prediction_hold != "u" or o.hold_update_tol is not None:
        return None
    from flatmpc.controllers.mpc_df.problem import feedback_varies

    if not feedback_varies(ctrl.ocp):
        return None
    plan, cli = ("", "") if ctrl.linear else (", linearization='plan'", " --set linearization=plan")
    return (f"{ctrl.name} predicts with u held and the within-sample feedback K = dv/dx frozen at the operating "
            f"point, but K varies with the state of {ctrl.system.name!r}, so the prediction is wrong away from "
            f"that point. Re-discretize it along the plan (hold_update_tol=0.05{plan}; CLI: --set "
            f"hold_update_tol=0.05{cli}), or predict with v held (prediction_hold='v'); a longer horizon (Np) "
            "may be needed as well.")


def controller_repr(ctrl: MPCDFController) -> str:
    o = getattr(ctrl, "options", None)
    if o is None:
        return f"{type(ctrl).__name__}(under construction)"
    return (f"{type(ctrl).__name__}({ctrl.name!r}, {ctrl.system.name!r}, Ts={o.Ts:g}, Np={o.Np}, "
            f"engine={getattr(ctrl, 'engine', '?')!r}, solver={getattr(ctrl, 'solver_name', '?')!r})")


def force_rows_kind(ctrl: MPCDFController) -> str:
    """How the actuator rows see the input map (for :meth:`describe`)."""
    if ctrl.monotone_rows is not None:
        return "exact on the input map's affine combination: " + ctrl.monotone_rows.describe(
            ctrl.system.input_names, ctrl.maps.v_names)
    return "exact (the input map affine)" if ctrl.rows.layout.exact else "linearized along the previous plan"


def describe(ctrl: MPCDFController) -> str:
    """Readable summary of the formulation, the hot path and the solver."""
    o = ctrl.options
    lines = [
        f"{ctrl.name}: MPC-DF on {ctrl.system.name}, Ts = {o.Ts} s, Np = {o.Np}, nu = {ctrl.nu}, "
        f"disturbance model {o.disturbance_model!r} (n_preview = {ctrl.n_preview}), terminal cost "
        f"{ctrl.terminal_cost!r}" + (f" (chosen by 'auto'; unconstrained horizon law |lambda| "
                                     f"{ctrl.horizon_radius:.5g})" if ctrl.horizon_radius is not None else "")
        + (f", tail input weight x{ctrl.terminal_rho:g}" if ctrl.terminal_cost == "bounded_dare" else ""),
        f"state map {ctrl.maps.state_map_kind!r}: "
        + (
            "z = M x + N dbar from precomputed matrices (no CasADi call for z)"
            + (", constant H" if ctrl.pred.hold_jac is None else ", H re-condensed with the hold (below)")
            if ctrl.linear
            else (f"linearized along the plan, stage by stage (each stage's S at its own point), and iterated "
                  f"(linearization_iterations = {o.linearization_iterations})" if ctrl.linearization == "plan"
                  else "linearized at (x, dbar) every step (one FastFunction call); H rebuilt when S moves by more "
                  f"than {o.hessian_update_tol:g} (relative)")
        ),
        "prediction: " + (
            "v held over each sample (the Brunovsky chain's exact ZOH; the plant must hold v: inner loop)"
            if o.prediction_hold == "v"
            else "u held over each sample (the plant's zero-order hold), v moving inside it with the state"
            + (" and the previewed disturbance" if ctrl.terms.Pd is not None else "")
            + (", K at the operating point" if ctrl.pred.hold_jac is None else
               f", re-discretized {'along the plan' if o.hold_update_along == 'plan' else 'at the measured state'}"
               f" when K moves by more than {o.hold_update_tol:g} "
               f"({ctrl.n_hold_updates} times since the reset)")
        ),
        f"QP: {ctrl.NU} variables, {ctrl.rows.A.shape[0]} rows ({ctrl.n_state_rows} state, {ctrl.n_force_rows} "
        f"actuator, the latter {ctrl._force_rows_kind()}); solver {ctrl.qp.name!r} via {ctrl.qp.path}",
        f"scaling: {'on' if o.scaling else 'OFF'}, cond(H) = {np.linalg.cond(ctrl.H):.3g}, "
        f"cond(Hs) = {np.linalg.cond(ctrl.Hs):.3g}, max diag H = {np.max(np.diag(ctrl.H)):.3g}, cost scale "
        f"c = {ctrl.cost_scale:.3g}",
        f"input map: {ctrl.maps.input_map.name()} ({ctrl.maps.input_map_kind}), "
        f"FastFunction mode {ctrl._alpha_u.mode}",
    ]
    if ctrl._engine is not None and ctrl._engine.rows:
        hold = ("the constructed stage hold (a constant within-sample feedback: nothing to re-discretize, no "
                "residual), " if ctrl._engine.k.fixed_hold else
                "the feedback at the measured state, the re-discretization and re-condensing when it moved, "
                if ctrl._engine.k.along == "state" else
                "the feedback along the plan, the re-discretization and re-condensing when it moved, residual, ")
        lines.append(f"step: one C call with QP rows (engine 'c', {ctrl._engine.library}): flat coordinates, "
                     + hold + "gradient, state and actuator rows, DAQP with its re-linearization, input map; "
                     "recovery and fallback in Python")
    elif ctrl._engine is not None and getattr(ctrl._engine, "nonlinear", False):
        lines.append(f"step: one C call with QP rows, nonlinear state map (engine 'c', {ctrl._engine.library}): "
                     "the iterations along the plan (chain, re-discretization, the plant's samples with the "
                     "merit's backtracking), state and actuator rows, DAQP, input map; recovery and fallback "
                     "in Python")
    elif ctrl._engine is not None:
        lines.append(f"step: one C call per step (engine 'c', {ctrl._engine.library}): flat coordinates, condensed "
                     "gradient" + ("" if ctrl.linear else " and Hessian") + ", box QP (boxqp) and input map")
    else:
        why = "" if ctrl.engine_reason is None else f": {ctrl.engine_reason}"
        lines.append(f"step: Python (engine 'python'{why})")
    if ctrl._step_ff is not None and ctrl._engine is None:
        lines.append(
            f"hot path: one {ctrl._step_ff.mode} call x, dbar, preview -> z, gs, -Hs^-1 gs"
            + (" and u" if ctrl._fused else "")
            + ("; the QP backend only when that leaves the box (exact)" if ctrl.unconstrained_path
               else "; the QP backend every step")
        )
    lines.append("reference: flat origin (regulation)" if ctrl.reference is None else
                 f"reference: {ctrl.reference!r}, previewed over the horizon"
                 + (" (constant: folded into g once)" if not ctrl._tracker.live else ""))
    if ctrl.options.quantities:
        lines.append("quantity weights: " + ", ".join(f"{k} {w:g}" for k, w in ctrl.options.quantities.items())
                     + " (linear in z, v, dbar; stages k = 0 .. Np-1)")
    return "\n".join(lines)
