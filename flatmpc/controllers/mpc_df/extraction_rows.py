"""Reading an MPC-DF controller with QP rows for the export of its C step (``flatmpc export``).

Call contract
-------------
``data = extract_rows(controller)`` returns a :class:`flatmpc.cgen.data.RowsExportData`: the
generated Functions of the step with rows (:mod:`flatmpc.cgen.rows_step`), the arguments of its C
constructors and the values of every field of its C state, read from the same controller
attributes, in the same form, as :class:`.c_engine_rows.RowsEngine` passes and writes them (its
``__init__``, ``load()`` and :func:`.c_engine_rows.condense_constants`, the constants of the
re-discretization and re-condensing), so the exported kernel starts where the controller's C step starts.
``rows_export_unsupported(controller)`` says why a controller's step with rows cannot be
exported (:func:`.c_engine_rows.rows_step_unsupported`, the C step's own conditions), or None. A
reference: its terms are the kernel's own (fields ``ref``, ``ref_flags``, ``Q3``, ``R``, ``cost_scale``);
a constant one is data, one that moves a run-time input of ``n_ref = Np nx + NU`` values.

The prediction read is the constructed one, the one ``reset()`` restores: a controller that has
stepped is reset first.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

import numpy as np

from flatmpc.cgen.data import RowsExportData
from flatmpc.controllers.mpc_df.c_engine_rows import (
    RowsEngine,
    condense_constants,
    drift_windows,
    fixed_hold,
    hold_along,
    rows_step_unsupported,
    step_functions,
)
from flatmpc.controllers.mpc_df.recovery import RECOVERY_ITER_FACTOR
from flatmpc.errors import ConfigurationError

__all__ = ["INIT_FIELDS", "current_plan", "current_reference", "extract_rows", "reference_moves",
           "rows_export_unsupported"]

INIT_FIELDS = ("u_lo", "u_hi", "M", "N", "z0", "S", "Dr", "a", "Dv", "Q3", "R", "cost_scale")
"""The fields ``RowsEngine.__init__`` writes once; every other field read is one its ``load()`` writes again on
``reset()`` (the prediction, rows and stage hold a re-condensing replaces)."""


def rows_export_unsupported(c: Any) -> str | None:
    """Why the step with rows of ``c`` cannot be exported, or None (module docstring): the conditions of the
    controller's own C step with rows (:func:`.c_engine_rows.rows_step_unsupported`)."""
    return rows_step_unsupported(c)


def current_plan(c: Any) -> np.ndarray:
    """The controller's plan of its last step, shape (Np * nu,) [unit(v)] (a view; the recording copies it)."""
    return c.ws.plan


def reference_moves(c: Any) -> bool:
    """Whether controller ``c`` tracks a reference whose horizon moves (its terms are then a run-time input)."""
    tr = getattr(c, "_tracker", None)
    return tr is not None and tr.moves


def current_reference(c: Any) -> np.ndarray:
    """The reference its last step used, ``[Zref (Np nx); Vref (Np nu)]`` (a view; the recording copies it)."""
    return c._tracker.buf


_DROP_LIMITS = ("--set u_min=None --set u_max=None --set soft_constraints=() --set state_constraints=() (the "
                "box-QP step, with v bounds)")
_FIXES = (
    ("nonlinear state map", "A nonlinear state map's step with rows is the export of extraction_nonlinear."
     "extract_nonlinear (flatmpc export chooses it)."),
    ("without input limits", "Give the controller input limits (--set u_min=... --set u_max=...), or drop the state "
     "rows: " + _DROP_LIMITS + "."),
    ("prediction_hold", "Predict with u held, re-discretized along the plan: --set prediction_hold=u --set "
     "hold_update_tol=0.05 --set hold_update_along=plan."),
    ("sample along the plan", "Give the disturbance with its derivatives over the horizon: the preview model "
     "(--set disturbance_model=preview) with a model whose dbar holds d' (n_dbar_orders >= 1)."),
    ("hold", "Re-discretize the hold along the plan: --set hold_update_tol=0.05 --set hold_update_along=plan."),
    ("disturbance_model", "Use the preview model: --controller mpc-df-preview or --set disturbance_model=preview."),
    ("solver", "Solve with DAQP: --set solver=daqp."),
    ("input map", "Give the model an input map CasADi can generate (an explicit one, no rootfinder)."),
)
"""What to do about each cause of :func:`rows_export_unsupported` (matched on its text)."""


