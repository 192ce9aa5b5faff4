"""The nonlinear-state-map path of MPC-DF (steps 1-4 of the package docstring, general case).

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`; reads and writes its
attributes. ``_linearize(x, dbar, z_out)`` writes ``z = to_flat(x, dbar)`` and returns (S, Dr)
of the inverse map there (one FastFunction call); ``_step_general(t, x, dbar, preview)`` is
``step`` for a nonlinear state map: linearize, rebuild the scaled g (and H when S moved by more
than ``hessian_update_tol``, ``_relinearized_terms``), rows, one solve, the input map.
``_prediction(S, z)`` (cached per S) and ``_offsets(...)`` give ``x_i = W3_i V + free_i + c_i``,
also used by the rows (:mod:`.rows`); c_i includes the drift of a u-held prediction
(``_drift_z``, :mod:`.hold`).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from flatmpc.controllers.mpc_df.nonlinear_compiled import step_compiled
from flatmpc.errors import DimensionError

__all__ = ["NonlinearMapMixin"]


class NonlinearMapMixin:
    """The nonlinear-state-map path of :class:`MPCDFController` (module docstring)."""

    def _linearization_function(self) -> ca.Function:
        m, s = self.maps, self.system
        z = m.z_expr
        return ca.Function(
            "mpcdf_flat_lin",
            [s.x, m.dbar, s.p],
            [z, ca.jacobian(z, s.x), ca.jacobian(z, m.dbar)],
            ["x", "dbar", "p"],
            ["z", "Jx", "Jd"],
        )

    def _linearize(self, x: np.ndarray, dbar: np.ndarray, z_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z = to_flat(x, dbar) into z_out, and (S, Dr) of the inverse map at that point."""
        lin = self._lin
        lin.arg["x"][:] = x
        lin.arg["dbar"][:] = dbar
        lin()
        z_out[:] = lin.res["z"]
        Jx = lin.res["Jx"]
        try:
            S = np.linalg.inv(Jx)
        except np.linalg.LinAlgError:
            S = np.full((self.nx, self.nx), np.nan)
        # Jd is (nx, n_dbar); a single dbar column comes back 1-D from the buffer
        Dr = -S @ lin.res["Jd"].reshape(self.nx, self.n_dbar) if self.n_dbar else np.zeros((self.nx, 0))
        return S, Dr

    def _read_preview(self, preview: np.ndarray) -> None:
        """The previewed dbar (Np, n_dbar) into ``_dpred``, or DimensionError naming the shapes."""
        if preview.shape != (self.Np, self.n_dbar):
            raise DimensionError(
                f"{self.name}.step: preview must have shape ({self.Np}, {self.n_dbar}), received "
                f"{preview.shape}; the simulator must honour controller.n_preview."
            )
        self.ws.dpred[:] = preview.reshape(-1)

    def _ref_states(self) -> None:
        """Nonlinear state map: x_ref over the horizon (:meth:`~.references.ReferenceTracker.fill_states`) at
        the prediction's dbar_i: the previewed one (a preview model with dbar), else the held current one."""
        nb = self.n_dbar
        self._tracker.fill_states(self.ws.dpred.reshape(self.Np, nb) if (self.preview_model and nb) else None)

    def _step_general(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """The step of a nonlinear state map: linearize at (x, dbar), rebuild g (and H), solve."""
        if self._nl_call is not None:  # no rows: the same step in one compiled call (.nonlinear_compiled)
            return step_compiled(self, self._nl_call, t, x, dbar, preview)
        # A prediction that overflows over the horizon (a steep re-discretized chain) is caught by the step's
        # finiteness checks (the fallback and its event say so), not by numpy's warnings.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return self._step_iterated(t, x, dbar, preview)

    def _step_iterated(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """``_step_general`` with rows or the iterated linearization, in Python."""
        t0 = time.perf_counter()
        if self._slice_dbar:
            dbar = dbar[: self.n_dbar]
            preview = preview[:, : self.n_dbar]
        z = self.ws.z
        self.state.x_step = x  # the measured state of this step, for the fallback's box test (.apply)
        self.state.dbar_step = dbar
        S, Dr = self._linearize(x, dbar, z)
        if self.preview_model:
            self._read_preview(preview)
        if self._tracker is not None and self._tracker.moved(t, dbar):
            self._ref_states()
        t1 = time.perf_counter()
        self.state.last_unconstrained = False
        self.state.qp_seconds = 0.0
        if self._plan_lin is not None:  # every stage linearized along the plan, iterated (.iterated)
            res = None
            if np.all(np.isfinite(z)):
                from flatmpc.controllers.mpc_df.iterated import iterate

                res, self.state.last_iterations = iterate(self, x, dbar, z, S, Dr)
                self.state.n_iterations += self.state.last_iterations
            t2 = time.perf_counter()
        else:
            gs = self.ws.gs
            H_new = self._relinearized_terms(S, Dr, x, dbar, z, gs)
            rows: dict[str, np.ndarray] = {}
            if self.n_state_rows:
                rows.update(self._state_rows(S, Dr, x, dbar, z))
            if self.force_limits:
                rows.update(self._force_rows(S, Dr, x, dbar, z))
            t2 = time.perf_counter()
            res = None
            if np.isfinite(gs.sum() + z.sum()):
                res = self._solve_qp(rows, H=H_new)
                self.state.last_iterations = 1
                self.state.n_iterations += 1
                if self.force_limits:
                    res = self._relinearize(res, rows, S, Dr, x, dbar, z)
        t3 = time.perf_counter()
        self._apply(t, res)
        u = self._input_map(x, dbar)
        self._finish_u(t, x, dbar, u)
        self.state.u_out = u
        t4 = time.perf_counter()
        if self._profile:  # the iterations solve inside the g update: their backend time is booked as solve
            inner = self.state.qp_seconds if self._plan_lin is not None else 0.0
            self.timing[:] = (t1 - t0, t2 - t1 - inner, t3 - t2 + inner, t4 - t3)
        self.state.last_v = self.ws.v
        self.state.k += 1
        return u

    def _offsets(self, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray, z: np.ndarray,
                 for_cost: bool) -> np.ndarray:
        """c_i (Np, nx): the disturbance/linearization part of x_i = S Z_i + c_i."""
        Np = self.Np
        c = np.zeros((Np, self.nx))
        if not self.linear:
            c += x - S @ z - (Dr @ dbar if self.n_dbar else 0.0)
        elif not for_cost:
            c += self._x_off  # the linear state map's offset (the cost is on z: it regulates to z = 0 without it)
        if self.n_dbar:
            if self.preview_model:
                c += self.ws.dpred.reshape(Np, self.n_dbar) @ Dr.T
            elif not for_cost or (self._tracker is not None and self._tracker.holds_dbar):
                # the paper model's rows, and its cost where x_ref holds dbar: the current dbar held over the horizon
                c += Dr @ dbar
        if self.terms.Pd is not None or self.pred.Zr is not None:  # the u-held drift (.hold), in x through S
            c += self._drift_z(dbar) @ S.T
        return c

    def _drift_z(self, dbar: np.ndarray) -> np.ndarray:
        """(Np, nz): the u-held prediction's drift and the residual along the plan at this step's preview
        (:meth:`~.prediction.RunningPrediction.drift_z`)."""
        return self.pred.drift_z(dbar, self.ws.dpred)

    def _prediction(self, S: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(W3, free) of x(k+i) = W3_i V + free_i + c_i at this step's linearization S (computed once per S).

        W3 (Np, nx, NU) = S Psi_i and free (Np, nx) = S Phi_i z, as matmuls (the three-operand
        einsums they replace took ~2 ms of a 6 ms step at Np = 30).
        """
        cache = self.state.pred_cache
        if cache is not None and cache[0] is S:
            return cache[1], cache[2]
        W3 = np.matmul(S, self.terms.Psi3)
        free = np.matmul(self.terms.Phi3, z) @ S.T
        self.state.pred_cache = (S, W3, free)
        return W3, free

    def _relinearized_terms(self, S: np.ndarray, Dr: np.ndarray, x: np.ndarray, dbar: np.ndarray,
                            z: np.ndarray, gs: np.ndarray) -> np.ndarray | None:
        """Nonlinear state map: scaled g into gs; a new scaled H when S moved (else None)."""
        self.state.pred_cache = None  # a new step: S and z are new
        W3, free = self._prediction(S, z)  # (Np, nx, NU), (Np, nx)
        e = free + self._offsets(S, Dr, x, dbar, z, for_cost=True)
        if self._tracker is not None:
            e -= self._tracker.X  # the predicted states' error to x_ref = from_flat(z_ref, dbar_i)
        build_H = self.hess.moved_from(S, self.options.hessian_update_tol)
        return self._condensed_cost(W3, e, gs, build_H)

    def _condensed_cost(self, W3: np.ndarray, e: np.ndarray, gs: np.ndarray, build_H: bool) -> np.ndarray | None:
        """The condensed cost of ``x_i = W3_i V + e_i`` (e_i the error to the reference without the plan's part):
        the scaled ``g = sum_i W_i' Q_i e_i - Rbar v_ref`` into gs, and with ``build_H`` the Hessian
        ``H = sum_i W_i' Q_i W_i + Rbar``, its scaled form (returned) and W (:class:`~.hessian.RunningHessian`);
        else None."""
        W = W3.reshape(-1, self.NU)
        g = W.T @ np.matmul(self._Q3, e[:, :, None]).reshape(-1)
        if self._tracker is not None:
            g -= self.Rbar @ self._tracker.V
        np.multiply(self.Dv, g, out=gs)
        gs /= self.cost_scale
        if not build_H:
            return None
        H = W.T @ np.matmul(self._Q3, W3).reshape(-1, self.NU) + self.Rbar
        Hs = self.hess.rebuild(W, H, self.Dv, self.cost_scale)
        self.state.H_moved = True
        return Hs
