"""The QP rows of MPC-DF: state constraints and actuator limits (package docstring, "Constraints").

Call contract
-------------
Two stages, each with one owner. ``row_layout(ocp, guard, make_function) -> RowLayout`` decides once what
the rows are (frozen): the ``n_state_rows`` state rows (soft ones first, stage-major) and the
``n_force_rows`` actuator rows, their names, the soft-row mask and widths, the actuator rows' limits (u's,
or ell's for an input map monotone in one affine combination, :mod:`.monotone_rows`) and whether they are
exact along any plan. ``QPRows(layout, ...)`` holds what the steps write: A, l, u (scaled rows), the row
scale, the state rows' constant parts (linear state maps), the plan the actuator rows were linearized
along and the input map's linearization function. It is written only by its own methods, which take
the prediction as arguments.

Per step (the Python step; the module functions take the controller and read its prediction and plan):
``state_rows(ctrl, S, Dr, x, dbar, z)`` and ``force_rows(ctrl, S, Dr, x, dbar, z, V=None)`` update the
rows in place and return the keyword arguments of the backend's ``solve``; ``relinearize`` re-linearizes
the actuator rows along the new plan and re-solves while it moves (not when no actuator row is active
and the inputs along the new plan are within their limits: the re-solve would return the same point,
:meth:`QPRows.rows_inactive`); :meth:`QPRows.violated_rows` names the hard rows a returned point
violates (for the fallback event).

Shapes (m = n_state_rows + n_force_rows, NU = Np nu): A (m, NU), l, u, row_scale (m,); the layout's
``a`` (nc, nx), ``soft_mask``, ``row_width`` (m,); ``Kz`` (n_state_rows, nz), ``Kd`` (nc, n_dbar).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.mpc_df.monotone_rows import MonotoneRows, monotone_rows
from flatmpc.controllers.mpc_df.ocp import FlatOCP
from flatmpc.qp import QPResult
from flatmpc.scenario import Limits

if TYPE_CHECKING:
    from flatmpc.controllers.input_guard import InputGuard
    from flatmpc.controllers.mpc_df.problem import CondensedProblem
    from flatmpc.controllers.mpc_df.recovery import StepQP

__all__ = ["QPRows", "RowLayout", "force_rows", "input_linearization", "relinearize", "row_layout", "state_rows"]


@dataclasses.dataclass(frozen=True, eq=False)
class RowLayout:
    """What the rows are, decided once (module docstring).

    Attributes
    ----------
    a, lo, hi : numpy.ndarray
        The state constraints ``lo <= a' x_i <= hi`` (nc, nx), (nc,), (nc,), soft ones first.
    n_state_rows, n_force_rows, n_limit_stages : int
        State rows (nc Np), actuator rows (n_limit_stages nu) and the stages whose input limits are rows.
    force_limits : bool
        The input limits are QP rows.
    u_min, u_max : numpy.ndarray or None
        The input limits (nu,) [unit(u)].
    row_u_min, row_u_max : numpy.ndarray or None
        The actuator rows' limits (nu,): u's, or ell's of :class:`~.monotone_rows.MonotoneRows`.
    u_min_rows, u_max_rows : numpy.ndarray or None
        Those tiled over the limit stages (n_force_rows,).
    names : tuple of str
        Every row's name (``"travel[3]"``, ``"F[0]"``).
    soft_mask : numpy.ndarray
        (m,) bool: the soft rows.
    row_width : numpy.ndarray
        (m,) every row's limit width [row unit]: the soft rows' penalty unit and the recovery's.
    soft_width : numpy.ndarray or None
        The soft rows' widths.
    force_scale : numpy.ndarray or None
        The actuator rows' fixed scale where some stages are soft (their penalty stays constant).
    exact : bool
        The actuator rows are exact along any plan (an affine or monotone input map): no re-linearization.
    row_tol : float
        The QP's primal tolerance [scaled row units].
    monotone : MonotoneRows or None
        The exact rows of a monotone input map.
    """

    a: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    n_state_rows: int
    n_force_rows: int
    n_limit_stages: int
    force_limits: bool
    u_min: np.ndarray | None
    u_max: np.ndarray | None
    row_u_min: np.ndarray | None
    row_u_max: np.ndarray | None
    u_min_rows: np.ndarray | None
    u_max_rows: np.ndarray | None
    names: tuple[str, ...]
    soft_mask: np.ndarray
    row_width: np.ndarray
    soft_width: np.ndarray | None
    force_scale: np.ndarray | None
    exact: bool
    row_tol: float
    monotone: MonotoneRows | None

    @property
    def m(self) -> int:
        """All rows."""
        return self.n_state_rows + self.n_force_rows


def _input_map_sx(ocp: FlatOCP) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """``(x, v, dbar, u)``: u = input_map(x, v, dbar, p) on SX symbols (p the system's symbols)."""
    m, s = ocp.maps, ocp.system
    x, v, d = ca.SX.sym("x", s.nx), ca.SX.sym("v", s.nu), ca.SX.sym("dbar", m.n_dbar)
    return x, v, d, m.input_map(x, v, d, s.p)


def input_map_is_affine(ocp: FlatOCP) -> bool:
    """True when u = input_map(x, v, dbar) is affine in (x, v): its rows are then exact along any plan (the
    prediction is affine in V), and re-linearizing along the new plan would give the same rows, so
    :func:`relinearize` does not re-solve. Decided symbolically (no sampling)."""
    x, v, _, u = _input_map_sx(ocp)
    xv = ca.vertcat(x, v)
    return not ca.depends_on(ca.jacobian(u, xv), xv)


def input_linearization_function(ocp: FlatOCP) -> ca.Function:
    """``(X (nx, Np), V (nu, Np), D (n_dbar, Np), p) -> U, Jx, Jv``: the input map and its Jacobians per stage."""
    s, Np = ocp.system, ocp.Np
    x, v, d, u = _input_map_sx(ocp)
    f = ca.Function("mpcdf_alpha_lin", [x, v, d, s.p], [u, ca.jacobian(u, x), ca.jacobian(u, v)])
    # a serial map over MX: the generated C loops over the stages (its size does not grow with Np;
    # an SX map copies the stage code Np times: 0.31 MB of C at Np = 200 on highway_bump)
    fm = f.map(Np, "serial")
    X = ca.MX.sym("X", s.nx, Np)
    Vv = ca.MX.sym("V", s.nu, Np)
    D = ca.MX.sym("D", ocp.maps.n_dbar, Np)
    P = ca.MX.sym("p", s.n_p)
    U, Jx, Jv = fm(X, Vv, D, ca.repmat(P, 1, Np))
    return ca.Function("mpcdf_alpha_lin_map", [X, Vv, D, P], [U, Jx, Jv], ["X", "V", "D", "p"], ["U", "Jx", "Jv"])


def row_layout(ocp: FlatOCP, guard: InputGuard) -> RowLayout:
    """The rows of ``ocp`` (module docstring); ``guard`` the controller's singularity guard (the monotone rows'
    singular ends)."""
    o, nu, Np = ocp.options, ocp.nu, ocp.Np
    nc = ocp.row_a.shape[0]
    n_state_rows = nc * Np
    force_limits = bool(ocp.force_limits)
    nK = ocp.n_limit_stages
    n_force_rows = nK * nu if force_limits else 0
    m = n_state_rows + n_force_rows
    names = [f"{n}[{i + 1}]" for i in range(Np) for n in ocp.row_labels]
    exact = False
    row_u_min, row_u_max = ocp.u_min, ocp.u_max
    mono: MonotoneRows | None = None
    u_min_rows = u_max_rows = None
    if force_limits:
        exact = input_map_is_affine(ocp)
        if ocp.linear and not exact:
            mono = monotone_rows(ocp.maps, ocp.p, ocp.u_min, ocp.u_max, ocp.x_lo, ocp.x_hi, Np,
                                 None if guard._check is None else (lambda x, u, d: not guard.singular(x, u, d)))
        if mono is not None:
            exact = True
            row_u_min, row_u_max = mono.lo, mono.hi
        u_min_rows, u_max_rows = np.tile(row_u_min, nK), np.tile(row_u_max, nK)
        names += [f"{n}[{i}]" for i in range(nK) for n in ocp.system.input_names]
    nsc = ocp.n_soft_rows
    soft_mask = np.zeros(m, dtype=bool)
    fw = (np.array([Limits.soft_scale(lo, hi) for lo, hi in zip(row_u_min, row_u_max, strict=True)])
          if force_limits else np.zeros(0))
    sw = np.array([Limits.soft_scale(lo, hi) for lo, hi in zip(ocp.row_lo, ocp.row_hi, strict=True)])
    row_width = np.concatenate([np.tile(sw, Np) if nc else np.zeros(0), np.tile(fw, nK)])
    if nsc:
        soft_mask[:n_state_rows] = np.tile(np.arange(nc) < nsc, Np)
    n_hard = ocp.n_hard_stages * nu
    force_scale = None
    if force_limits and n_hard < n_force_rows:
        # stages >= input_hard_stages: exact-penalty soft rows in units of the limit's width
        force_scale = row_width[n_state_rows:].copy()
        soft_mask[n_state_rows + n_hard:] = True
    return RowLayout(
        a=ocp.row_a, lo=ocp.row_lo, hi=ocp.row_hi, n_state_rows=n_state_rows, n_force_rows=n_force_rows,
        n_limit_stages=nK, force_limits=force_limits, u_min=ocp.u_min, u_max=ocp.u_max, row_u_min=row_u_min,
        row_u_max=row_u_max, u_min_rows=u_min_rows, u_max_rows=u_max_rows, names=tuple(names), soft_mask=soft_mask,
        row_width=row_width, soft_width=row_width[soft_mask] if soft_mask.any() else None, force_scale=force_scale,
        exact=exact, row_tol=o.qp_settings().eps_abs, monotone=mono)


class QPRows:
    """The rows the steps write (module docstring): the one owner of A, l, u and the row scale.

    Parameters
    ----------
    layout : RowLayout
        What the rows are.
    problem : CondensedProblem
        What was computed once: the constructed prediction (W, Phi3), the state map's linearization S, Dr and
        offset ``x_off`` (x = S z + Dr dbar + x0), the decision scaling Dv.
    make_function : callable
        ``make_function(f) -> FastFunction``: the controller's per-step Functions (the input map's
        linearization along the plan).
    """

    def __init__(self, layout: RowLayout, problem: CondensedProblem,
                 make_function: Callable[[ca.Function], FastFunction]) -> None:
        self.layout = L = layout
        self._problem = problem
        ocp = problem.ocp
        self._Np, self._nx, self._nu, self._NU = ocp.Np, ocp.nx, ocp.nu, ocp.NU
        self._Dv = problem.Dv
        m = L.m
        self.A = np.zeros((m, ocp.NU))
        self.l = np.full(m, -np.inf)
        self.u = np.full(m, np.inf)
        self.row_scale = np.ones(m)
        self.Vlin: np.ndarray | None = None  # the plan the actuator rows were linearized along
        self.force_row_div: np.ndarray | None = None  # actuator row r in the QP = (its u-unit row) / div[r]
        self.exact_skip = True  # relinearize skips a re-solve whose point is known (rows_inactive)
        if L.n_state_rows:
            self.build_state_rows(problem.terms.W, problem.terms.Phi3)
        if L.force_scale is not None:
            self.row_scale[L.n_state_rows:] = 1.0 / L.force_scale
        self.alpha: FastFunction | None = None  # the input map's linearization along the plan (actuator rows)
        if L.force_limits:
            self.alpha = make_function(L.monotone.function if L.monotone is not None
                                       else input_linearization_function(ocp))

    def build_state_rows(self, W: np.ndarray, Phi3: np.ndarray, rescale: bool = True) -> None:
        """Constant parts of the state-constraint rows of the prediction W (Np nx, NU), Phi3 (Np, nz, nz) at the
        constructed S, Dr (linear maps; rebuilt per step otherwise).

        ``rescale=False`` (a re-condensed prediction, :mod:`.prediction`) keeps the rows' scale, so that the
        soft rows' penalty in the backend stays valid."""
        L, Np, nx, NU, Dv = self.layout, self._Np, self._nx, self._NU, self._Dv
        S, Dr, x_off = self._problem.S, self._problem.Dr, self._problem.x_off
        a = L.a
        W3 = W.reshape(Np, nx, NU)
        rows = np.einsum("cx,ixn->icn", a, W3).reshape(-1, NU)  # row (i, c): a_c' W_i
        nr = L.n_state_rows
        if rescale:
            self.row_scale = np.ones(self.A.shape[0])
            scale = np.max(np.abs(rows * Dv[None, :]), axis=1)
            scale[scale <= 0] = 1.0
            self.row_scale[:nr] = 1.0 / scale
        self.A[:nr] = rows * Dv[None, :] * self.row_scale[:nr, None]
        # offsets: a' (S Phi_i z + c_i) = Kz z + Kd dbar_i
        S3Phi = np.einsum("xy,iyz->ixz", S, Phi3)
        self.Kz = np.einsum("cx,ixz->icz", a, S3Phi).reshape(nr, nx)
        self.Kd = a @ Dr  # (nc, n_dbar)
        # the state map's offset (x = S z + Dr dbar + x0) is constant: it moves the rows' limits
        a_x0 = a @ x_off if x_off is not None else np.zeros(a.shape[0])
        self.lo_rows = np.tile(L.lo - a_x0, Np)
        self.hi_rows = np.tile(L.hi - a_x0, Np)

    def set_state_matrix(self, W3: np.ndarray) -> None:
        """The state rows of the prediction x_i = W3_i V + ... (W3 (Np, nx, NU); nonlinear maps, per step),
        rescaled."""
        nr, Dv = self.layout.n_state_rows, self._Dv
        rows = np.matmul(self.layout.a, W3).reshape(nr, self._NU)  # row (i, c): a_c' W_i
        scale = np.max(np.abs(rows * Dv[None, :]), axis=1)
        scale[scale <= 0] = 1.0
        self.row_scale[:nr] = 1.0 / scale
        self.A[:nr] = rows * Dv[None, :] * self.row_scale[:nr, None]

    def set_state_limits(self, off: np.ndarray) -> None:
        """The state rows' limits at the offsets ``off`` (n_state_rows,) of a' x_i without the plan's part."""
        nr = self.layout.n_state_rows
        rs = self.row_scale[:nr]
        self.l[:nr] = (self.lo_rows - off) * rs
        self.u[:nr] = (self.hi_rows - off) * rs

    def alpha_outputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The last input-map linearization: U (Np, nu), Jx (nu, nx, Np), Jv (nu, nu, Np)."""
        al, Np, nx, nu = self.alpha, self._Np, self._nx, self._nu
        U = al.res["U"].reshape(nu, Np, order="F").T  # (Np, nu)
        # horzcat over the stages of (nu, nx) and (nu, nu) blocks: stage i is [:, :, i]
        Jx = al.res["Jx"].reshape(nu, nx, Np, order="F")
        Jv = al.res["Jv"].reshape(nu, nu, Np, order="F")
        return U, Jx, Jv

    def stages_not_finite(self, U: np.ndarray, Jx: np.ndarray, Jv: np.ndarray) -> np.ndarray:
        """(Np,) bool: the stages with actuator rows whose input map or Jacobians are not finite."""
        bad = ~(np.all(np.isfinite(U), axis=1) & np.all(np.isfinite(Jx), axis=(0, 1))
                & np.all(np.isfinite(Jv), axis=(0, 1)))
        bad[self.layout.n_limit_stages :] = False
        return bad

    def force_rows_from(self, U: np.ndarray, Jx: np.ndarray, Jv: np.ndarray, W3: np.ndarray) -> dict[str, np.ndarray]:
        """The actuator rows from the linearization along ``Vlin`` (:func:`input_linearization`)."""
        L = self.layout
        Np, nu, NU, Vp = self._Np, self._nu, self._NU, self.Vlin
        nK = L.n_force_rows
        K = L.n_limit_stages  # only the stages with limit rows (input_limit_stages)
        rows = np.zeros((K, nu, NU))
        if K > 1:  # stage i >= 1: du_i/dx_i dx_i/dV, x_i = W3[i-1] V + ...
            np.matmul(Jx[:, :, 1:K].transpose(2, 0, 1), W3[: K - 1], out=rows[1:])
        idx = np.arange(K)
        rows.reshape(K, nu, Np, nu)[idx, :, idx, :] += Jv[:, :, :K].transpose(2, 0, 1)  # du_i/dv_i
        rows = rows.reshape(nK, NU)
        base = U.reshape(-1)[:nK] - rows @ Vp
        lo = L.u_min_rows - base
        hi = L.u_max_rows - base
        r0 = L.n_state_rows
        As = rows * self._Dv[None, :]
        if L.force_scale is not None:  # fixed: the soft stages' penalty stays constant
            scale = L.force_scale
        else:
            scale = np.max(np.abs(As), axis=1)
            scale[scale <= 0] = 1.0
        self.force_row_div = scale  # actuator row r in the QP = (its u-unit row) / scale[r] (.recovery)
        self.A[r0:] = As / scale[:, None]
        self.l[r0:] = lo / scale
        self.u[r0:] = hi / scale
        return {"A": self.A, "l": self.l, "u": self.u}

    def rows_inactive(self, res: QPResult) -> bool:
        """True when no actuator row is active at ``res.x``: every one's multiplier zero and the row inside
        its bounds by more than the primal tolerance (so none is in an active-set solver's working set).

        Re-linearized along the new plan V = Dv res.x, only these rows change (the cost, the box and the
        state rows stay), and a row linearized along V takes at V the input map's value there: the new rows
        hold at ``res.x`` when the inputs along V are within their limits (:meth:`inputs_within_limits`).
        Then ``res.x`` with the same multipliers satisfies the KKT conditions of the re-linearized QP (the
        changed rows feasible, their multipliers zero), the unique optimum of a strictly convex QP: the
        re-solve would return it, and :func:`relinearize` skips it (and the rows' rebuild;
        tests/test_mpc_df_relinearize_skip.py re-solves and compares)."""
        r0, tol = self.layout.n_state_rows, self.layout.row_tol
        if np.any(res.y[r0:] != 0.0):
            return False
        s = self.A[r0:] @ res.x
        return bool(np.all((s > self.l[r0:] + tol) & (s < self.u[r0:] - tol)))

    def inputs_within_limits(self, U: np.ndarray) -> bool:
        """True when the inputs U (Np, nu) of the stages with actuator rows are within their limits."""
        L = self.layout
        u = U.reshape(-1)[: L.n_force_rows]
        return bool(np.all((u >= L.u_min_rows) & (u <= L.u_max_rows)))

    def soft_weights(self, soft_penalty: tuple[float, float], cost_scale: float) -> tuple[np.ndarray, np.ndarray]:
        """Slack penalty of the soft rows in the scaled QP's units (QP cost = J / (2 c)); ``soft_penalty``
        the options' (l1, l2) per unit of the row's width."""
        l1, l2 = soft_penalty
        L = self.layout
        rs = self.row_scale[L.soft_mask] * L.soft_width  # scaled row units per unit excess / width
        c = cost_scale
        return l1 / (2.0 * c * rs), l2 / (c * rs**2)

    def violated_rows(self, res: QPResult, qp: StepQP) -> str:
        """The names of the rows of the step's QP ``qp`` (a :class:`~.recovery.StepQP`) the returned point
        violates (for the fallback event)."""
        names_all = self.layout.names
        if not names_all or not np.all(np.isfinite(res.x)):
            return ""
        r = qp.A @ res.x
        tol = 1e-6 * (1.0 + np.abs(r))
        bad = np.flatnonzero(((qp.l - r > tol) | (r - qp.u > tol)) & ~self.layout.soft_mask)  # soft rows: slack
        if not bad.size:
            return ""
        names = [names_all[i] for i in bad[:8]]
        return f"; violated rows {', '.join(names)}" + (f" and {bad.size - 8} more" if bad.size > 8 else "")


def state_rows(ctrl: Any, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
               pred: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The state rows at this step's prediction of ``ctrl`` (nonlinear maps: ``pred = (W3, free)``,
    x_i = W3_i V + free_i along the plan (.iterated), else the prediction at S with its offsets)."""
    rows = ctrl.rows
    Np = ctrl.Np
    out: dict[str, np.ndarray] = {}
    if ctrl.linear:
        off = rows.Kz @ z
        if ctrl.n_dbar:
            d = ctrl.ws.dpred.reshape(Np, ctrl.n_dbar) if ctrl.preview_model else np.tile(dbar, (Np, 1))
            off += (d @ rows.Kd.T).reshape(-1)
        if ctrl.terms.Pd is not None or ctrl.pred.Zr is not None:  # the u-held drift (.hold, .prediction)
            off += ((ctrl._drift_z(dbar) @ S.T) @ rows.layout.a.T).reshape(-1)
    else:
        W3, free = pred if pred is not None else ctrl._prediction(S, z)
        rows.set_state_matrix(W3)
        if ctrl.options.soft_constraints:
            ctrl.qp.set_penalty(*ctrl._soft_weights())
        e = free if pred is not None else free + ctrl._offsets(S, Dr, x, dbar, z, for_cost=False)
        off = (e @ rows.layout.a.T).reshape(-1)
        out["A"] = rows.A
    rows.set_state_limits(off)
    out["l"], out["u"] = rows.l, rows.u
    return out


def force_rows(ctrl: Any, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
               V: np.ndarray | None = None, pred: tuple[np.ndarray, np.ndarray] | None = None,
               D_start: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Actuator limits linearized along V, by default the shifted previous plan (package docstring); D_start
    (Np, n_dbar): dbar at the stage starts (default: the preview's, or dbar held)."""
    return ctrl.rows.force_rows_from(*input_linearization(ctrl, S, Dr, x, dbar, z, V, pred, D_start))


def input_linearization(ctrl: Any, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
                        V: np.ndarray | None = None, pred: tuple[np.ndarray, np.ndarray] | None = None,
                        D_start: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """``(U (Np, nu), Jx (nu, nx, Np), Jv (nu, nu, Np), W3 (Np, nx, NU))``: the input map and its Jacobians at
    the stages of the prediction along V (default: the shifted previous plan; kept as ``rows.Vlin``); ``pred =
    (W3, free)`` is the prediction x_i = W3_i V + free_i itself (.iterated), else the one at S."""
    rows = ctrl.rows
    Np, nx, nu, NU = ctrl.Np, ctrl.nx, ctrl.nu, ctrl.NU
    Vp = V if V is not None else ctrl._shifted_plan()
    rows.Vlin = Vp.copy()
    if pred is not None:
        W3, free = pred
        Xp = free + W3 @ Vp  # x(k+1..k+Np)
    else:
        if ctrl.linear:
            W3, free = ctrl.hess.W.reshape(Np, nx, NU), np.matmul(ctrl.terms.Phi3, z) @ S.T
        else:
            W3, free = ctrl._prediction(S, z)
        Xp = free + W3 @ Vp + ctrl._offsets(S, Dr, x, dbar, z, for_cost=False)
    al = rows.alpha
    X = np.vstack([x, Xp[:-1]])  # x(k..k+Np-1)
    al.arg["X"][:] = X.T.reshape(al.arg["X"].shape)
    al.arg["V"][:] = Vp.reshape(Np, nu).T.reshape(al.arg["V"].shape)
    if ctrl.n_dbar:
        if D_start is not None:  # the plant's samples' (.plan_sample)
            D = D_start
        elif ctrl.preview_model:
            D = np.vstack([dbar, ctrl.ws.dpred.reshape(Np, ctrl.n_dbar)[:-1]])
        else:
            D = np.tile(dbar, (Np, 1))
        al.arg["D"][:] = D.T.reshape(al.arg["D"].shape)
    al()
    if ctrl.linear:
        # a stage beyond the input map's domain (a valve past its supply pressure): its states clipped to the
        # maps' box, where the map is verified (a stage inside the box keeps its value: a vertical tangent
        # is the rows' to handle)
        bad = rows.stages_not_finite(*rows.alpha_outputs())
        Xc = X.copy()
        Xc[bad] = np.clip(X[bad], ctrl._x_lo, ctrl._x_hi)
        if not np.array_equal(Xc, X):
            al.arg["X"][:] = Xc.T.reshape(al.arg["X"].shape)
            al()
    U, Jx, Jv = rows.alpha_outputs()
    return U, Jx, Jv, W3


def relinearize(ctrl: Any, res: QPResult, out: dict[str, np.ndarray], S: np.ndarray, Dr: np.ndarray,
                x: np.ndarray, dbar: np.ndarray, z: np.ndarray) -> QPResult:
    """Re-linearize the input limits along the new plan and re-solve while the plan moves (``out``: the rows'
    keyword arguments of the solve, updated)."""
    o, rows = ctrl.options, ctrl.rows
    for _ in range(0 if rows.layout.exact else o.relinearize_iter - 1):
        if not res.ok:
            break
        V = ctrl.Dv * res.x
        ref = float(np.max(np.abs(V))) + 1e-12
        if float(np.max(np.abs(V - rows.Vlin))) <= o.relinearize_tol * ref:
            break
        inactive = rows.exact_skip and rows.rows_inactive(res)
        lin = input_linearization(ctrl, S, Dr, x, dbar, z, V)
        if inactive and rows.inputs_within_limits(lin[0]):
            break  # the re-solve would return res.x (QPRows.rows_inactive)
        out.update(rows.force_rows_from(*lin))
        res = ctrl._solve_qp(out)
    return res
