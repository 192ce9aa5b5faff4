"""MPC-DF's step with QP rows in C for a linear state map (the engine of ``engine="auto"/"c"`` there).

Call contract
-------------
``rows_engine_unsupported(controller)`` says why a controller's step with rows cannot run in C (or
None); ``RowsEngine(controller)`` builds :class:`flatmpc.cgen.rows_step.CompiledRowsStep` from the
controller's own data (its generated Functions, the condensed matrices, the rows, the QP's
constructed data) and ``load()`` writes the controller's prediction into the C state (at
construction, on ``reset()`` and after every re-condensing). The step (``CEngineMixin._step_c``):
the C ``begin``; when the feedback along the plan moved, the controller's own re-discretization and
re-condensing (:mod:`.prediction`, Python, about one step in six on ``highway_bump``) and ``load()``;
the C ``finish`` (residual, gs, rows, QP, re-linearization, plan, u); a failed QP goes back to the
controller's recovery and fallback (:mod:`.apply`) with the C rows copied into the controller.
Supported: linear state maps with input limits (and soft or hard state rows), the hold
re-discretized along the plan with the residual, the preview model, no reference, DAQP, an input
map that can be generated to C.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from flatmpc.cgen.rows_step import NEED_HOLD, CompiledRowsStep

__all__ = ["RowsEngine", "rows_engine_unsupported"]


def rows_engine_unsupported(c: Any) -> str | None:
    """Why the C step with rows cannot run this controller's step, or None (module docstring)."""
    o = c.options
    if not c.linear:
        return "a nonlinear state map (the C step with rows takes linear ones)"
    if not c.force_limits:
        return "state rows without input limits (the C step with rows needs the actuator rows)"
    if o.hold_update_tol is None or o.hold_update_along != "plan" or c._hold_jac is None or not c._residual:
        return "the hold not re-discretized along the plan with the residual (hold_update_tol, hold_update_along)"
    if c._ref is not None:
        return "a reference (the C step with rows has no reference terms yet)"
    if c.n_dbar and not c.preview_model:
        return "disturbance_model != 'preview'"
    if c.solver_name != "daqp":
        return f"solver {c.solver_name!r} (the C step with rows solves with DAQP)"
    if not c._fused:
        return "an input map that cannot be generated to C"
    return None


def _input_map_screened(c: Any) -> ca.Function:
    """``(x, v, dbar, p) -> u, screen``: the input map and the decoupling check's screen at u (inf: none;
    ``apply._finish_screened`` then takes the full check)."""
    s, m = c.system, c.maps
    x, v, d, p = ca.SX.sym("x", s.nx), ca.SX.sym("v", s.nu), ca.SX.sym("dbar", m.n_dbar), ca.SX.sym("p", s.n_p)
    u = m.input_map(x, v, d, p)
    scr = c._guard.screen_expression(x, u, d, p)
    return ca.Function("mpcdf_umap_screened", [x, v, d, p], [u, ca.inf if scr is None else scr],
                       ["x", "v", "dbar", "p"], ["u", "screen"])


def _stack(a: np.ndarray, Np: int) -> np.ndarray:
    """One matrix per stage (Np, ...): a stack as it is, a single matrix repeated."""
    return a if a.ndim == 3 else np.broadcast_to(a, (Np, *a.shape))


