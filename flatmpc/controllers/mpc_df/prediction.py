"""The running prediction of MPC-DF's Python step: :class:`RunningPrediction`, its one owner.

Call contract
-------------
``RunningPrediction(ocp, problem, fast_mode=..., lazy=..., substeps=...)`` holds what the steps
change of the prediction and nothing else: the hold in use (``hold``, or one per stage along the plan,
``stage_hold``), the within-sample feedback it was discretized at (``hold_K``), the one-sample model's
residual along the plan (``Zr``, with its gradient ``g_res``) and the condensed terms (``terms``, a
frozen :class:`~.problem.CondensedTerms` replaced whole, never written into). It starts as the
constructed prediction (``problem.terms``) and ``reset()`` returns to it. It reads the frozen
:class:`~.ocp.FlatOCP` and :class:`~.problem.CondensedProblem` and writes no other object: a method
that re-condensed returns True, and the controller then passes the new terms on to their consumers
(the step function's inputs, the rows, the reference terms, the QP's Hessian).

``hold_update_tol`` (``prediction_hold="u"`` only): ``update_at_state(x, dbar, S, Dr, u_last)`` or
``update_along_plan(x, dbar, S, Dr, Vp, dpred)`` at the start of a Python step evaluates the
within-sample feedback K, along the shifted previous plan Vp (one K_i per stage at the predicted
state and input: ``hold_update_along="plan"``, one mapped call; the chain then varies over the
horizon, :func:`~.condensing.varying_prediction`) or at the measured x and the last applied u
(``"state"``), and when it moved by more than the tolerance (relative to the largest entry of its
column, per flat coordinate) from the K in use (the last step's, shifted with the plan),
re-discretizes the chain there (every stage's exponential in one generated call,
:class:`~.hold_expm.HoldExponential`, built on first use) and re-condenses with the constructed
decision scaling (:func:`~.problem.condense`). In "plan" mode, every step also integrates the plant's
sample at the plan's stages (``apply_residual``: one mapped RK4 with u held and the previewed
disturbance) and adds the one-sample model's residual there, propagated over the horizon (``Zr``,
with its gradient ``Gr Zr`` in the step's g0s and in the rows' drift): the prediction is then the
plant's zero-order hold at the plan, to second order in the QP's move away from it. Cost measured in
docs/limits.md.

Shapes: ``hold_K`` (Np, nu, nz) along the plan, (nu, nz) at the state; ``Zr`` (Np, nz); ``g_res``
(Np nu,); the stage starts ``X`` (Np, nx), the plan ``Vp`` (Np nu,), ``Dall`` (Np + 1, n_dbar).
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.mpc_df.hold import HoldDiscretization, _window, flat_input_jacobian
from flatmpc.controllers.mpc_df.hold_expm import HoldExponential
from flatmpc.controllers.mpc_df.ocp import FlatOCP
from flatmpc.controllers.mpc_df.plan_sample import hermite_basis
from flatmpc.controllers.mpc_df.problem import CondensedProblem, CondensedTerms, condense

__all__ = ["PLAN_BEYOND_LIMITS", "RunningPrediction"]


PLAN_BEYOND_LIMITS = 1.0
"""How far beyond its input limits a plan may ask, in spans of the limits, for the plant's sample along it
to enter the prediction (:meth:`RunningPrediction.plan_within_limits`; the C step with rows: the same
number in ``flatmpc_rows_step.c``). Measured on highway_bump (+-1.5 kN), whose re-linearized plans ask
up to a few percent beyond the limits: J 9081.5 with one span, 9086.6 with 10 %, 9139 with 1 % (NMPC-IPOPT
9078); the lever's singular start asks 270 spans, an infeasible QP's least-violation plans 1e5."""


class RunningPrediction:
    """The running prediction of an MPC-DF controller and its update when the hold moves (module docstring).

    Parameters
    ----------
    ocp : FlatOCP
        What is asked (frozen).
    problem : CondensedProblem
        What was computed once from it (frozen): the constructed hold and terms.
    fast_mode : str
        The FastFunctions' evaluation path (``MPCDFOptions.fast_mode``).
    lazy : bool
        Build the FastFunctions' compiled code on first use (a C step may never call them).
    substeps : callable
        ``substeps() -> int``: the RK4 substeps of the plant's sample (asked once, where there is a residual).
    """

    def __init__(self, ocp: FlatOCP, problem: CondensedProblem, *, fast_mode: str, lazy: bool,
                 substeps: Callable[[], int]) -> None:
        self.ocp, self.problem = ocp, problem
        self._fast_mode, self._lazy = fast_mode, lazy
        self.functions: list[FastFunction] = []  # the per-step Functions it calls (the Python step prepares them)
        self.varies, self.residual = problem.varies, problem.residual
        self.hold = self.hold0 = problem.hold
        self.stage_hold: HoldDiscretization | None = None  # the chain per stage along the plan, once re-discretized
        self.Zr: np.ndarray | None = None  # the one-sample model's residual along the plan
        self.g_res = np.zeros(ocp.NU)
        self.Gr: np.ndarray | None = None
        self.hold_jac: FastFunction | None = None
        self.hold_plan: FastFunction | None = None
        self.hold_K: np.ndarray | None = None
        self._dall = np.zeros((ocp.Np + 1) * ocp.n_dbar)  # [dbar; preview] for the drift (per step)
        self._use(problem.terms)
        self._hold_exp_stages = 0
        self._hold_exp_built: HoldExponential | None = None
        if ocp.options.hold_update_tol is not None and self.varies:  # K varies (.problem.feedback_varies)
            self._setup_hold_update(substeps)

    def _function(self, f: ca.Function) -> FastFunction:
        """A per-step FastFunction of ``f`` (inputs by name, ``p`` set), kept in ``functions``."""
        ff = FastFunction(f, mode=self._fast_mode, lazy=self._lazy)
        if "p" in ff.arg:
            ff.arg["p"][:] = self.ocp.p
        self.functions.append(ff)
        return ff

    def _use(self, t: CondensedTerms) -> None:
        """Make ``t`` the running terms (replaced whole, never written into)."""
        self.terms = t
        if t.Ad is not None:  # one chain for the horizon (per-stage holds keep the last one's)
            self.Ad, self.Bd = t.Ad, t.Bd
        if t.Gr is not None:
            self.Gr = t.Gr

    def reset(self) -> bool:
        """Back to the constructed prediction: the hold, the stage holds, the residual, the feedback compared
        with, the terms. Returns whether the terms changed (their consumers then follow)."""
        had_residual = self.Zr is not None
        self.Zr = None
        if self.hold is self.hold0 and self.stage_hold is None and not had_residual:
            return False
        self.hold = self.hold0
        self.stage_hold = None
        self.hold_K = self._initial_hold_K()
        self._use(self.problem.terms)
        return True

    def _initial_hold_K(self) -> np.ndarray:
        """The K the first update compares with: the constructed one, per stage along the plan."""
        K = self.hold.K
        return np.repeat(K[None], self.ocp.Np, axis=0) if self.ocp.options.hold_update_along == "plan" else K.copy()

    def _setup_hold_update(self, substeps: Callable[[], int]) -> None:
        """The within-sample feedback's Jacobian functions for ``hold_update_tol`` (constructor)."""
        ocp = self.ocp
        s, m, o = ocp.system, ocp.maps, ocp.options
        f = flat_input_jacobian(m)
        self.hold_jac = self._function(f)
        self.hold_K = self._initial_hold_K()
        plan = o.hold_update_along == "plan"
        # the re-discretization: the stages' exponentials in one generated call (.hold_expm), no scipy per step;
        # built by hold_exp on first use
        self._hold_exp_stages = ocp.Np if plan else 1
        if plan:  # K at every stage of the predicted plan: mapped calls
            Np = ocp.Np
            X, V, D = ca.MX.sym("X", s.nx, Np), ca.MX.sym("V", s.nu, Np), ca.MX.sym("D", m.n_dbar, Np)
            pp = ca.MX.sym("p", s.n_p)
            P = ca.repmat(pp, 1, Np)
            U = m.input_map.map(Np, "serial")(X, V, D, P)
            Uk = U  # K at the input the plant holds: the limits clip what the input map asks for
            if ocp.force_limits:
                Uk = ca.fmin(ca.fmax(U, ca.repmat(ca.DM(ocp.u_min), 1, Np)), ca.repmat(ca.DM(ocp.u_max), 1, Np))
            Jx, Jd = f.map(Np, "serial")(X, Uk, D, P)
            g = ca.Function("mpcdf_hold_jac_plan", [X, V, D, pp], [U, Jx, Jd], ["X", "V", "D", "p"], ["U", "Jx", "Jd"])
            self.hold_plan = self._function(g)
            if self.residual:
                self._setup_residual(substeps())

    def _setup_residual(self, n_sub: int) -> None:
        """The plant's exact sample at the plan's stages (module docstring): a mapped RK4 (``n_sub`` substeps:
        4, more on a stiff plant; u held, d the Hermite polynomial of d and its previewed derivatives, or the
        quadratic through three previewed samples when dbar holds d alone)."""
        ocp = self.ocp
        s, Np, nd = ocp.system, ocp.Np, ocp.system.nd
        x, u, p = ca.SX.sym("x", s.nx), ca.SX.sym("u", s.nu), ca.SX.sym("p", s.n_p)
        K = min(ocp.maps.n_dbar_orders, 3) if nd else 0
        self.hermite = K >= 2  # d, d' (and d'') at both ends: the Hermite polynomial of the simulator's plant
        Ts = ocp.options.Ts
        if self.hermite:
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
        self.sample = self._function(ca.Function("mpcdf_zoh_samples", [X, U, *(dmx if nd else []), pp],
                                                 [Xn], ["X", "U", *dnames, "p"], ["Xn"]))
        self.d_orders = K
        W1, W2 = np.zeros((Np, Np + 1)), np.zeros((Np, Np + 1))  # a1, a2 of stage i from dbar_0..dbar_Np
        for i in range(Np):
            idx, w1, w2 = _window(i, Np)
            W1[i, list(idx)], W2[i, list(idx)] = w1, w2
        self.W12 = (W1, W2)

    @property
    def hold_exp(self) -> HoldExponential:
        """The stages' exponentials of the re-discretization (:mod:`.hold_expm`), built on first use."""
        he = self._hold_exp_built
        if he is None:
            # the nonlinear path's C step evaluates the same generated exponential and its squarings, not a
            # re-balancing: the Python step keeps the constructed balancing there, so that both stay one step
            he = HoldExponential(self.ocp.maps, self.ocp.options.Ts, self.hold0.K, self._hold_exp_stages,
                                 mode=self._fast_mode, lazy=self._lazy, rebalance=self.ocp.linear)
            self.functions.append(he._ff)
            self._hold_exp_built = he
        return he

    @property
    def rediscretizes(self) -> bool:
        """Whether the steps may re-discretize the hold (``hold_update_tol`` with a feedback that varies)."""
        return self._hold_exp_stages > 0

    def condense(self) -> None:
        """The running terms re-condensed from ``hold`` (or the stages' holds) with the constructed decision
        scaling (:func:`~.problem.condense`)."""
        prob = self.problem
        h = self.stage_hold or self.hold  # per stage along the plan, or one for the horizon
        with np.errstate(over="ignore", invalid="ignore"):  # an overflowing chain: the step's checks catch it
            self._use(condense(self.ocp, h, prob.S, prob.Dr, prob.Q3, (prob.terms.Dv, prob.terms.cost_scale),
                               self.residual))

    def moved(self, K: np.ndarray, old: np.ndarray) -> bool:
        """Whether K (one, or one per stage) moved from ``old`` by more than ``hold_update_tol``, relative to
        the largest entry of each column: K's columns carry the units of v / z_j, decades apart."""
        ref = np.max(np.abs(old), axis=tuple(range(old.ndim - 1)))
        ref = np.maximum(ref, 1e-12 * float(np.max(ref, initial=0.0)) + 1e-300)
        return float(np.max(np.abs(K - old) / ref)) > self.ocp.options.hold_update_tol

    def update_at_state(self, x: np.ndarray, dbar: np.ndarray, S: np.ndarray, Dr: np.ndarray,
                        u_last: np.ndarray | float) -> bool:
        """``hold_update_along="state"``: K at x and the last applied u; re-discretized and re-condensed
        there when it moved (True)."""
        ocp = self.ocp
        f = self.hold_jac
        f.arg["x"][:] = x
        if ocp.n_dbar:
            f.arg["dbar"][:] = dbar
        f.arg["u"][:] = u_last
        f()
        nu, nx = ocp.nu, ocp.nx
        jx = f.res["Jx"].reshape(nu, nx, order="F")
        K = jx @ S
        if not np.all(np.isfinite(K)):
            return False  # a singular point: keep the last prediction (the step's guard handles the point)
        if not self.moved(K, self.hold_K):
            return False
        Kd = jx @ Dr + f.res["Jd"].reshape(nu, ocp.n_dbar, order="F") if ocp.n_dbar else np.zeros((nu, 0))
        h = self.hold_exp.discretize(K[None], Kd[None])
        if not (np.all(np.isfinite(h.Ad)) and np.all(np.isfinite(h.Bd))):
            return False  # a feedback too steep to discretize: keep the last prediction
        self.hold = HoldDiscretization("u", h.Ad[0], h.Bd[0], h.E[0], h.K[0], h.Kd[0])
        self.hold_K = K
        self.condense()
        return True

    def update_along_plan(self, x: np.ndarray, dbar: np.ndarray, S: np.ndarray, Dr: np.ndarray, Vp: np.ndarray,
                          dpred: np.ndarray) -> bool:
        """``hold_update_along="plan"`` (linear state map): K_i at the states and inputs of the shifted previous
        plan Vp's prediction (``dpred`` the previewed dbar, (Np n_dbar,)); re-discretized when it moved (True);
        then the residual along that plan, every step."""
        ocp, prob = self.ocp, self.problem
        Np, nx, nu, nb = ocp.Np, ocp.nx, ocp.nu, ocp.n_dbar
        z = prob.M @ x + prob.z_offset + (prob.N.reshape(nx, nb) @ dbar if nb else 0.0)
        Z = (self.terms.Phi @ z + self.terms.Psi @ Vp).reshape(Np, nx)
        if nb:  # dbar over the horizon, the current one first: the preview, or the current one held
            Dall = (np.vstack([dbar, dpred.reshape(Np, nb)]) if ocp.preview_model
                    else np.tile(dbar, (Np + 1, 1)))
            if self.terms.Pd is not None:
                Z = Z + self.drift_z(dbar, dpred)
        else:
            Dall = np.zeros((Np + 1, 0))
        Xn = Z @ S.T + Dall[1:] @ Dr.T + prob.x_off  # x(k+1..k+Np) = S z + Dr dbar + x0
        X = np.vstack([x, Xn[:-1]])  # the stage starts x(k), x(k+1), ..., x(k+Np-1)
        moved = self.stage_feedback(X, Vp, Dall[:-1], S, Dr)
        if self.residual:  # every step: the plan moves even where K does not
            U = self.hold_plan.res["U"].reshape(nu, Np, order="F").T
            if self.plan_within_limits(U):
                self.apply_residual(X, U, Vp, Dall)
            else:
                self.Zr = None
        return moved

    def drift_z(self, dbar: np.ndarray, dpred: np.ndarray) -> np.ndarray:
        """(Np, nz): ``Pd [dbar; preview]``, the u-held prediction's move of z(k+1..k+Np) by the disturbance's
        change over each sample (:mod:`.hold`; needs this step's preview ``dpred``), plus the propagated
        residual of the one-sample model along the plan (``Zr``)."""
        ocp = self.ocp
        out = np.zeros((ocp.Np, ocp.nx))
        if self.terms.Pd is not None:
            d, nb = self._dall, ocp.n_dbar
            d[:nb] = dbar
            d[nb:] = dpred
            out += (self.terms.Pd @ d).reshape(ocp.Np, ocp.nx)
        if self.Zr is not None:
            out += self.Zr
        return out

    def plan_within_limits(self, U: np.ndarray) -> bool:
        """Whether the inputs U (Np, nu) the plan asks for are within the input limits widened by
        :data:`PLAN_BEYOND_LIMITS` of their span on each side.

        The plant's sample along a plan corrects the one-sample model where the plant can follow the plan;
        along one that asks far beyond the limits (the least-violation plan of an infeasible QP, the input
        map near a singular point: 8e4 N against +-150 N) the plant gets the limit, and the sample's
        difference to the model is the plan's infeasibility, not a model error: the residual is left out."""
        ocp = self.ocp
        if not ocp.force_limits:
            return True
        tol = PLAN_BEYOND_LIMITS * (ocp.u_max - ocp.u_min)
        return bool(np.all((U >= ocp.u_min - tol) & (U <= ocp.u_max + tol)))

    def stage_feedback(self, X: np.ndarray, Vp: np.ndarray, D: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> bool:
        """The within-sample feedback ``K_i = dv/dx_i S_i`` at the stage starts X (Np, nx) of the plan Vp,
        D (Np, n_dbar) the disturbance there, S (nx, nz) and Dr (nx, n_dbar) one for the horizon or one per
        stage (Np, ...); when K moved from the last step's (shifted as the plan) by more than
        ``hold_update_tol``, the chain re-discretized per stage and re-condensed (True). A singular point
        on the plan (K not finite) or a feedback too steep to discretize keeps the last prediction."""
        ocp = self.ocp
        Np, nx, nu, nb = ocp.Np, ocp.nx, ocp.nu, ocp.n_dbar
        f = self.hold_plan
        f.arg["X"][:] = X.T.reshape(f.arg["X"].shape)
        f.arg["V"][:] = Vp.reshape(Np, nu).T.reshape(f.arg["V"].shape)
        if nb:
            f.arg["D"][:] = D.T.reshape(f.arg["D"].shape)
        f()
        Jx = f.res["Jx"].reshape(nu, nx, Np, order="F").transpose(2, 0, 1)  # (Np, nu, nx)
        K = Jx @ S
        if not np.all(np.isfinite(K)):
            return False
        old = np.concatenate([self.hold_K[1:], self.hold_K[-1:]])  # last step's stages, shifted as the plan
        if not self.moved(K, old):
            return False
        Jd = f.res["Jd"].reshape(nu, nb, Np, order="F").transpose(2, 0, 1) if nb else np.zeros((Np, nu, 0))
        with np.errstate(over="ignore", invalid="ignore"):
            hold = self.hold_exp.discretize(K, Jx @ Dr + Jd)
        if not (np.all(np.isfinite(hold.Ad)) and np.all(np.isfinite(hold.Bd))):
            return False
        self.stage_hold = hold
        self.hold_K = K
        self.condense()
        return True

    def apply_residual(self, X: np.ndarray, U: np.ndarray, Vp: np.ndarray, Dall: np.ndarray) -> None:
        """Zr and its gradient from the plant's exact sample at the plan's stages (module docstring); ``Dall``
        (Np + 1, n_dbar) is dbar over the horizon, the current one first."""
        ocp = self.ocp
        Np, nx, nd = ocp.Np, ocp.nx, ocp.system.nd
        f = self.sample
        f.arg["X"][:] = X.T.reshape(f.arg["X"].shape)
        f.arg["U"][:] = U.T.reshape(f.arg["U"].shape)
        W1, W2 = self.W12
        A1, A2 = W1 @ Dall, W2 @ Dall  # (Np, nb): the move of every dbar entry over each sample
        if nd and self.hermite:  # d^(j) Ts^j at both ends of every stage, derivative-major in dbar
            K, Ts = self.d_orders, ocp.options.Ts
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
            self.residual_offsets(X, Vp, Dall, A1, A2, f.res["Xn"].reshape(nx, Np, order="F").T)

    def residual_offsets(self, X: np.ndarray, Vp: np.ndarray, Dall: np.ndarray, A1: np.ndarray, A2: np.ndarray,
                         Xn: np.ndarray) -> None:
        """Zr and its gradient from the plant's samples Xn (Np, nx) at the stage starts X (``apply_residual``)."""
        ocp, prob = self.ocp, self.problem
        Np, nx, nu, nb = ocp.Np, ocp.nx, ocp.nu, ocp.n_dbar
        N = prob.N.reshape(nx, nb) if nb else np.zeros((nx, 0))
        zbar = X @ prob.M.T + Dall[:-1] @ N.T + prob.z_offset
        zexact = Xn @ prob.M.T + Dall[1:] @ N.T + prob.z_offset
        h = self.stage_hold if self.stage_hold is not None else self.hold
        Ad = h.Ad if h.Ad.ndim == 3 else np.broadcast_to(h.Ad, (Np, nx, nx))
        Bd = h.Bd if h.Bd.ndim == 3 else np.broadcast_to(h.Bd, (Np, nx, nu))
        E = h.E if h.E.ndim == 4 else np.broadcast_to(h.E, (Np, *h.E.shape))
        V = Vp.reshape(Np, nu)
        model = (np.matmul(Ad, zbar[:, :, None])[:, :, 0] + np.matmul(Bd, V[:, :, None])[:, :, 0]
                 + np.matmul(E[:, 0], A1[:, :, None])[:, :, 0] + np.matmul(E[:, 1], A2[:, :, None])[:, :, 0])
        r = zexact - model
        if not np.all(np.isfinite(r)):
            self.Zr = None
            return
        Zr = np.empty((Np, nx))
        Zr[0] = r[0]
        for i in range(1, Np):
            Zr[i] = Ad[i] @ Zr[i - 1] + r[i]
        self.Zr = Zr
        np.matmul(self.Gr, Zr.reshape(-1), out=self.g_res)