def _what_to_do(why: str) -> str:
    for key, fix in _FIXES:
        if key in why:
            return fix
    return f"Change that option, or drop the limits: {_DROP_LIMITS}."


def _f(a: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=float)).reshape(-1).copy()


def exportable(controller: Any) -> Any:
    """The MPC-DF controller to extract, reset to its constructed state if it has stepped.

    Raises
    ------
    ConfigurationError
        Not an MPC-DF controller.
    """
    from flatmpc.controllers.mpc_df import MPCDFController

    if not isinstance(controller, MPCDFController):
        raise ConfigurationError(
            f"flatmpc export: expected an MPC-DF controller (MPCDFController), received "
            f"{type(controller).__name__}. Build it with make_mpc_df / make_mpc_df_preview."
        )
    if controller.state.k:  # it has stepped: back to the constructed prediction, rows and stage hold
        controller.reset()
    return controller


def qp_arrays(P: Any, soft: np.ndarray, q: Any, h: Any, p: Any, u_min: Any, u_max: Any, Dv: Any,
              fscale: Any) -> dict[str, np.ndarray]:
    """The actuator rows' QP constructor's arrays (:class:`flatmpc.cgen.data.RowsExportData`'s ``arrays``):
    the constructed problem P's data, the soft rows and their penalty, the limits, the scaling."""
    return {"p": _f(p), "soft": np.flatnonzero(soft).astype(float), "q": _f(q), "h": _f(h), "H": _f(P.H),
            "g": _f(P.g), "lb": _f(P.lb), "ub": _f(P.ub), "A": _f(P.A), "l": _f(P.l), "u": _f(P.u),
            "u_min": _f(u_min), "u_max": _f(u_max), "Dv": _f(Dv), "fscale": np.zeros(0) if fscale is None
            else _f(fscale)}


def recovery_penalty(l1: float, l2: float, cost_scale: float) -> dict[str, float]:
    """The all-soft recovery's penalty per row width in the QP's units: ``rec_lin``, ``rec_quad``."""
    return {"rec_lin": float(l1) / (2.0 * float(cost_scale)), "rec_quad": float(l2) / float(cost_scale)}


def _fields(c: Any) -> dict[str, np.ndarray]:
    """The C state's values as ``RowsEngine.__init__`` writes them, then its constructed prediction, rows and
    stage hold (``RowsEngine._prediction_of``, what its ``load()`` writes at construction and on reset)."""
    rl = c.rows.layout
    g = c._guard
    f: dict[str, np.ndarray] = {
        "u_lo": _f(g.u_lo) if g.active else np.full(c.nu, -np.inf),
        "u_hi": _f(g.u_hi) if g.active else np.full(c.nu, np.inf),
        "M": _f(c.M), "N": _f(c.N), "z0": _f(c.z_offset), "S": _f(c.S), "Dr": _f(c.Dr), "a": _f(rl.a),
        "Dv": _f(c.Dv), "Q3": _f(c._Q3), "R": _f(c.R), "cost_scale": _f([c.cost_scale]),
    }
    f.update({k: _f(v) for k, v in RowsEngine._prediction_of(c).items()})
    if c._tracker is not None:  # the reference's terms computed by the first step (on, moved), as RowsEngine.load
        f["ref"] = _f(c._tracker.buf)
        f["ref_flags"] = np.ones(2)
    return f