class RowsEngine:
    """The C step with rows of one controller (module docstring)."""

    rows = True

    def __init__(self, c: Any) -> None:
        o, s = c.options, c.options.qp_settings()
        q, h = c._soft_weights() if c._soft_mask.any() else (np.zeros(0), np.zeros(0))
        W1, W2 = c._W12
        nc = c._a.shape[0]
        functions = {"holdjac": c._hold_plan.function, "umap": _input_map_screened(c), "alpha": c._alpha.function,
                     "sample": c._sample.function}
        force = {"nx": c.nx, "nu": c.nu, "n_dbar": c.n_dbar, "Np": c.Np, "n_stages": c._nK, "soft": c._soft_mask,
                 "q": q, "h": h, "problem": c._qp_problem0, "u_min": c.u_min, "u_max": c.u_max, "Dv": c.Dv,
                 "fscale": c._force_scale, "p": c.p, "relin_tol": o.relinearize_tol, "primal_tol": s.eps_abs,
                 "iter_limit": s.max_iter}
        residual = {"nx": c.nx, "nu": c.nu, "n_dbar": c.n_dbar, "nd": c.system.nd, "Np": c.Np,
                    "hermite_orders": c._d_orders if c._hermite else 0, "Ts": o.Ts, "M": c.M,
                    "N": c.N.reshape(c.nx, c.n_dbar), "z0": c.z_offset, "W1": W1, "W2": W2, "p": c.p}
        n_more = 0 if c._rows_exact else o.relinearize_iter - 1
        self.k = CompiledRowsStep(functions, c.nx, c.nu, c.n_dbar, c.system.n_p, c.Np, nc, c._nK, n_more,
                                  o.hold_update_tol, c._Pd is not None, c.p, force, residual)
        f = self.k.fields
        self.c = c
        self.library = self.k.library
        self.x, self.dbar, self.dpred, self.u, self.plan = f["x"], f["dbar"], f["dpred"], f["u"], f["plan"]
        self.screen, self.u_ok = f["screen"], f["u_ok"]
        g = c._guard
        if g.active:
            f["u_lo"][:], f["u_hi"][:] = g.u_lo, g.u_hi
        else:
            f["u_lo"][:], f["u_hi"][:] = -np.inf, np.inf
        self.flags = f["flags"]
        self.last_flag, self.last_solves = 1, 0
        f["M"][:] = c.M.reshape(-1)
        f["N"][:] = c.N.reshape(-1)
        f["z0"][:] = c.z_offset
        f["S"][:] = c.S.reshape(-1)
        f["Dr"][:] = np.asarray(c.Dr).reshape(-1)
        f["a"][:] = c._a.reshape(-1)
        f["Dv"][:] = c.Dv
        self.load()

    def load(self) -> None:
        """The controller's prediction, rows and stage hold into the C state (module docstring)."""
        c, f, Np = self.c, self.k.fields, self.c.Np
        nr = c.n_state_rows
        f["Phi"][:] = c.Phi.reshape(-1)
        f["Psi"][:] = c.Psi.reshape(-1)
        if c._Pd is not None:
            f["Pd"][:] = c._Pd.reshape(-1)
        f["Fs"][:] = c.Fs.reshape(-1)
        f["Gs"][:] = c.Gs.reshape(-1)
        f["Gds"][:] = c.Gds.reshape(-1)
        f["g0s"][:] = c.g0s
        f["Gr"][:] = c._Gr.reshape(-1)
        f["W3"][:] = c._W.reshape(-1)
        if nr:
            f["Kz"][:] = c._Kz.reshape(-1)
            f["Kd"][:] = c._Kd.reshape(-1)
            f["lo"][:] = c._lo_rows
            f["hi"][:] = c._hi_rows
            f["rs"][:] = c._row_scale[:nr]
            f["Astate"][:] = c._A[:nr].reshape(-1)
        hold = c._stage_hold if c._stage_hold is not None else c.hold
        E = hold.E if hold.E.ndim == 4 else np.broadcast_to(hold.E, (Np, *hold.E.shape))
        f["Ad"][:] = _stack(hold.Ad, Np).reshape(-1)
        f["Bd"][:] = _stack(hold.Bd, Np).reshape(-1)
        f["E1"][:] = np.ascontiguousarray(E[:, 0]).reshape(-1)
        f["E2"][:] = np.ascontiguousarray(E[:, 1]).reshape(-1)
        f["holdK"][:] = c._hold_K.reshape(-1)
        f["Hs"][:] = c.Hs.reshape(-1)

    def reset(self) -> None:
        """A fresh engine's state: the constructed prediction, no plan, no residual, the QP cold with its
        constructed Hessian (passed with the first solve)."""
        self.load()
        self.k.fields["plan"][:] = 0.0
        self.k.fields["Zr"][:] = 0.0
        self.k.fields["g_res"][:] = 0.0
        self.flags[:] = (0.0, 0.0, 1.0)
        self.k.cold()
        self.last_flag, self.last_solves = 1, 0

    def step(self) -> int:
        """One step on the input buffers (x, dbar, dpred written): begin, the controller's re-discretization
        when asked, finish. Returns DAQP's last flag (1, 2 solved)."""
        c, k = self.c, self.k
        accepted = False
        if k.begin() == NEED_HOLD:
            f, Np, nu, nx, nb = k.fields, c.Np, c.nu, c.nx, c.n_dbar
            K = f["K"].reshape(Np, nu, nx).copy()
            Jx, Jd = f["Jx"].reshape(Np, nu, nx), f["Jd"].reshape(Np, nu, nb)
            with np.errstate(over="ignore", invalid="ignore"):
                hold = c._hold_exp.discretize(K, Jx @ c.Dr + Jd)
            if np.all(np.isfinite(hold.Ad)) and np.all(np.isfinite(hold.Bd)):
                c._stage_hold = hold
                c._recondense(K)
                self.load()
                accepted = True
        self.last_flag, self.last_solves = k.finish(accepted)
        return self.last_flag

    def copy_rows(self) -> None:
        """The C step's rows, gs and z into the controller (for its recovery and fallback after a failed QP)."""
        c, f = self.c, self.k.fields
        A, lo, hi, scale = self.k.force_rows()
        c._A[:] = A
        c._l[:] = lo
        c._u[:] = hi
        c._force_row_div = scale  # the recovery's row units (.recovery)
        c._gs[:] = f["gs"]
        c._z[:] = f["z"]
