"""The merit of MPC-DF's iterations on the plant's samples: the step's cost on the samples with every row's excess
at an exact penalty, and the hard rows' weight from the QPs' multipliers.

Call contract
-------------
``_merit(ctrl, X, V, x, D_start, rho=None) -> float``: the cost of the plan V (NU,) [unit(v)] on its samples X
(Np, nx) from the measured state x (nx,), with D_start (Np, n_dbar) the disturbance at the stage starts; every
row's excess per unit of its width at ``soft_penalty`` (l1, l2), or the hard rows' at ``rho`` [cost units] where
given. ``_merit_excess`` returns it with the applied input's (stage 0) largest excess over its limits relative
to their width. ``_multiplier_weight(ctrl, y)``: the largest hard-row multiplier of a QP solution's row
multipliers ``y`` (m,), in the merit's units. ``_lowered(m)``: the merit a plan must be below to lower ``m``
(:data:`MERIT_RTOL`). The C step (``cgen/templates/flatmpc_nl_parts.h``) computes the same.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["HARD_TOL", "MERIT_RTOL", "MERIT_WEIGHT"]

MERIT_RTOL = 1e-9
"""A tried plan lowers the merit when it is below ``m0 - MERIT_RTOL |m0|``: near the fixed point the QP step
changes the merit by less than the QP's own accuracy (DAQP's solution to about cond(H) eps: measured 3e-12 of
the merit apart between two solves of data equal to rounding, on the CSTR), whose sign says nothing. The C step
(``cgen/templates/flatmpc_nl_step.c``) uses the same."""


def _lowered(m: float) -> float:
    """The merit a plan must be below to lower ``m`` (:data:`MERIT_RTOL`; an infinite one as it is)."""
    return m - MERIT_RTOL * abs(m) if m - m == 0.0 else m


HARD_TOL = 1e-6
"""A start whose applied input (stage 0, from the measured state) exceeds a limit by more than this, relative to
the limit's width, is infeasible: a QP step that halves that excess is taken even where it does not lower the
merit (:func:`~.iterated._iterate_sampled`). The merit's penalty on the excess (``soft_penalty``) is exact only
above the limit's multiplier, which a cost of large magnitude exceeds (a heater's 8000 W limit: the merit kept a
shifted plan asking 8009-8016 W, clipped, on every binding step)."""


MERIT_WEIGHT = 2.0
"""With ``MPCDFOptions.merit_multipliers`` (not the default: the maglev's coil start at Np = 50 went from 2.9 % to 16 %
above NMPC-IPOPT's J with it, steps whose samples ask beyond the coil's voltage limit taken), the samples'
iterations weigh a hard row's excess (per width) by this many times the largest hard-row multiplier
of the step's QPs so far (:func:`_multiplier_weight`; from 0, non-decreasing): an exact penalty needs a weight above
the multipliers (Nocedal and Wright, 15.5); a far larger one rejects every step of a plan riding a limit, which the
QP's rows hold to first order and the samples exceed to second (the Maratos effect). Soft rows and the starts'
merits keep ``soft_penalty``. Measured with ``soft_penalty`` (1e4 per width) on the hard rows: a chemostat whose
plans hold the dilution at 0 for 10-15 stages after a setpoint step kept the shifted plan on 9 consecutive steps,
J 13.3 % above NMPC-IPOPT's (10 iterations 3.8 %, 30 at tolerance 1e-6 12.6 %); with this weight 1.3 %, -0.19 %,
-0.16 %. The CSTR (tests/natural_models/cstr.py): 3.0 % -> 0.001 %."""


def _merit(ctrl: Any, X: np.ndarray, V: np.ndarray, x: np.ndarray, D_start: np.ndarray,
           rho: float | None = None) -> float:
    """The step's cost on the plant's samples X (Np, nx) of the plan V, with every row's excess at the exact
    penalty (per unit of the row's width: ``soft_penalty``, or for the hard rows ``rho`` [cost units] where given):
    what the QP minimizes, without its linearization."""
    return _merit_excess(ctrl, X, V, x, D_start, rho)[0]


def _multiplier_weight(ctrl: Any, y: np.ndarray | None) -> float:
    """The largest multiplier of a hard row of the QP just solved (``y`` (m,), its rows' multipliers), in the
    merit's units: cost per unit of the row's width (the QP's objective is J / (2 cost_scale), its row r the row in
    its own unit times the row scale: state rows ``rows.row_scale``, actuator rows 1 / ``rows.force_row_div``); 0
    without hard rows; ``soft_penalty``'s l1 / MERIT_WEIGHT where the backend gave no multipliers for the rows."""
    m = ctrl.rows.A.shape[0]
    if not m:
        return 0.0
    if y is None or y.shape[0] != m:
        return ctrl.options.soft_penalty[0] / MERIT_WEIGHT
    nr = ctrl.n_state_rows
    lam = np.abs(y) * ctrl.rows.layout.row_width
    lam[:nr] *= ctrl.rows.row_scale[:nr]
    if ctrl.force_limits:
        lam[nr:] /= ctrl.rows.force_row_div
    lam *= 2.0 * ctrl.cost_scale
    return float(np.max(lam[~ctrl.rows.layout.soft_mask], initial=0.0))


def _merit_excess(ctrl: Any, X: np.ndarray, V: np.ndarray, x: np.ndarray,
                  D_start: np.ndarray, rho: float | None = None) -> tuple[float, float]:
    """``(`` :func:`_merit` ``, the applied input's largest excess over its limits relative to their width)``
    (the second 0 without input limits): stage 0's u = input_map(x, v_0, dbar), as the merit computes it."""
    e = X - ctrl._tracker.X if ctrl._tracker is not None else X
    J = float(np.einsum("ij,ijk,ik->", e, ctrl._Q3, e) + V @ (ctrl.Rbar @ V))
    if ctrl._tracker is not None:
        J -= 2.0 * float(V @ (ctrl.Rbar @ ctrl._tracker.V))
    exc = []
    h = 0.0
    if ctrl.n_state_rows:
        r = (X @ ctrl.rows.layout.a.T).reshape(-1)  # stage-major, as the rows
        exc.append(np.maximum(np.maximum(r - ctrl.rows.hi_rows, ctrl.rows.lo_rows - r), 0.0))
    if ctrl.force_limits:
        Np, nu, K = ctrl.Np, ctrl.nu, ctrl.rows.layout.n_limit_stages
        al = ctrl.rows.alpha
        al.arg["X"][:] = np.vstack([x, X[:-1]]).T.reshape(al.arg["X"].shape)
        al.arg["V"][:] = V.reshape(Np, nu).T.reshape(al.arg["V"].shape)
        if ctrl.n_dbar:
            al.arg["D"][:] = D_start.T.reshape(al.arg["D"].shape)
        al()
        U = al.res["U"].reshape(nu, Np, order="F").T[:K].reshape(-1)
        exc.append(np.maximum(np.maximum(U - np.tile(ctrl.u_max, K), np.tile(ctrl.u_min, K) - U), 0.0))
        h = float(np.max(exc[-1][:nu] / ctrl.rows.layout.row_width[ctrl.n_state_rows: ctrl.n_state_rows + nu]))
    if exc:
        l1, l2 = ctrl.options.soft_penalty
        w = np.concatenate(exc) / ctrl.rows.layout.row_width
        if rho is None:
            J += float(l1 * np.sum(w) + l2 * np.sum(w * w))
        else:
            soft = ctrl.rows.layout.soft_mask
            ws = w[soft]
            J += float(l1 * np.sum(ws) + l2 * np.sum(ws * ws)) + rho * float(np.sum(w[~soft]))
    return J, h