def extract_rows(controller: Any) -> RowsExportData:
    """The export data of an MPC-DF controller's step with rows (module docstring).

    Raises
    ------
    ConfigurationError
        Not an MPC-DF controller, or a configuration the C step with rows does not support (the
        message names it and what to change).
    """
    c = exportable(controller)
    why = rows_export_unsupported(c)
    if why is not None:
        raise ConfigurationError(
            f"flatmpc export: {c.name} has QP rows (input limits or state constraints) and {why}; the exported C "
            "step with rows takes linear state maps with input limits, the hold re-discretized along the plan with "
            "the residual and the preview disturbance model, or at the measured state, or a constant within-sample "
            f"feedback (a linear plant), and DAQP. {_what_to_do(why)}"
        )
    o, s = c.options, c.options.qp_settings()
    rl = c.rows.layout
    soft = np.asarray(rl.soft_mask, dtype=bool).reshape(-1)
    q, h = c._soft_weights() if soft.any() else (np.zeros(0), np.zeros(0))
    W1, W2 = drift_windows(c)
    P = c._qp_problem0
    fixed = fixed_hold(c)
    at_state = hold_along(c) == "state"
    functions = step_functions(c)
    sizes = {"nx": c.nx, "nu": c.nu, "n_dbar": c.n_dbar, "n_p": int(np.asarray(c.p).size), "Np": c.Np,
             "nc": int(rl.a.shape[0]), "n_stages": int(rl.n_limit_stages),
             "n_more": 0 if rl.exact else o.relinearize_iter - 1,
             "has_drift": int(c.terms.Pd is not None), "nd": int(c.system.nd),
             "hermite_orders": int(c.pred.d_orders if not (fixed or at_state) and c.pred.hermite else 0),
             "m": int(soft.size), "fixed_hold": int(fixed), "state_hold": int(at_state),
             "n_soft": int(np.count_nonzero(soft)), "iter_limit": int(s.max_iter),
             "rec_iter_limit": int(s.max_iter) * RECOVERY_ITER_FACTOR,
             "n_ref": int(c.Np * c.nx + c.NU) if reference_moves(c) else 0}
    l1, l2 = o.soft_penalty
    reals = {"tol": 0.0 if fixed else float(o.hold_update_tol), "Ts": float(o.Ts),
             "relin_tol": float(o.relinearize_tol), "primal_tol": float(s.eps_abs),
             **recovery_penalty(l1, l2, c.cost_scale)}
    nr = c.n_state_rows
    recovery = {"lbs": _f(c._lbs), "ubs": _f(c._ubs), "row_scale": _f(np.asarray(c.rows.row_scale)[:nr]),
                "row_width": _f(rl.row_width)}
    arrays = {**qp_arrays(P, soft, q, h, c.p, rl.row_u_min, rl.row_u_max, c.Dv, rl.force_scale), "M": _f(c.M),
              "N": _f(np.asarray(c.N).reshape(c.nx, c.n_dbar)), "z0": _f(c.z_offset), "W1": _f(W1), "W2": _f(W2),
              "box_lo": _f(np.broadcast_to(c._x_lo, (c.nx,))), "box_hi": _f(np.broadcast_to(c._x_hi, (c.nx,)))}
    cond = {k: (np.asarray(v, dtype=float).copy() if np.ndim(v) else v)
            for k, v in condense_constants(c).items() if k not in ("nx", "nu", "nb", "Np")}
    sizes["nq"] = int(np.shape(cond["q0"])[0])
    fields = _fields(c)
    return RowsExportData(
        name=c.name,
        system_name=c.system.name,
        functions=MappingProxyType(functions),
        sizes=MappingProxyType({k: int(v) for k, v in sizes.items()}),
        reals=MappingProxyType(reals),
        arrays=MappingProxyType(arrays),
        fields=MappingProxyType(fields),
        condense=MappingProxyType(cond),
        reset_fields=tuple(n for n in fields if n not in INIT_FIELDS),
        recovery=MappingProxyType(recovery),
        v_lo=np.tile(np.asarray(c.v_min, dtype=float), c.Np),
        v_hi=np.tile(np.asarray(c.v_max, dtype=float), c.Np),
        hold_last_u=True,
        preview=bool(c.preview_model and c.n_dbar),
    )
