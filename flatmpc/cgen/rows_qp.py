"""MPC-DF's step with QP rows, as it will run in one generated C kernel: the data flow, and its QP in C.

The data flow of the Python step (the reference)
-------------------------------------------------
For a linear state map with input limits, soft state limits and ``hold_update_tol`` along the plan
(the quarter car's ``highway_bump``: nx = nz = 4, nu = 1, n_dbar = 3, Np = 20, NU = Np nu), one
``MPCDFController.step(t, x, dbar, preview)`` (``controllers/mpc_df/hot_path.py``) computes, in
this order:

1. *Inputs.* x (nx,) [unit(x)], dbar (n_dbar,) (d and its derivatives), preview (Np, n_dbar)
   (dbar at k+1..k+Np, read into ``_dpred``), and the state carried from the last step: the plan
   V (NU,) [unit(v)] (``_plan``; shifted: ``Vp = [V[nu:], V[-nu:]]``, zeros before the first),
   the per-stage feedback in use ``K_i`` (Np, nu, nz) (``_hold_K``) and the stage hold it was
   discretized at (``_stage_hold``: Ad_i, Bd_i, E_i), the condensed terms below, DAQP's working set.
2. *Stage starts along the shifted plan* (``RunningPrediction.update_along_plan``): z = M x + z0 + N dbar;
   Z = Phi z + Psi Vp (+ the drift of the u-held prediction, ``_drift_z``); x_i = S z_i + Dr dbar_i,
   X = [x, x_1 .. x_{Np-1}]; dbar over the horizon ``Dall = [dbar; preview]``.
3. *Per-stage hold discretization* (``RunningPrediction.stage_feedback``): one mapped generated call
   ``mpcdf_hold_jac_plan(X, Vp, D) -> U, Jx, Jd`` (u_i = input_map, Jx = dv/dx, Jd = dv/ddbar);
   K_i = Jx_i S. If K moved from the last step's K (shifted as the plan) by more than
   ``hold_update_tol`` relative to each column's largest entry: ``HoldExponential.discretize(K,
   Jx Dr + Jd)`` (every stage's exponential of the u-held chain in one generated call) gives
   Ad_i, Bd_i, E_i, and the controller's ``_recondensed`` re-runs the condensing and pushes its consumers.
4. *Condensing* (``_condense``, only after a re-discretization): Phi, Psi of the time-varying chain
   (``condensing.varying_prediction``), the drift Pd, W = blockdiag(S) Psi, then H = W' Q W + R
   (+ the quantities' terms), F, G, Gd, g0, the residual's gradient Gr and their scaled forms with
   the scaling fixed at construction (Dv, cost_scale): Hs, Fs, Gs, Gds, g0s, K = -Hs^-1; the state
   rows' constant parts (``rows._build_state_rows``: A rows a_c' W_i scaled, Kz, Kd).
5. *Residual* (``RunningPrediction.apply_residual``, every step): the plant's sample at every stage (one mapped
   RK4 call, u held, d the Hermite polynomial of the previewed dbar), minus the model's
   Ad_i zbar_i + Bd_i v_i + E_i [a1; a2]_i; propagated Zr_i = Ad_i Zr_{i-1} + r_i; gs gets Gr Zr
   (through g0s, ``_write_g0s``).
6. *Step function* (one generated call): z, gs = Fs z + Gs preview + Gds dbar + g0s, the
   unconstrained plan and u; with rows the unconstrained path is not taken.
7. *Rows*: soft state rows ``l <= a_c' x_i <= u`` (``_state_rows``: offsets Kz z + Kd dbar_i + the
   drift and residual through ``_drift_z``), actuator rows (``_force_rows``: the input map
   linearized along Vp by one mapped generated call ``mpcdf_alpha_lin_map(X, Vp, D) -> U, Jx, Jv``,
   row_i = Jx_i W_{i-1} + Jv_i, each scaled by its largest entry).
8. *QP* (``apply._solve_qp``): the n = NU variable problem ``Hs, gs, lb, ub, A, l, u`` with its soft
   rows softened (``limits_support.SoftRowsQP``: one slack per soft row, exact L1 + L2 penalty)
   solved by DAQP from the last working set (the new Hs passed after a re-condensing);
   ``rows._relinearize`` re-linearizes the actuator rows along the new plan and re-solves while
   the plan moves by more than ``relinearize_tol`` (at most ``relinearize_iter`` solves; none more
   when the input map is affine).
9. *Outputs* (``apply._apply``): plan V = Dv x_qp; a failed QP: the all-soft recovery
   (``recovery.py``), else the fallback (shifted plan, or the flat LQR law); u = input_map(x, v_0,
   dbar) (a second step-function call), clipped to the input limits with the decoupling check
   (``_finish_u``); status, counters, events.

In C so far: step 8's QP, :class:`CompiledSoftQP` below (``templates/flatmpc_softqp.c`` over the
vendored DAQP, :mod:`.daqp_c`): the soft rows as DAQP's own soft constraints (no slack variables:
weights w = q, rho = 1 / h on both sides give ``SoftRowsQP``'s exact L1 + L2 penalty), equal to the
Python step's solve to 1e-9 relative along closed loops (tests/test_cgen_rows_qp.py; measured 3e-15
on highway_bump, 3e-12 on the tanh motor against the explicit slack variables); and steps 7-8
together, the actuator rows along a plan with the input map's linearization generated into the same
translation unit, the QP and the re-linearization loop (:mod:`.force_qp`, tests/test_cgen_force_qp.py:
rows and plans equal to the Python step's to <= 3e-12 on highway_bump, the half car and three
nonlinear systems of our own); and step 5, the residual along the plan with the plant's sample
generated into its translation unit (:mod:`.residual`, tests/test_cgen_residual.py: Zr and its
gradient equal to 8e-13 on highway_bump, 4e-12 on the half car); and step 4, the re-discretization
and the re-condensing (:mod:`.condense`, tests/test_cgen_condense.py). All of steps 1-9 for a linear
state map run as one library and one call per step (:mod:`.rows_step`, the controller's engine
``controllers/mpc_df/c_engine_rows.py``); the nonlinear-map counterpart is :mod:`.nonlinear_step`.

Call contract
-------------
``CompiledSoftQP(n, m, soft, lb, ub, q, h, H, g, A, l, u, primal_tol, iter_limit)`` compiles
(once, cached) the vendored DAQP with ``flatmpc_softqp.c`` and sets the problem up; ``solve(g,
H=None, A=None, l=None, u=None) -> (flag, iterations)`` solves after new data (x: :attr:`x`, the
n variables; DAQP's flags: 1 optimal, 2 optimal with a soft row relaxed, < 0 failure),
``penalty(q, h)`` changes the slack weights for the next solve, ``cold()`` forgets the working
set. A is (m, n) row-major, as the controller's ``_A``; infinite bounds are clipped to +-1e30.
"""

