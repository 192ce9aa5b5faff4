"""The QP rows of MPC-DF: state constraints and actuator limits (package docstring, "Constraints").

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`. ``_setup_rows()`` (constructor,
after the scaling) allocates A, l, u for the ``n_state_rows`` state rows (soft ones first) and the
``n_force_rows`` actuator rows, builds the constant parts, the soft-row mask and widths and the
constructed QP data ``_qp_problem0``. Per step, ``_state_rows(S, Dr, x, dbar, z)`` and
``_force_rows(S, Dr, x, dbar, z, V=None)`` update the rows in place and return the keyword
arguments of the backend's ``solve``; ``_relinearize`` re-linearizes the actuator rows along the
new plan and re-solves while it moves (not when no actuator row is active and the inputs along the
new plan are within their limits: the re-solve would return the same point, ``_rows_inactive``);
``_violated_rows(res, qp)`` names the hard rows a returned point violates (for the fallback event).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from flatmpc.controllers.mpc_df.monotone_rows import MonotoneRows, monotone_rows
from flatmpc.qp import QPProblem, QPResult
from flatmpc.scenario import Limits

if TYPE_CHECKING:
    from flatmpc.controllers.mpc_df.recovery import StepQP

__all__ = ["RowsMixin"]


class RowsMixin:
    """The QP rows of :class:`MPCDFController`: state constraints and actuator limits (module docstring)."""

    def _setup_rows(self) -> None:
        """The rows, the soft-row mask and widths and the constructed QP data (constructor, after the scaling)."""
        system, o = self.system, self.options
        nu, NU = self.nu, self.NU
        # Rows: state constraints (Np per constraint) and actuator limits (Np*nu).
        ocp = self.ocp  # the rows resolved there, soft ones first (limits_support.SoftRowsQP)
        self._a, self._a_lo, self._a_hi = ocp.row_a, ocp.row_lo, ocp.row_hi
        self.n_state_rows = self._a.shape[0] * o.Np
        self._row_names = [f"{n}[{i + 1}]" for i in range(o.Np) for n in ocp.row_labels]
        self.force_limits, self.u_min, self.u_max = ocp.force_limits, ocp.u_min, ocp.u_max
        self._nK = ocp.n_limit_stages  # stages whose input limits are rows
        self.n_force_rows = self._nK * nu if self.force_limits else 0
        m = self.n_state_rows + self.n_force_rows
        self._A = np.zeros((m, NU))
        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)
        self._row_scale = np.ones(m)
        if self.n_state_rows:
            self._build_state_rows()
        self._rows_exact = False
        self._row_tol = o.qp_settings().eps_abs  # the QP's primal tolerance [scaled row units]
        self._exact_skip = True  # _relinearize skips a re-solve whose point is known (_rows_inactive)
        # the actuator rows' limits: u's, or on a linear map an input map monotone in one affine combination
        # ell of (x, v, dbar) gives exact rows on ell (.monotone_rows)
        self._row_u_min, self._row_u_max = self.u_min, self.u_max
        self.monotone_rows: MonotoneRows | None = None
        if self.force_limits:
            self._rows_exact = self._input_map_is_affine()
            if self.linear and not self._rows_exact:
                g = self._guard
                self.monotone_rows = monotone_rows(
                    self.maps, self.p, self.u_min, self.u_max, ocp.x_lo, ocp.x_hi, self.Np,
                    None if g._check is None else (lambda x, u, d: not g.singular(x, u, d)))
            if self.monotone_rows is not None:
                mr = self.monotone_rows
                self._alpha = self._reference_function(mr.function)
                self._rows_exact = True
                self._row_u_min, self._row_u_max = mr.lo, mr.hi
            else:
                self._alpha = self._reference_function(self._input_linearization_function())
            self._u_min_rows = np.tile(self._row_u_min, self._nK)
            self._u_max_rows = np.tile(self._row_u_max, self._nK)
        self._row_names += ([f"{n}[{i}]" for i in range(self._nK) for n in system.input_names]
                            if self.force_limits else [])
        problem = QPProblem(self.Hs, np.zeros(NU), self._lbs, self._ubs, self._A, self._l, self._u)
        nc, nsc = ocp.row_a.shape[0], ocp.n_soft_rows
        self._soft_mask = np.zeros(m, dtype=bool)
        self._force_scale = None
        # every row's limit width [row unit]: the soft rows' penalty unit, and the all-soft recovery's (.recovery)
        fw = (np.array([Limits.soft_scale(lo, hi) for lo, hi in zip(self._row_u_min, self._row_u_max, strict=True)])
              if self.force_limits else np.zeros(0))
        sw = np.array([Limits.soft_scale(lo, hi) for lo, hi in zip(ocp.row_lo, ocp.row_hi, strict=True)])
        self._row_width = np.concatenate([np.tile(sw, o.Np) if nc else np.zeros(0), np.tile(fw, self._nK)])
        if nsc:
            self._soft_mask[: self.n_state_rows] = np.tile(np.arange(nc) < nsc, o.Np)
        n_hard = ocp.n_hard_stages * nu
        if self.force_limits and n_hard < self.n_force_rows:
            # stages >= input_hard_stages: exact-penalty soft rows in units of the limit's width
            r0 = self.n_state_rows
            self._force_scale = self._row_width[r0:].copy()
            self._row_scale[r0:] = 1.0 / self._force_scale
            self._soft_mask[r0 + n_hard:] = True
        if self._soft_mask.any():
            self._soft_width = self._row_width[self._soft_mask]
        # the constructed QP data, kept to rebuild the backend on reset() (its workspace holds the last data)
        self._qp_problem0 = dataclasses.replace(problem, **{
            k: np.array(getattr(problem, k), copy=True) for k in ("H", "g", "lb", "ub", "A", "l", "u")
            if getattr(problem, k) is not None})

    def _input_map_sx(self) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """``(x, v, dbar, u)``: u = input_map(x, v, dbar, p) on SX symbols (p the system's symbols)."""
        m, s = self.maps, self.system
        x, v, d = ca.SX.sym("x", s.nx), ca.SX.sym("v", s.nu), ca.SX.sym("dbar", m.n_dbar)
        return x, v, d, m.input_map(x, v, d, s.p)

    def _input_map_is_affine(self) -> bool:
        """True when u = input_map(x, v, dbar) is affine in (x, v): its rows are then exact along any
        plan (the prediction is affine in V), and re-linearizing along the new plan would give the
        same rows, so ``_relinearize`` does not re-solve. Decided symbolically (no sampling)."""
        x, v, _, u = self._input_map_sx()
        xv = ca.vertcat(x, v)
        return not ca.depends_on(ca.jacobian(u, xv), xv)

    def _input_linearization_function(self) -> ca.Function:
        s = self.system
        x, v, d, u = self._input_map_sx()
        f = ca.Function("mpcdf_alpha_lin", [x, v, d, s.p], [u, ca.jacobian(u, x), ca.jacobian(u, v)])
        # a serial map over MX: the generated C loops over the stages (its size does not grow with Np;
        # an SX map copies the stage code Np times: 0.31 MB of C at Np = 200 on highway_bump)
        fm = f.map(self.Np, "serial")
        X = ca.MX.sym("X", s.nx, self.Np)
        Vv = ca.MX.sym("V", s.nu, self.Np)
        D = ca.MX.sym("D", self.maps.n_dbar, self.Np)
        P = ca.MX.sym("p", s.n_p)
        U, Jx, Jv = fm(X, Vv, D, ca.repmat(P, 1, self.Np))
        return ca.Function("mpcdf_alpha_lin_map", [X, Vv, D, P], [U, Jx, Jv], ["X", "V", "D", "p"], ["U", "Jx", "Jv"])

    def _build_state_rows(self, rescale: bool = True) -> None:
        """Constant parts of the state-constraint rows (linear maps; rebuilt per step otherwise).

        ``rescale=False`` (a re-condensed prediction, :mod:`.prediction`) keeps the rows' scale, so
        that the soft rows' penalty in the backend stays valid."""
        Np, nx = self.Np, self.nx
        a = self._a
        W3 = self._W.reshape(Np, nx, self.NU)
        rows = np.einsum("cx,ixn->icn", a, W3).reshape(-1, self.NU)  # row (i, c): a_c' W_i
        nr = self.n_state_rows
        if rescale:
            self._row_scale = np.ones(self._A.shape[0])
            scale = np.max(np.abs(rows * self.Dv[None, :]), axis=1)
            scale[scale <= 0] = 1.0
            self._row_scale[:nr] = 1.0 / scale
        self._A[:nr] = rows * self.Dv[None, :] * self._row_scale[:nr, None]
        # offsets: a' (S Phi_i z + c_i) = Kz z + Kd dbar_i
        S3Phi = np.einsum("xy,iyz->ixz", self.S, self.terms.Phi3)
        self._Kz = np.einsum("cx,ixz->icz", a, S3Phi).reshape(nr, nx)
        self._Kd = a @ self.Dr  # (nc, n_dbar)
        # the state map's offset (x = S z + Dr dbar + x0) is constant: it moves the rows' limits
        a_x0 = a @ self._x_off if self.linear else np.zeros(a.shape[0])
        self._lo_rows = np.tile(self._a_lo - a_x0, Np)
        self._hi_rows = np.tile(self._a_hi - a_x0, Np)

    def _state_rows(self, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
                    pred: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """The state rows at this step's prediction (nonlinear maps: ``pred = (W3, free)``, x_i = W3_i V + free_i
        along the plan (.iterated), else the prediction at S with its offsets)."""
        nr, Np = self.n_state_rows, self.Np
        out: dict[str, np.ndarray] = {}
        if self.linear:
            off = self._Kz @ z
            if self.n_dbar:
                d = self._dpred.reshape(Np, self.n_dbar) if self.preview_model else np.tile(dbar, (Np, 1))
                off += (d @ self._Kd.T).reshape(-1)
            if self.terms.Pd is not None or self.pred.Zr is not None:  # the u-held drift (.hold, .prediction)
                off += ((self._drift_z(dbar) @ S.T) @ self._a.T).reshape(-1)
        else:
            W3, free = pred if pred is not None else self._prediction(S, z)
            rows = np.matmul(self._a, W3).reshape(nr, self.NU)  # row (i, c): a_c' W_i
            scale = np.max(np.abs(rows * self.Dv[None, :]), axis=1)
            scale[scale <= 0] = 1.0
            self._row_scale[:nr] = 1.0 / scale
            if self.options.soft_constraints:
                self.qp.set_penalty(*self._soft_weights())  # type: ignore[union-attr]
            self._A[:nr] = rows * self.Dv[None, :] * self._row_scale[:nr, None]
            e = free if pred is not None else free + self._offsets(S, Dr, x, dbar, z, for_cost=False)
            off = (e @ self._a.T).reshape(-1)
            out["A"] = self._A
        rs = self._row_scale[:nr]
        self._l[:nr] = (self._lo_rows - off) * rs
        self._u[:nr] = (self._hi_rows - off) * rs
        out["l"], out["u"] = self._l, self._u
        return out

    def _force_rows(self, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
                    V: np.ndarray | None = None, pred: tuple[np.ndarray, np.ndarray] | None = None,
                    D_start: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Actuator limits linearized along V, by default the shifted previous plan (package docstring); D_start
        (Np, n_dbar): dbar at the stage starts (default: the preview's, or dbar held)."""
        return self._force_rows_from(*self._input_linearization(S, Dr, x, dbar, z, V, pred, D_start))

    def _input_linearization(self, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
                             V: np.ndarray | None = None, pred: tuple[np.ndarray, np.ndarray] | None = None,
                             D_start: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """``(U (Np, nu), Jx (nu, nx, Np), Jv (nu, nu, Np), W3 (Np, nx, NU))``: the input map and its Jacobians
        at the stages of the prediction along V (default: the shifted previous plan; kept as ``_Vlin``); ``pred
        = (W3, free)`` is the prediction x_i = W3_i V + free_i itself (.iterated), else the one at S."""
        Np, nx, nu, NU = self.Np, self.nx, self.nu, self.NU
        if V is not None:
            Vp = V
        else:
            Vp = self._shifted_plan()
        self._Vlin = Vp.copy()
        if pred is not None:
            W3, free = pred
            Xp = free + W3 @ Vp  # x(k+1..k+Np)
        else:
            if self.linear:
                W3, free = self._W.reshape(Np, nx, NU), np.matmul(self.terms.Phi3, z) @ S.T
            else:
                W3, free = self._prediction(S, z)
            Xp = free + W3 @ Vp + self._offsets(S, Dr, x, dbar, z, for_cost=False)
        al = self._alpha
        X = np.vstack([x, Xp[:-1]])  # x(k..k+Np-1)
        al.arg["X"][:] = X.T.reshape(al.arg["X"].shape)
        al.arg["V"][:] = Vp.reshape(Np, nu).T.reshape(al.arg["V"].shape)
        if self.n_dbar:
            if D_start is not None:  # the plant's samples' (.plan_sample)
                D = D_start
            elif self.preview_model:
                D = np.vstack([dbar, self._dpred.reshape(Np, self.n_dbar)[:-1]])
            else:
                D = np.tile(dbar, (Np, 1))
            al.arg["D"][:] = D.T.reshape(al.arg["D"].shape)
        al()
        if self.linear:
            # a stage beyond the input map's domain (a valve past its supply pressure): its states clipped to the
            # maps' box, where the map is verified (a stage inside the box keeps its value: a vertical tangent
            # is the rows' to handle)
            bad = self._stages_not_finite(*self._alpha_outputs())
            Xc = X.copy()
            Xc[bad] = np.clip(X[bad], self._x_lo, self._x_hi)
            if not np.array_equal(Xc, X):
                al.arg["X"][:] = Xc.T.reshape(al.arg["X"].shape)
                al()
        U, Jx, Jv = self._alpha_outputs()
        return U, Jx, Jv, W3

    def _alpha_outputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The last input-map linearization: U (Np, nu), Jx (nu, nx, Np), Jv (nu, nu, Np)."""
        al, Np, nx, nu = self._alpha, self.Np, self.nx, self.nu
        U = al.res["U"].reshape(nu, Np, order="F").T  # (Np, nu)
        # horzcat over the stages of (nu, nx) and (nu, nu) blocks: stage i is [:, :, i]
        Jx = al.res["Jx"].reshape(nu, nx, Np, order="F")
        Jv = al.res["Jv"].reshape(nu, nu, Np, order="F")
        return U, Jx, Jv

    def _stages_not_finite(self, U: np.ndarray, Jx: np.ndarray, Jv: np.ndarray) -> np.ndarray:
        """(Np,) bool: the stages with actuator rows whose input map or Jacobians are not finite."""
        bad = ~(np.all(np.isfinite(U), axis=1) & np.all(np.isfinite(Jx), axis=(0, 1))
                & np.all(np.isfinite(Jv), axis=(0, 1)))
        bad[self._nK :] = False
        return bad

    def _force_rows_from(self, U: np.ndarray, Jx: np.ndarray, Jv: np.ndarray, W3: np.ndarray) -> dict[str, np.ndarray]:
        """The actuator rows from the linearization along ``_Vlin`` (:meth:`_input_linearization`)."""
        Np, nu, NU, Vp = self.Np, self.nu, self.NU, self._Vlin
        nK = self.n_force_rows
        K = self._nK  # only the stages with limit rows (input_limit_stages)
        rows = np.zeros((K, nu, NU))
        if K > 1:  # stage i >= 1: du_i/dx_i dx_i/dV, x_i = W3[i-1] V + ...
            np.matmul(Jx[:, :, 1:K].transpose(2, 0, 1), W3[: K - 1], out=rows[1:])
        idx = np.arange(K)
        rows.reshape(K, nu, Np, nu)[idx, :, idx, :] += Jv[:, :, :K].transpose(2, 0, 1)  # du_i/dv_i
        rows = rows.reshape(nK, NU)
        base = U.reshape(-1)[:nK] - rows @ Vp
        lo = self._u_min_rows - base
        hi = self._u_max_rows - base
        r0 = self.n_state_rows
        As = rows * self.Dv[None, :]
        if self._force_scale is not None:  # fixed: the soft stages' penalty stays constant
            scale = self._force_scale
        else:
            scale = np.max(np.abs(As), axis=1)
            scale[scale <= 0] = 1.0
        self._force_row_div = scale  # actuator row r in the QP = (its u-unit row) / scale[r] (.recovery)
        self._A[r0:] = As / scale[:, None]
        self._l[r0:] = lo / scale
        self._u[r0:] = hi / scale
        return {"A": self._A, "l": self._l, "u": self._u}

    def _relinearize(self, res: QPResult, rows: dict[str, np.ndarray], S: np.ndarray, Dr: np.ndarray,
                     x: np.ndarray, dbar: np.ndarray, z: np.ndarray) -> QPResult:
        """Re-linearize the input limits along the new plan and re-solve while the plan moves."""
        o = self.options
        for _ in range(0 if self._rows_exact else o.relinearize_iter - 1):
            if not res.ok:
                break
            V = self.Dv * res.x
            ref = float(np.max(np.abs(V))) + 1e-12
            if float(np.max(np.abs(V - self._Vlin))) <= o.relinearize_tol * ref:
                break
            inactive = self._exact_skip and self._rows_inactive(res)
            lin = self._input_linearization(S, Dr, x, dbar, z, V)
            if inactive and self._inputs_within_limits(lin[0]):
                break  # the re-solve would return res.x (_rows_inactive)
            rows.update(self._force_rows_from(*lin))
            res = self._solve_qp(rows)
        return res

    def _rows_inactive(self, res: QPResult) -> bool:
        """True when no actuator row is active at ``res.x``: every one's multiplier zero and the row inside
        its bounds by more than the primal tolerance (so none is in an active-set solver's working set).

        Re-linearized along the new plan V = Dv res.x, only these rows change (the cost, the box and the
        state rows stay), and a row linearized along V takes at V the input map's value there: the new rows
        hold at ``res.x`` when the inputs along V are within their limits (:meth:`_inputs_within_limits`).
        Then ``res.x`` with the same multipliers satisfies the KKT conditions of the re-linearized QP (the
        changed rows feasible, their multipliers zero), the unique optimum of a strictly convex QP: the
        re-solve would return it, and ``_relinearize`` skips it (and the rows' rebuild;
        tests/test_mpc_df_relinearize_skip.py re-solves and compares)."""
        r0, tol = self.n_state_rows, self._row_tol
        if np.any(res.y[r0:] != 0.0):
            return False
        s = self._A[r0:] @ res.x
        return bool(np.all((s > self._l[r0:] + tol) & (s < self._u[r0:] - tol)))

    def _inputs_within_limits(self, U: np.ndarray) -> bool:
        """True when the inputs U (Np, nu) of the stages with actuator rows are within their limits."""
        u = U.reshape(-1)[: self.n_force_rows]
        return bool(np.all((u >= self._u_min_rows) & (u <= self._u_max_rows)))

    def _soft_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Slack penalty of the soft rows in the scaled QP's units (QP cost = J / (2 c))."""
        l1, l2 = self.options.soft_penalty
        rs = self._row_scale[self._soft_mask] * self._soft_width  # scaled row units per unit excess / width
        c = self.cost_scale
        return l1 / (2.0 * c * rs), l2 / (c * rs**2)

    def _violated_rows(self, res: QPResult, qp: StepQP) -> str:
        """The names of the rows of the step's QP ``qp`` (a :class:`~.recovery.StepQP`) the returned point
        violates (for the fallback event)."""
        if not self._row_names or not np.all(np.isfinite(res.x)):
            return ""
        r = qp.A @ res.x
        tol = 1e-6 * (1.0 + np.abs(r))
        bad = np.flatnonzero(((qp.l - r > tol) | (r - qp.u > tol)) & ~self._soft_mask)  # soft rows: slack
        if not bad.size:
            return ""
        names = [self._row_names[i] for i in bad[:8]]
        return f"; violated rows {', '.join(names)}" + (f" and {bad.size - 8} more" if bad.size > 8 else "")
