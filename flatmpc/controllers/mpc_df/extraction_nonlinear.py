"""Reading an MPC-DF controller with QP rows and a nonlinear state map for the export of its C step.

Call contract
-------------
``data = extract_nonlinear(controller)`` returns a :class:`flatmpc.cgen.data.NonlinearExportData`:
the generated Functions of the nonlinear-map step with rows (:mod:`flatmpc.cgen.nonlinear_step`), the
arguments of its C constructors and the values of the fields of its C state, taken from the same
functions the controller's own C step is built from (:func:`.c_engine_nonlinear.kernel_arguments`,
:func:`.c_engine_nonlinear.constant_fields`, :func:`.c_engine_nonlinear.prediction_fields`), so the
exported kernel starts where the controller's C step starts. ``nonlinear_export_unsupported(controller)``
says why it cannot be exported (the C step's own conditions), or None. A constant setpoint's terms (x_ref,
v_ref, z_ref along the horizon) are constants of the export; a reference that moves is a run-time input of
``n_ref = Np nx + NU`` values (``sizes["n_ref"]``, the controller's reference buffer each step,
:func:`.extraction_rows.current_reference`).

The prediction read is the constructed one, the one ``reset()`` restores: a controller that has
stepped is reset first.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

import numpy as np

from flatmpc.cgen.data import NonlinearExportData
from flatmpc.controllers.mpc_df.c_engine_nonlinear import (
    constant_fields,
    kernel_arguments,
    nonlinear_engine_unsupported,
    prediction_fields,
)
from flatmpc.controllers.mpc_df.extraction_rows import exportable, qp_arrays, recovery_penalty, reference_moves
from flatmpc.controllers.mpc_df.recovery import RECOVERY_ITER_FACTOR
from flatmpc.errors import ConfigurationError

__all__ = ["extract_nonlinear", "nonlinear_export_unsupported"]

_FIXES = (
    ("linearization='state'", "Linearize along the plan: --set linearization=plan."),
    ("without input limits", "Give the controller input limits (--set u_min=... --set u_max=...)."),
    ("drift", "Keep the paper's disturbance model (--set disturbance_model=paper, the default: with a reference it "
              "holds the current dbar in the prediction and in x_ref alike, offset-free under a constant disturbance), "
              "or predict with v held: --set prediction_hold=v (the previewed dbar then moves no drift term)."),
    ("solver", "Solve with DAQP: --set solver=daqp."),
    ("warm_start", "Keep DAQP's warm start: --set warm_start=True."),
    ("input map", "Give the model an input map CasADi can generate (an explicit one, no rootfinder)."),
    ("inverse", "Give the model a state map whose inverse is a closed-form expression (no rootfinder)."),
)
"""What to do about each cause of :func:`nonlinear_export_unsupported` (matched on its text)."""


def nonlinear_export_unsupported(c: Any) -> str | None:
    """Why the nonlinear-map step with rows of ``c`` cannot be exported, or None (module docstring)."""
    return nonlinear_engine_unsupported(c)


def _f(a: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=float)).reshape(-1).copy()


def extract_nonlinear(controller: Any) -> NonlinearExportData:
    """The export data of an MPC-DF controller's nonlinear-map step with rows (module docstring).

    Raises
    ------
    ConfigurationError
        Not an MPC-DF controller, or a configuration the nonlinear-map C step does not support (the message
        names it and what to change).
    """
    c = exportable(controller)
    why = nonlinear_export_unsupported(c)
    if why is not None:
        fix = next((f for key, f in _FIXES if key in why), "Change that option.")
        raise ConfigurationError(
            f"flatmpc export: {c.name} has QP rows (input limits or state constraints), a nonlinear state map and "
            f"{why}; the exported C step for a nonlinear state map takes it linearized along the plan with input "
            "limits, DAQP with its warm start and generated input and inverse "
            f"state maps. {fix}")
    live = reference_moves(c)
    a = kernel_arguments(c)
    fq, P = a["force"], a["force"]["problem"]
    soft = np.asarray(fq["soft"], dtype=bool).reshape(-1)
    fns = a["functions"]
    n_hexp = int(fns["hexp"].size1_in(4)) if fns["hexp"] is not None else 1
    l1, l2 = a["soft_penalty"]
    sizes = {"nx": a["nx"], "nu": a["nu"], "n_dbar": a["n_dbar"], "n_p": a["n_p"], "Np": a["Np"], "nc": a["nc"],
             "n_stages": a["n_stages"], "iterations": a["iterations"], "opts": a["opts"], "n_hexp": n_hexp,
             "m": int(soft.size), "n_soft": int(np.count_nonzero(soft)), "iter_limit": int(fq["iter_limit"]),
             "rec_iter_limit": int(fq["iter_limit"]) * RECOVERY_ITER_FACTOR,
             "n_ref": int(c.Np * c.nx + c.NU) if live else 0}
    reals = {"lin_tol": float(a["lin_tol"]), "hold_tol": float(a["hold_tol"]), "cost_scale": float(a["cost_scale"]),
             "l1": float(l1), "l2": float(l2), "relin_tol": float(fq["relin_tol"]),
             "primal_tol": float(fq["primal_tol"]), **recovery_penalty(l1, l2, c.cost_scale)}
    arrays = qp_arrays(P, soft, fq["q"], fq["h"], fq["p"], fq["u_min"], fq["u_max"], fq["Dv"], fq["fscale"])
    loaded = {k: _f(v) for k, v in prediction_fields(c).items()}
    fields = {**constant_fields(c), **loaded}
    if live:  # reset restores the constructed reference's x_ref too (the caller sets a new one)
        loaded["refX"] = fields["refX"]
    return NonlinearExportData(
        name=c.name,
        system_name=c.system.name,
        functions=MappingProxyType(dict(fns)),
        sizes=MappingProxyType({k: int(v) for k, v in sizes.items()}),
        reals=MappingProxyType(reals),
        arrays=MappingProxyType(arrays),
        fields=MappingProxyType(fields),
        reset_fields=tuple(loaded),
        recovery=MappingProxyType({"lbs": _f(c._lbs), "ubs": _f(c._ubs), "row_width": _f(c.rows.layout.row_width)}),
        v_lo=np.tile(np.asarray(c.v_min, dtype=float), c.Np),
        v_hi=np.tile(np.asarray(c.v_max, dtype=float), c.Np),
        hold_last_u=True,
        preview=bool(c.preview_model and c.n_dbar),
    )
