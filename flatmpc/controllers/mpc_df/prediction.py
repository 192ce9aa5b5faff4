"""The running prediction of the Python step, and its update when the hold moves.

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`. The running prediction starts as
the constructed one (``problem.terms``, :mod:`.problem`, taken by ``_use_terms``); ``_condense()``
re-condenses it from ``self.hold`` (or the stages' holds) with :func:`~.problem.condense`: Phi, Psi
and the drift Pd, then H, W, F, G, Gd, g0 of ``g = F z + G dbar_pred + Gd dbar + g0`` (quantities
included) and their scaled forms with the decision scaling fixed at construction (``Dv``,
``cost_scale``).

``hold_update_tol`` (``prediction_hold="u"`` only): ``_update_hold(x, dbar)`` at the start of a
Python step evaluates the within-sample feedback K, along the shifted previous plan (one K_i per
stage at the predicted state and input: ``hold_update_along="plan"``, one mapped call; the chain
then varies over the horizon, :func:`~.condensing.varying_prediction`) or at the measured x and the
last applied u (``"state"``), and when it moved by more than the tolerance (relative to the largest
entry of its column, per flat coordinate) from the K in use (the last step's, shifted with the plan), re-discretizes
the chain there (every stage's exponential in one generated call, :class:`~.hold_expm.HoldExponential`, built
in the constructor) and re-condenses: the step function's inputs (Fs, Gs, Gds, K), the state rows,
the reference terms and the QP's Hessian (passed to the backend with this step's solve) follow.
Returns whether it did. In "plan" mode, every step also integrates the plant's sample at the plan's
stages (``_apply_residual``: one mapped RK4 with u held and the previewed disturbance) and adds the
one-sample model's residual there, propagated over the horizon (``_Zr``, with its gradient ``_Gr Zr``
in the step function's g0s and through ``_drift_z`` in the rows): the prediction is then the plant's
zero-order hold at the plan, to second order in the QP's move away from it. Cost measured in
docs/limits.md.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.mpc_df.hold import HoldDiscretization, _window, flat_input_jacobian
from flatmpc.controllers.mpc_df.hold_expm import HoldExponential
from flatmpc.controllers.mpc_df.plan_sample import hermite_basis
from flatmpc.controllers.mpc_df.problem import CondensedProblem, CondensedTerms, condense
from flatmpc.errors import ConfigurationError

__all__ = ["PLAN_BEYOND_LIMITS", "PredictionMixin"]

_RESIDUAL_SUBSTEPS = 4
"""RK4 substeps of the plant's sample in the residual (the simulator's default integration), more where RK4 is
unstable at them on the box (:func:`~.plan_sample.sample_substeps`)."""


PLAN_BEYOND_LIMITS = 1.0
"""How far beyond its input limits a plan may ask, in spans of the limits, for the plant's sample along it
to enter the prediction (:meth:`PredictionMixin._plan_within_limits`; the C step with rows: the same
number in ``flatmpc_rows_step.c``). Measured on highway_bump (+-1.5 kN), whose re-linearized plans ask
up to a few percent beyond the limits: J 9081.5 with one span, 9086.6 with 10 %, 9139 with 1 % (NMPC-IPOPT
9078); the lever's singular start asks 270 spans, an infeasible QP's least-violation plans 1e5."""


class PredictionMixin:
    """Prediction and cost terms of :class:`MPCDFController` (module docstring)."""

    def _init_prediction(self, prob: CondensedProblem) -> None:
        """The running prediction of a new controller: the constructed hold and terms (``prob``, the
        :class:`~.problem.CondensedProblem`), no stage holds, no residual."""
        self.hold = self._hold0 = prob.hold
        self._stage_hold = None  # the chain per stage along the plan, once re-discretized
        self._Zr: np.ndarray | None = None  # the one-sample model's residual along the plan
        self._use_terms(prob.terms)

    def _reset_prediction(self) -> None:
        """Back to the constructed prediction (``reset``): the hold, the stage holds, the residual, the
        feedback compared with, the terms and what follows them (the step function's inputs, the rows)."""
        had_residual = self._Zr is not None
        self._Zr = None
        if self.hold is not self._hold0 or self._stage_hold is not None or had_residual:
            self.hold = self._hold0
            self._stage_hold = None
            self._hold_K = self._initial_hold_K()
            self._use_terms(self.problem.terms)
            self._after_condense()

    def _condense(self) -> None:
        """The running prediction re-condensed from ``self.hold`` (or the stages' holds) with the
        constructed decision scaling (:func:`~.problem.condense`)."""
        h = self._stage_hold or self.hold  # per stage along the plan, or one for the horizon
        self._use_terms(condense(self.ocp, h, self.S, self.Dr, self._Q3, (self.Dv, self.cost_scale),
                                  self._residual))

    def _use_terms(self, t: CondensedTerms) -> None:
        """Make ``t`` the running prediction (``self.terms``, replaced whole, never written into), with the
        Hessian the steps start from (``H``, ``Hs``, ``_W``: the nonlinear path re-linearizes them per step)."""
        self.terms = t
        if t.Ad is not None:  # one chain for the horizon (per-stage holds keep the last one's)
            self.Ad, self.Bd = t.Ad, t.Bd
        if t.Gr is not None:
            self._Gr = t.Gr
        self.H, self.Hs, self._W = t.H, t.Hs, t.W

    # The running prediction's public reads (the condensed prediction and the gradient matrices).
    Phi = property(lambda self: self.terms.Phi, doc="Z = Phi z + Psi V + drift: the free motion (Np*nz, nz).")
    Psi = property(lambda self: self.terms.Psi, doc="The plan's part of Z (Np*nz, Np*nu).")
    F = property(lambda self: self.terms.F, doc="g = F z + G dbar_pred + Gd dbar + g0: F (Np*nu, nz), unscaled.")
    G = property(lambda self: self.terms.G, doc="The preview's gradient matrix (Np*nu, Np*n_dbar), unscaled.")
    Gd = property(lambda self: self.terms.Gd, doc="The current disturbance's gradient matrix, unscaled.")
    g0 = property(lambda self: self.terms.g0, doc="The gradient's constant part, unscaled.")
    Fs = property(lambda self: self.terms.Fs, doc="F scaled (the decision scaling and cost scale).")
    Gs = property(lambda self: self.terms.Gs, doc="G scaled.")
    Gds = property(lambda self: self.terms.Gds, doc="Gd scaled.")
    g0s = property(lambda self: self.terms.g0s, doc="g0 scaled.")

    def _initial_hold_K(self) -> np.ndarray:
        """The K the first update compares with: the constructed one, per stage along the plan."""
        K = self.hold.K
        return np.repeat(K[None], self.Np, axis=0) if self.options.hold_update_along == "plan" else K.copy()

    def _setup_hold_update(self) -> None:
        """The within-sample feedback's Jacobian function for ``hold_update_tol`` (constructor)."""
        self._hold_jac: FastFunction | None = None
        self.state.n_hold_updates = 0  # re-discretizations since the last reset
        if self.options.hold_update_tol is None:
            return
        if not self.linear and (self.linearization != "plan" or self.options.hold_update_along != "plan"):
            raise ConfigurationError(
                f"MPCDFOptions.hold_update_tol: re-discretizing the u-held prediction of {self.system.name!r}'s "
                f"{self.maps.state_map_kind} state map needs linearization='plan' and hold_update_along='plan' "
                f"(received {self.linearization!r}, {self.options.hold_update_along!r}). Set both, or leave "
                "hold_update_tol None (K at the operating point)."
            )
        if not self._varies:  # decided with the problem (.problem.feedback_varies)
            return  # K is constant: nothing to re-discretize
        s, m = self.system, self.maps
        f = flat_input_jacobian(m)
        self._hold_jac = self._reference_function(f)
        self._hold_K = self._initial_hold_K()
        plan = self.options.hold_update_along == "plan"
        # the re-discretization: the stages' exponentials in one generated call (.hold_expm), no scipy per step;
        # built by _hold_exp on first use, at the end of the constructor unless the C step with rows
        # re-discretizes by itself (c_engine._setup_engine)
        self._hold_exp_stages = self.Np if plan else 1
        if plan:  # K at every stage of the predicted plan: mapped calls
            Np = self.Np
            X, V, D = ca.MX.sym("X", s.nx, Np), ca.MX.sym("V", s.nu, Np), ca.MX.sym("D", m.n_dbar, Np)
            pp = ca.MX.sym("p", s.n_p)
            P = ca.repmat(pp, 1, Np)
            U = m.input_map.map(Np, "serial")(X, V, D, P)
            Uk = U  # K at the input the plant holds: the limits clip what the input map asks for
            if self.force_limits:
                Uk = ca.fmin(ca.fmax(U, ca.repmat(ca.DM(self.u_min), 1, Np)), ca.repmat(ca.DM(self.u_max), 1, Np))
            Jx, Jd = f.map(Np, "serial")(X, Uk, D, P)
            g = ca.Function("mpcdf_hold_jac_plan", [X, V, D, pp], [U, Jx, Jd], ["X", "V", "D", "p"], ["U", "Jx", "Jd"])
            self._hold_plan = self._reference_function(g)
            if self._residual:
                self._setup_residual()

    def _setup_residual(self) -> None:
        """The plant's exact sample at the plan's stages (module docstring): a mapped RK4 (4 substeps, more on a
        stiff plant, u held, d the Hermite polynomial of d and its previewed derivatives, or the quadratic through
        three previewed samples when dbar holds d alone)."""
        s, Np, nd = self.system, self.Np, self.system.nd
        x, u, p = ca.SX.sym("x", s.nx), ca.SX.sym("u", s.nu), ca.SX.sym("p", s.n_p)
        K = min(self.maps.n_dbar_orders, 3) if nd else 0
        self._hermite = K >= 2  # d, d' (and d'') at both ends: the Hermite polynomial of the simulator's plant
        Ts = self.options.Ts
        if self._hermite:
            e0, e1 = ca.SX.sym("e0", nd, K), ca.SX.sym("e1", nd, K)  # d^(j) Ts^j at t_k and t_k+1

            def d_of(tau: float) -> ca.SX:
                b0, b1 = hermite_basis(K, tau)
                return sum((b0[j] * e0[:, j] + b1[j] * e1[:, j] for j in range(K)), ca.SX.zeros(nd))

            dsyms = [e0, e1]
        else:  # the quadratic through three previewed samples (the drift's)
            d0, a1, a2 = ca.SX.sym("d0", nd), ca.SX.sym("a1", nd), ca.SX.sym("a2", nd)

            def d_of(tau: float) -> ca.SX:
                return d0 + a1 * tau + a2 * tau**2

            dsyms = [d0, a1, a2]
        n_sub = self._sample_substeps()  # the simulator's 4, more on a stiff plant (.plan_sample)
        h = Ts / n_sub

        def f(xx: ca.SX, tau: float) -> ca.SX:
            return s.f(xx, u, d_of(tau), p)

        xk = x
        for j in range(n_sub):
            t0, tm, t1 = j / n_sub, (j + 0.5) / n_sub, (j + 1) / n_sub
            k1 = f(xk, t0)
            k2 = f(xk + 0.5 * h * k1, tm)
            k3 = f(xk + 0.5 * h * k2, tm)
            k4 = f(xk + h * k3, t1)
            xk = xk + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        one = ca.Function("mpcdf_zoh_sample", [x, u, *dsyms, p], [xk])
        X, U = ca.MX.sym("X", s.nx, Np), ca.MX.sym("U", s.nu, Np)
        dmx = [ca.MX.sym(f"D{i}", d.shape[0], d.shape[1] * Np) for i, d in enumerate(dsyms)]
        pp = ca.MX.sym("p", s.n_p)
        Xn = one.map(Np, "serial")(X, U, *dmx, ca.repmat(pp, 1, Np))
        dnames = [f"D{i}" for i in range(len(dsyms))] if nd else []
        self._sample = self._reference_function(ca.Function("mpcdf_zoh_samples", [X, U, *(dmx if nd else []), pp],
                                                            [Xn], ["X", "U", *dnames, "p"], ["Xn"]))
        self._d_orders = K
        W1, W2 = np.zeros((Np, Np + 1)), np.zeros((Np, Np + 1))  # a1, a2 of stage i from dbar_0..dbar_Np
        for i in range(Np):
            idx, w1, w2 = _window(i, Np)
            W1[i, list(idx)], W2[i, list(idx)] = w1, w2
        self._W12 = (W1, W2)

    def _apply_residual(self, X: np.ndarray, U: np.ndarray, Vp: np.ndarray, Dall: np.ndarray) -> None:
        """Zr and its gradient from the plant's exact sample at the plan's stages (module docstring); ``Dall``
        (Np + 1, n_dbar) is dbar over the horizon, the current one first."""
        Np, nx, nd = self.Np, self.nx, self.system.nd
        f = self._sample
        f.arg["X"][:] = X.T.reshape(f.arg["X"].shape)
        f.arg["U"][:] = U.T.reshape(f.arg["U"].shape)
        W1, W2 = self._W12
        A1, A2 = W1 @ Dall, W2 @ Dall  # (Np, nb): the move of every dbar entry over each sample
        if nd and self._hermite:  # d^(j) Ts^j at both ends of every stage, derivative-major in dbar
            K, Ts = self._d_orders, self.options.Ts
            ends = Dall[:, : K * nd].reshape(Np + 1, K, nd) * (Ts ** np.arange(K))[None, :, None]
            # mapped input (nd, K Np): stage i's (nd, K) block, column j the j-th order
            f.arg["D0"][:] = ends[:-1].transpose(2, 0, 1).reshape(nd, Np * K)
            f.arg["D1"][:] = ends[1:].transpose(2, 0, 1).reshape(nd, Np * K)
        elif nd:
            f.arg["D0"][:] = Dall[:-1, :nd].T
            f.arg["D1"][:] = A1[:, :nd].T
            f.arg["D2"][:] = A2[:, :nd].T
        f()
        # a plan whose samples overflow (least-violation plans of an infeasible QP reach 1e8) gives no residual
        with np.errstate(over="ignore", invalid="ignore"):
            self._residual_offsets(X, Vp, Dall, A1, A2, f.res["Xn"].reshape(nx, Np, order="F").T)

    def _residual_offsets(self, X: np.ndarray, Vp: np.ndarray, Dall: np.ndarray, A1: np.ndarray, A2: np.ndarray,
                          Xn: np.ndarray) -> None:
        """Zr and its gradient from the plant's samples Xn (Np, nx) at the stage starts X (``_apply_residual``)."""
        Np, nx, nu, nb = self.Np, self.nx, self.nu, self.n_dbar
        N = self.N.reshape(nx, nb) if nb else np.zeros((nx, 0))
        zbar = X @ self.M.T + Dall[:-1] @ N.T + self.z_offset
        zexact = Xn @ self.M.T + Dall[1:] @ N.T + self.z_offset
        h = self._stage_hold if self._stage_hold is not None else self.hold
        Ad = h.Ad if h.Ad.ndim == 3 else np.broadcast_to(h.Ad, (Np, nx, nx))
        Bd = h.Bd if h.Bd.ndim == 3 else np.broadcast_to(h.Bd, (Np, nx, nu))
        E = h.E if h.E.ndim == 4 else np.broadcast_to(h.E, (Np, *h.E.shape))
        V = Vp.reshape(Np, nu)
        model = (np.matmul(Ad, zbar[:, :, None])[:, :, 0] + np.matmul(Bd, V[:, :, None])[:, :, 0]
                 + np.matmul(E[:, 0], A1[:, :, None])[:, :, 0] + np.matmul(E[:, 1], A2[:, :, None])[:, :, 0])
        r = zexact - model
        if not np.all(np.isfinite(r)):
            self._Zr = None
            return
        Zr = np.empty((Np, nx))
        Zr[0] = r[0]
        for i in range(1, Np):
            Zr[i] = Ad[i] @ Zr[i - 1] + r[i]
        self._Zr = Zr
        np.matmul(self._Gr, Zr.reshape(-1), out=self._g_res)

    def _update_hold(self, x: np.ndarray, dbar: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> bool:
        """Re-discretize and re-condense at x when K moved by more than ``hold_update_tol`` (module docstring)."""
        if self.options.hold_update_along == "plan":
            return self._update_hold_plan(x, dbar, S, Dr)
        f = self._hold_jac
        f.arg["x"][:] = x
        if self.n_dbar:
            f.arg["dbar"][:] = dbar
        f.arg["u"][:] = self._u_ret if self.state.k else 0.0  # the last applied u (none yet: 0, as at reset)
        f()
        nu, nx = self.nu, self.nx
        jx = f.res["Jx"].reshape(nu, nx, order="F")
        K = jx @ S
        if not np.all(np.isfinite(K)):
            return False  # a singular point: keep the last prediction (the step's guard handles the point)
        if not self._moved(K, self._hold_K):
            return False
        Kd = jx @ Dr + f.res["Jd"].reshape(nu, self.n_dbar, order="F") if self.n_dbar else np.zeros((nu, 0))
        h = self._hold_exp.discretize(K[None], Kd[None])
        if not (np.all(np.isfinite(h.Ad)) and np.all(np.isfinite(h.Bd))):
            return False  # a feedback too steep to discretize: keep the last prediction
        self.hold = HoldDiscretization("u", h.Ad[0], h.Bd[0], h.E[0], h.K[0], h.Kd[0])
        self._recondense(K)
        return True

    def _moved(self, K: np.ndarray, old: np.ndarray) -> bool:
        """Whether K (one, or one per stage) moved from ``old`` by more than ``hold_update_tol``, relative to
        the largest entry of each column: K's columns carry the units of v / z_j, decades apart."""
        ref = np.max(np.abs(old), axis=tuple(range(old.ndim - 1)))
        ref = np.maximum(ref, 1e-12 * float(np.max(ref, initial=0.0)) + 1e-300)
        return float(np.max(np.abs(K - old) / ref)) > self.options.hold_update_tol

    @property
    def _hold_exp(self) -> HoldExponential:
        """The stages' exponentials of the re-discretization (:mod:`.hold_expm`), built on first use."""
        he = self.__dict__.get("_hold_exp_built")
        if he is None:
            # the nonlinear path's C step evaluates the same generated exponential and its squarings, not a
            # re-balancing: the Python step keeps the constructed balancing there, so that both stay one step
            he = HoldExponential(self.maps, self.options.Ts, self._hold0.K, self._hold_exp_stages,
                                 mode=self.options.fast_mode, lazy=self.options.engine != "python",
                                 rebalance=self.linear)
            self._reference_functions.append(he._ff)
            self._hold_exp_built = he
        return he

    def _recondense(self, K: np.ndarray) -> None:
        """After a re-discretization: the condensed terms and their consumers, the QP's Hessian with the next solve."""
        self._hold_K = K
        with np.errstate(over="ignore", invalid="ignore"):  # an overflowing chain: the step's checks catch it
            self._condense()
        self.state.H_moved = True
        self.state.H_pending = True  # the backend gets the new Hessian with this step's solve
        self.state.n_hold_updates += 1
        self._after_condense()

    def _update_hold_plan(self, x: np.ndarray, dbar: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> bool:
        """``hold_update_along="plan"``: K_i at the states and inputs of the shifted previous plan's prediction."""
        Np, nx, nu, nb = self.Np, self.nx, self.nu, self.n_dbar
        z = self.M @ x + self.z_offset + (self.N.reshape(nx, nb) @ dbar if nb else 0.0)
        Vp = self._shifted_plan()
        Z = (self.terms.Phi @ z + self.terms.Psi @ Vp).reshape(Np, nx)
        if nb:  # dbar over the horizon, the current one first: the preview, or the current one held
            Dall = (np.vstack([dbar, self._dpred.reshape(Np, nb)]) if self.preview_model
                    else np.tile(dbar, (Np + 1, 1)))
            if self.terms.Pd is not None:
                Z = Z + self._drift_z(dbar)
        else:
            Dall = np.zeros((Np + 1, 0))
        Xn = Z @ S.T + Dall[1:] @ Dr.T + self._x_off  # x(k+1..k+Np) = S z + Dr dbar + x0
        X = np.vstack([x, Xn[:-1]])  # the stage starts x(k), x(k+1), ..., x(k+Np-1)
        moved = self._stage_feedback(X, Vp, Dall[:-1], S, Dr)
        if self._residual:  # every step: the plan moves even where K does not
            U = self._hold_plan.res["U"].reshape(nu, Np, order="F").T
            if self._plan_within_limits(U):
                self._apply_residual(X, U, Vp, Dall)
            else:
                self._Zr = None
            self._write_g0s()
        return moved

    def _write_g0s(self) -> None:
        """Linear state map: the step's g0s input (the step function's, or the C step's): the constant part,
        the reference terms (:class:`~.references.ReferenceTracker`) and the gradient of the residual along
        the plan."""
        arg = self._g0s_arg
        if self._tracker is not None:
            np.add(self.terms.g0s, self._tracker.g, out=arg)
        else:
            arg[:] = self.terms.g0s
        if self._Zr is not None:
            arg += self._g_res

    def _set_reference_terms(self) -> None:
        """Linear state map: the reference's terms from the running condensed terms, then g0s with them."""
        self._tracker.set_terms(self.terms.WQS, self.Rbar, self.Dv, self.cost_scale)
        self._write_g0s()

    def _refresh_reference_terms(self) -> None:
        """Linear state map: the reference's terms at its moved horizon, then g0s with them."""
        self._tracker.refresh_terms()
        self._write_g0s()

    def _plan_within_limits(self, U: np.ndarray) -> bool:
        """Whether the inputs U (Np, nu) the plan asks for are within the input limits widened by
        :data:`PLAN_BEYOND_LIMITS` of their span on each side.

        The plant's sample along a plan corrects the one-sample model where the plant can follow the plan;
        along one that asks far beyond the limits (the least-violation plan of an infeasible QP, the input
        map near a singular point: 8e4 N against +-150 N) the plant gets the limit, and the sample's
        difference to the model is the plan's infeasibility, not a model error: the residual is left out."""
        if not self.force_limits:
            return True
        tol = PLAN_BEYOND_LIMITS * (self.u_max - self.u_min)
        return bool(np.all((U >= self.u_min - tol) & (U <= self.u_max + tol)))

    def _stage_feedback(self, X: np.ndarray, Vp: np.ndarray, D: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> bool:
        """The within-sample feedback ``K_i = dv/dx_i S_i`` at the stage starts X (Np, nx) of the plan Vp,
        D (Np, n_dbar) the disturbance there, S (nx, nz) and Dr (nx, n_dbar) one for the horizon or one per
        stage (Np, ...); when K moved from the last step's (shifted as the plan) by more than
        ``hold_update_tol``, the chain re-discretized per stage and re-condensed (True). A singular point
        on the plan (K not finite) or a feedback too steep to discretize keeps the last prediction."""
        Np, nx, nu, nb = self.Np, self.nx, self.nu, self.n_dbar
        f = self._hold_plan
        f.arg["X"][:] = X.T.reshape(f.arg["X"].shape)
        f.arg["V"][:] = Vp.reshape(Np, nu).T.reshape(f.arg["V"].shape)
        if nb:
            f.arg["D"][:] = D.T.reshape(f.arg["D"].shape)
        f()
        Jx = f.res["Jx"].reshape(nu, nx, Np, order="F").transpose(2, 0, 1)  # (Np, nu, nx)
        K = Jx @ S
        if not np.all(np.isfinite(K)):
            return False
        old = np.concatenate([self._hold_K[1:], self._hold_K[-1:]])  # last step's stages, shifted as the plan
        if not self._moved(K, old):
            return False
        Jd = f.res["Jd"].reshape(nu, nb, Np, order="F").transpose(2, 0, 1) if nb else np.zeros((Np, nu, 0))
        with np.errstate(over="ignore", invalid="ignore"):
            hold = self._hold_exp.discretize(K, Jx @ Dr + Jd)
        if not (np.all(np.isfinite(hold.Ad)) and np.all(np.isfinite(hold.Bd))):
            return False
        self._stage_hold = hold
        self._recondense(K)
        return True

    def _after_condense(self) -> None:
        """Push the new terms into their consumers (step function inputs, rows, references)."""
        ff = self._step_ff
        if ff is not None:
            a = ff.arg  # a matrix with one row or column has a 1-D buffer
            a["Fs"][:] = self.terms.Fs.reshape(a["Fs"].shape)
            if "Gs" in a:
                a["Gs"][:] = self.terms.Gs.reshape(a["Gs"].shape)
                a["Gds"][:] = self.terms.Gds.reshape(a["Gds"].shape)
            a["K"][:] = -np.linalg.inv(self.Hs).reshape(a["K"].shape)
        if self.n_state_rows and self.linear:
            self._build_state_rows(rescale=False)
        if self._tracker is not None and self.linear:
            self._set_reference_terms()  # writes g0s with the new reference terms
        elif ff is not None:
            self._write_g0s()
        self._pred_cache = None
