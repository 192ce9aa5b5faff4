"""The condensed prediction and cost terms of MPC-DF, and their update when the hold moves.

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`. ``_condense()`` (constructor,
after the weights, the quantity matrices and ``self.hold``; again on every update) computes from
``self.hold`` (:mod:`.hold`): Phi, Psi (:mod:`.condensing`) and the drift Pd, then H, W, F, G, Gd,
g0 of ``g = F z + G dbar_pred + Gd dbar + g0`` (quantities included) and their scaled forms with
the decision scaling fixed at construction (``Dv``, ``cost_scale``).

``hold_update_tol`` (``prediction_hold="u"`` only): ``_update_hold(x, dbar)`` at the start of a
Python step evaluates the within-sample feedback K, along the shifted previous plan (one K_i per
stage at the predicted state and input: ``hold_update_along="plan"``, one mapped call; the chain
then varies over the horizon, :func:`~.condensing.varying_prediction`) or at the measured x and the
last applied u (``"state"``), and when it moved by more than the tolerance (relative to the largest
entry of its column, per flat coordinate) from the K in use (the last step's, shifted with the plan), re-discretizes
the chain there and re-condenses: the step function's inputs (Fs, Gs, Gds, K), the state rows,
the reference terms and the QP's Hessian (passed to the backend with this step's solve) follow.
Returns whether it did. Cost measured in docs/limits.md.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.mpc_df.condensing import condensed_prediction, decision_scaling, varying_prediction
from flatmpc.controllers.mpc_df.hold import discretize_feedback, drift_prediction
from flatmpc.errors import ConfigurationError

__all__ = ["PredictionMixin"]


class PredictionMixin:
    """Prediction and cost terms of :class:`MPCDFController` (module docstring)."""

    def _condense(self) -> None:
        """Phi, Psi, Pd, H, W, F, G, Gd, g0 and the scaled terms from ``self.hold`` (module docstring)."""
        o, nx, Np, NU, nb = self.options, self.nx, self.Np, self.NU, self.n_dbar
        h = getattr(self, "_stage_hold", None) or self.hold  # per stage along the plan, or one for the horizon
        if h.Ad.ndim == 3:
            self.Phi, self.Psi = varying_prediction(h.Ad, h.Bd)
        else:
            self.Ad, self.Bd = h.Ad, h.Bd
            self.Phi, self.Psi = condensed_prediction(self.Ad, self.Bd, Np)
        self._Psi3 = self.Psi.reshape(Np, nx, NU)
        self._Phi3 = self.Phi.reshape(Np, nx, nx)
        # the disturbance's change over each sample moves a u-held prediction (only the preview knows it)
        self._Pd = drift_prediction(h.Ad, h.E, Np) if self.preview_model and h.has_drift else None
        # the block-diagonal products stage by stage (kron(I, S) and friends cost ~1 ms at Np = 20)
        S, Dr = self.S, self.Dr
        W3 = np.matmul(S, self._Psi3)  # x_i's sensitivity to V, (Np, nx, NU)
        self._W = W3.reshape(Np * nx, NU)
        WQ = np.matmul(self._Q3, W3).reshape(Np * nx, NU).T  # W' Qbar (Qbar block-diagonal, symmetric)
        H = WQ @ self._W + self.Rbar
        self.F = WQ @ np.matmul(S, self._Phi3).reshape(Np * nx, nx)
        WQ3 = WQ.reshape(NU, Np, nx)
        self.G = np.matmul(WQ3, Dr).reshape(NU, Np * nb)  # W' Qbar blockdiag(Dr)
        self.Gd = np.zeros((NU, nb))  # coefficient of the current dbar (quantities, "preview", the drift)
        self.g0 = np.zeros(NU)  # constant part (quantities with an offset q0)
        if self._Pd is not None:  # x_i += S (Pd [dbar; preview])_i
            GP = WQ @ np.matmul(S, self._Pd.reshape(Np, nx, -1)).reshape(Np * nx, -1)
            self.Gd += GP[:, :nb]
            self.G += GP[:, nb:]
        nq = self.Wq.shape[0]
        if nq:
            # q_k = Cz z_k + Cv v_k (+ Cd dbar_k + q0), z_0 = z: Wq_stack V + Eq z (condensing.quantity_prediction)
            Psi0 = np.concatenate([np.zeros((1, nx, NU)), self._Psi3[:-1]])  # z_0 .. z_{Np-1}
            Phi0 = np.concatenate([np.eye(nx)[None], self._Phi3[:-1]])
            Wq3 = np.matmul(self.Cz, Psi0)  # (Np, nq, NU)
            Wq3.reshape(Np, nq, Np, self.nu)[np.arange(Np), :, np.arange(Np), :] += self.Cv
            WtW3 = np.matmul(self.Wq, Wq3)  # Wbar Wq_stack, stage by stage; its transpose is WtW
            WtW = WtW3.reshape(Np * nq, NU).T
            H = H + WtW @ Wq3.reshape(Np * nq, NU)
            self.F = self.F + WtW @ np.matmul(self.Cz, Phi0).reshape(Np * nq, nx)
            if nb and self.preview_model:  # dbar_0 = dbar, dbar_k = preview[k-1]; the last row enters no q_k
                Gq = np.zeros((NU, (Np + 1) * nb))
                Gq[:, : Np * nb] = np.matmul(WtW.reshape(NU, Np, nq), self.Cd).reshape(NU, Np * nb)
                if self._Pd is not None:  # z_k (k = 1..Np-1) moved by the drift: Cz (Pd [dbar; preview])_k
                    Pd3 = self._Pd.reshape(Np, nx, -1)
                    Gq += WtW[:, nq:] @ np.matmul(self.Cz, Pd3[:-1]).reshape((Np - 1) * nq, -1)
                self.Gd += Gq[:, :nb]
                self.G += Gq[:, nb:]
            self.g0 = WtW @ np.tile(self.q0, Np)
        self.H = 0.5 * (H + H.T)
        if not hasattr(self, "Dv"):  # the decision scaling: once, at construction
            if o.scaling:
                self.Dv, self.cost_scale = decision_scaling(self.H, self.v_min, self.v_max, Np)
            else:
                self.Dv, self.cost_scale = np.ones(NU), 1.0
        dv, c = self.Dv, self.cost_scale
        self.Hs = dv[:, None] * self.H * dv[None, :] / c
        self.Fs = dv[:, None] * self.F / c
        self.Gs = dv[:, None] * self.G / c
        self.Gds = dv[:, None] * self.Gd / c
        self.g0s = dv * self.g0 / c

    def _setup_hold_update(self) -> None:
        """The within-sample feedback's Jacobian function for ``hold_update_tol`` (constructor)."""
        self._hold_jac: FastFunction | None = None
        self.n_hold_updates = 0  # re-discretizations since the last reset
        if self.options.hold_update_tol is None:
            return
        if not self.linear:
            raise ConfigurationError(
                f"MPCDFOptions.hold_update_tol: re-discretizing the u-held prediction per step needs a linear state "
                f"map; {self.system.name!r} has a {self.maps.state_map_kind} one. Leave hold_update_tol None (K at "
                "the operating point), or use NMPC."
            )
        s, m = self.system, self.maps
        x, u, d = ca.SX.sym("x", s.nx), ca.SX.sym("u", s.nu), ca.SX.sym("dbar", m.n_dbar)
        v = m.flat_input(x, u, d, s.p)
        if not ca.depends_on(ca.jacobian(v, x), ca.vertcat(x, u)):  # decided symbolically
            return  # dv/dx is constant (with the linear state map, so is K): nothing to re-discretize
        f = ca.Function("mpcdf_hold_jac", [x, u, d, s.p], [ca.jacobian(v, x), ca.jacobian(v, d)],
                        ["x", "u", "dbar", "p"], ["Jx", "Jd"])
        self._hold_jac = FastFunction(f, mode=self.options.fast_mode)
        self._hold_jac.arg["p"][:] = self.p
        self._hold_K = self.hold.K.copy()
        self._stage_hold = None
        if self.options.hold_update_along == "plan":  # K at every stage of the predicted plan: mapped calls
            Np = self.Np
            X, V, D = ca.MX.sym("X", s.nx, Np), ca.MX.sym("V", s.nu, Np), ca.MX.sym("D", m.n_dbar, Np)
            pp = ca.MX.sym("p", s.n_p)
            P = ca.repmat(pp, 1, Np)
            U = m.input_map.map(Np, "serial")(X, V, D, P)
            Jx, Jd = f.map(Np, "serial")(X, U, D, P)
            g = ca.Function("mpcdf_hold_jac_plan", [X, V, D, pp], [U, Jx, Jd], ["X", "V", "D", "p"], ["U", "Jx", "Jd"])
            self._hold_plan = FastFunction(g, mode=self.options.fast_mode)
            self._hold_plan.arg["p"][:] = self.p
            self._hold_K = np.repeat(self.hold.K[None], Np, axis=0)

    def _update_hold(self, x: np.ndarray, dbar: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> bool:
        """Re-discretize and re-condense at x when K moved by more than ``hold_update_tol`` (module docstring)."""
        if self._stage_hold is not None or self.options.hold_update_along == "plan":
            return self._update_hold_plan(x, dbar, S, Dr)
        f = self._hold_jac
        f.arg["x"][:] = x
        if self.n_dbar:
            f.arg["dbar"][:] = dbar
        f.arg["u"][:] = self._u_ret if self._k else 0.0  # the last applied u (none yet: 0, as at reset)
        f()
        nu, nx = self.nu, self.nx
        jx = f.res["Jx"].reshape(nu, nx, order="F")
        K = jx @ S
        if not np.all(np.isfinite(K)):
            return False  # a singular point: keep the last prediction (the step's guard handles the point)
        # relative per flat coordinate (K's columns carry the units of v / z_j, decades apart)
        ref = np.max(np.abs(self._hold_K), axis=0)
        ref = np.maximum(ref, 1e-12 * float(np.max(ref, initial=0.0)) + 1e-300)
        if float(np.max(np.abs(K - self._hold_K) / ref)) <= self.options.hold_update_tol:
            return False
        Kd = jx @ Dr + f.res["Jd"].reshape(nu, self.n_dbar, order="F") if self.n_dbar else np.zeros((nu, 0))
        self.hold = discretize_feedback(self.maps, self.options.Ts, K, Kd)
        self._hold_K = K
        self._condense()
        self._H_moved = True
        self._H_pending = True  # the backend gets the new Hessian with this step's solve
        self.n_hold_updates += 1
        self._after_condense()
        return True

    def _update_hold_plan(self, x: np.ndarray, dbar: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> bool:
        """``hold_update_along="plan"``: K_i at the states and inputs of the shifted previous plan's prediction."""
        Np, nx, nu, nb = self.Np, self.nx, self.nu, self.n_dbar
        z = self.M @ x + self.z_offset + (self.N.reshape(nx, nb) @ dbar if nb else 0.0)
        Vp = self._shifted_plan()
        Z = (self.Phi @ z + self.Psi @ Vp).reshape(Np, nx)
        if nb:
            D = (np.vstack([dbar, self._dpred.reshape(Np, nb)[:-1]]) if self.preview_model
                 else np.tile(dbar, (Np, 1)))
            if self._Pd is not None:
                Z = Z + self._drift_z(dbar)
        else:
            D = np.zeros((Np, 0))
        Xn = Z @ S.T  # x(k+1..k+Np) = S z + Dr dbar with the previewed dbar (or the current one held)
        if nb:
            Xn = Xn + (self._dpred.reshape(Np, nb) if self.preview_model else D) @ Dr.T
        X = np.vstack([x, Xn[:-1]])  # the stage starts x(k), x(k+1), ..., x(k+Np-1)
        f = self._hold_plan
        f.arg["X"][:] = X.T
        f.arg["V"][:] = Vp.reshape(Np, nu).T
        if nb:
            f.arg["D"][:] = D.T
        f()
        Jx = f.res["Jx"].reshape(nu, nx, Np, order="F").transpose(2, 0, 1)  # (Np, nu, nx)
        K = Jx @ S
        if not np.all(np.isfinite(K)):
            return False  # a singular point on the plan: keep the last prediction (the step's guard acts)
        old = np.concatenate([self._hold_K[1:], self._hold_K[-1:]])  # last step's stages, shifted as the plan
        ref = np.max(np.abs(old), axis=(0, 1))
        ref = np.maximum(ref, 1e-12 * float(np.max(ref, initial=0.0)) + 1e-300)
        if float(np.max(np.abs(K - old) / ref)) <= self.options.hold_update_tol:
            return False
        Jd = f.res["Jd"].reshape(nu, nb, Np, order="F").transpose(2, 0, 1) if nb else np.zeros((Np, nu, 0))
        self._stage_hold = discretize_feedback(self.maps, self.options.Ts, K, Jx @ Dr + Jd)
        self._hold_K = K
        self._condense()
        self._H_moved = True
        self._H_pending = True
        self.n_hold_updates += 1
        self._after_condense()
        return True

    def _after_condense(self) -> None:
        """Push the new terms into their consumers (step function inputs, rows, references)."""
        ff = self._step_ff
        if ff is not None:
            a = ff.arg
            a["Fs"][:] = self.Fs
            if "Gs" in a:
                a["Gs"][:] = self.Gs
                a["Gds"][:] = self.Gds.reshape(a["Gds"].shape)
            a["K"][:] = -np.linalg.inv(self.Hs)
            a["g0s"][:] = self.g0s
        if self.n_state_rows and self.linear:
            self._build_state_rows(rescale=False)
        if self._ref is not None and self.linear:
            self._setup_reference_terms()
        self._pred_cache = None