from __future__ import annotations

import ctypes

import numpy as np

from flatmpc.cgen.daqp_c import daqp_texts
from flatmpc.cgen.units import template
from flatmpc.errors import ConfigurationError, DimensionError

__all__ = ["SOFTQP_TEXTS", "CompiledSoftQP", "softqp_texts"]

SOFTQP_TEXTS = ("flatmpc_softqp.h", "flatmpc_softqp.c")
"""The soft-row QP's files in ``templates/`` (after the vendored DAQP in a translation unit)."""

_SIZEOF = "\nunsigned long flatmpc_softqp_sizeof(void) { return (unsigned long)sizeof(flatmpc_softqp_t); }\n"

_INF = 1e30
_UPDATE_RINV, _UPDATE_M, _UPDATE_V, _UPDATE_D = 1, 2, 4, 8  # DAQP_UPDATE_* (constants.h)


def softqp_texts() -> list[str]:
    """The vendored DAQP's texts, then the soft-row QP's (one translation unit's order)."""
    return [*daqp_texts(), *(template(n) for n in SOFTQP_TEXTS)]


def _vec(a: np.ndarray | None, n: int, what: str) -> np.ndarray:
    v = np.asarray(a, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise DimensionError(f"CompiledSoftQP: {what} must have {n} entries, received shape {np.shape(a)}.")
    return v


class CompiledSoftQP:
    """The QP of step 8 in C (module docstring).

    Parameters
    ----------
    n, m : int
        Variables and rows.
    soft : numpy.ndarray of bool, shape (m,)
        Which rows are soft.
    lb, ub : numpy.ndarray, shape (n,)
        The box of x (+-inf allowed).
    q, h : numpy.ndarray, shape (n_soft,)
        The slacks' linear and quadratic penalty (finite, > 0).
    H, g, A, l, u : numpy.ndarray
        The first data: H (n, n), g (n,), A (m, n), l and u (m,).
    primal_tol, iter_limit : float, int
        DAQP's settings (the Python backend's ``eps_abs`` and ``max_iter``).
    """

    def __init__(self, n: int, m: int, soft: np.ndarray, lb: np.ndarray, ub: np.ndarray, q: np.ndarray,
                 h: np.ndarray, H: np.ndarray, g: np.ndarray, A: np.ndarray, l: np.ndarray, u: np.ndarray,
                 primal_tol: float, iter_limit: int) -> None:
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        mask = np.asarray(soft, dtype=bool).reshape(-1)
        if mask.shape != (m,):
            raise DimensionError(f"CompiledSoftQP: soft must have {m} entries, received shape {np.shape(soft)}.")
        lib, why = load_library(one_translation_unit(*softqp_texts()) + _SIZEOF, "the soft-row QP (DAQP)")
        if lib is None:
            raise ConfigurationError(f"CompiledSoftQP: {why}")
        lib.flatmpc_softqp_sizeof.restype = ctypes.c_ulong
        ns = int(mask.sum())
        nt = n + m
        self.n, self.m, self.ns = n, m, ns
        self._soft = np.flatnonzero(mask).astype(np.intc)
        self._H = np.array(np.asarray(H, dtype=float).reshape(n, n), order="C")
        self._f = _vec(g, n, "g").copy()
        self._A = np.array(np.asarray(A, dtype=float).reshape(m, n), order="C") if m else np.zeros((1, n))
        self._bu = np.clip(np.concatenate([_vec(ub, n, "ub"), _vec(u, m, "u")]), -_INF, _INF)
        self._bl = np.clip(np.concatenate([_vec(lb, n, "lb"), _vec(l, m, "l")]), -_INF, _INF)
        self._sense = np.zeros(nt, dtype=np.intc)
        self._w, self._rho, self._lam = np.zeros(nt), np.zeros(nt), np.zeros(nt)
        self._ws = np.zeros(int(lib.flatmpc_softqp_sizeof()) // 8 + 2)
        self.x = np.zeros(n)
        """The solution of the last solve (n,), a buffer."""
        self._lib = lib
        vp = ctypes.c_void_p
        self._p = vp(self._ws.ctypes.data)
        self._px = vp(self.x.ctypes.data)
        self._iter = ctypes.c_int()
        self._piter = ctypes.byref(self._iter)
        lib.flatmpc_softqp_bind(self._p, n, m, ns, vp(self._soft.ctypes.data),
                                *(vp(b.ctypes.data) for b in (self._H, self._f, self._A, self._bu, self._bl,
                                                              self._sense, self._w, self._rho, self._lam)),
                                ctypes.c_double(primal_tol), int(iter_limit))
        self._q, self._h = _vec(q, ns, "q").copy(), _vec(h, ns, "h").copy()
        self.cold()

    def solve(self, g: np.ndarray, H: np.ndarray | None = None, A: np.ndarray | None = None,
              l: np.ndarray | None = None, u: np.ndarray | None = None) -> tuple[int, int]:
        """``(DAQP exit flag, iterations)`` of one solve on the new data; the solution in :attr:`x`."""
        n = self.n
        self._f[:] = g
        mask = _UPDATE_V
        if H is not None:
            self._H[:] = H
            mask |= _UPDATE_RINV
        if A is not None:
            self._A[:] = A
            mask |= _UPDATE_M
        if l is not None:
            np.clip(l, -_INF, _INF, out=self._bl[n:])
            mask |= _UPDATE_D
        if u is not None:
            np.clip(u, -_INF, _INF, out=self._bu[n:])
            mask |= _UPDATE_D
        flag = self._lib.flatmpc_softqp_solve(self._p, mask, self._px, self._piter)
        return int(flag), int(self._iter.value)

    def penalty(self, q: np.ndarray, h: np.ndarray) -> None:
        """New slack weights (n_soft,), in effect from the next solve."""
        self._q, self._h = _vec(q, self.ns, "q").copy(), _vec(h, self.ns, "h").copy()
        vp = ctypes.c_void_p
        if not self._lib.flatmpc_softqp_penalty(self._p, vp(self._q.ctypes.data), vp(self._h.ctypes.data)):
            raise ConfigurationError("CompiledSoftQP.penalty: DAQP refused the soft weights (built without them).")

    def cold(self) -> None:
        """DAQP set up again on the current data, every constraint inactive (a cold start)."""
        vp = ctypes.c_void_p
        flag = self._lib.flatmpc_softqp_setup(self._p, vp(self._q.ctypes.data), vp(self._h.ctypes.data))
        if flag < 0:
            raise ConfigurationError(f"CompiledSoftQP: DAQP's setup failed with flag {flag} (H not positive "
                                     "definite, or the soft weights refused). Check the Hessian and the penalty.")

    def __del__(self) -> None:
        lib = getattr(self, "_lib", None)
        if lib is not None:
            lib.flatmpc_softqp_free(self._p)
