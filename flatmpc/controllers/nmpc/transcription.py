"""NLP construction: multiple shooting, the cost, bound constraints, soft-limit slacks, rollout.

:class:`_TranscriptionMixin` is a part of :class:`~flatmpc.controllers.nmpc.NMPCController`: its
``__init__`` sets the dimensions (``_nx``, ``_nu``, ``_nd``, ``_Np``, ``_n_dbar``, ``_n_dbar_maps``),
scales (``_xs`` [unit(x)], ``_us`` [unit(u)], ``_vs`` [unit(v)]), ``decision``, ``_g_bound``,
``_q_idx``/``_q_w`` and ``reference`` before it calls :meth:`_build` (Q, R, P as (nx, nx), (nu, nu),
(nx, nx) matrices). :meth:`_build` sets ``solver``, ``_solver_conv``, ``_unpack``, ``rollout``,
``_v_of``, the layouts ``_w_idx``/``_p_idx``/``_g_idx`` ({name: (rows, cols)}) and the Taylor
matrices; the solver plugin options come from ``_plugin_options``
(:mod:`flatmpc.controllers.nmpc.solvers`). Decision variables are scaled (X / _xs, V / _vs or
U / _us), shooting gaps by 1 / _xs; the OCP is the package docstring's.
"""

from __future__ import annotations

import math
from typing import Literal

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.nmpc.buffers import _Layout
from flatmpc.controllers.nmpc.disturbance import _hermite_weights, _taylor_matrices
from flatmpc.errors import ConfigurationError, reraise_interrupt
from flatmpc.scenario import Limits
from flatmpc.simulation.integrator import rk4_symbolic


def _signal_scale(lo_hi: tuple[float, float]) -> float:
    return max(abs(lo_hi[0]), abs(lo_hi[1]))


def _gauss_newton(squares: list[tuple[ca.SX, ca.DM]], w: ca.SX, par: ca.SX, g: ca.SX) -> ca.Function:
    """sqpmethod's ``nlp_hess_l`` from the cost's quadratic terms ``e' M e``: ``lam_f sum 2 J_e' M J_e`` (J_e = de/dw),
    the constraints' curvature left out (NMPCOptions.hessian); symmetric, positive semidefinite."""
    H = ca.SX(w.numel(), w.numel())
    for e, M in squares:
        Je = ca.jacobian(e, w)
        H += 2.0 * ca.mtimes([Je.T, M, Je])
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.numel())
    return ca.Function("nlp_hess_l", [w, par, lam_f, lam_g], [lam_f * H], ["x", "p", "lam_f", "lam_g"],
                       ["hess_gamma_x_x"])


class _TranscriptionMixin:
    """Builds the NLP, the plan unpacker and the rollout once (module docstring)."""

    def _resolve_decision(self) -> Literal["u", "v"]:
        """``"v"`` when the input map can be inlined into the SX graph (explicit), else ``"u"``."""
        o, maps, sysm = self.options, self.maps, self.system
        if o.decision == "u":
            return "u"
        try:
            maps.input_map(ca.SX.sym("x", sysm.nx), ca.SX.sym("v", sysm.nu), ca.SX.sym("dbar", self._n_dbar_maps),
                           ca.SX.sym("p", sysm.n_p))
            explicit = True
        except (RuntimeError, NotImplementedError, TypeError) as exc:  # a rootfinder map cannot take SX arguments
            reraise_interrupt(exc)
            explicit = False
        if explicit:
            return "v"
        if o.decision == "v":
            raise ConfigurationError(
                f"NMPCOptions.decision='v' needs an explicit input map, but this system's input map is "
                f"{maps.input_map_kind!r} (a Newton rootfinder). Use decision='u' or 'auto'."
            )
        return "u"

    def _build(self, Qm: np.ndarray, Rm: np.ndarray, Pm: np.ndarray) -> None:
        o, sysm, maps = self.options, self.system, self.maps
        nx, nu, nd, Np, M = self._nx, self._nu, self._nd, self._Np, o.substeps
        nb, nbm = self._n_dbar, self._n_dbar_maps
        Ts = o.Ts
        W = ca.DM(_hermite_weights(Ts, M).T)  # (4, 2M+1)
        dec = "V" if self.decision == "v" else "U"
        dec_scale = self._vs if self.decision == "v" else self._us

        Xs = ca.SX.sym("X", nx, Np + 1)
        Cs = ca.SX.sym(dec, nu, Np)
        x0 = ca.SX.sym("x0", nx)
        Dn = ca.SX.sym("dbar_nodes", nb, Np + 1)
        p = ca.SX.sym("p", sysm.n_p)
        X = ca.diag(ca.DM(self._xs)) @ Xs
        C = ca.diag(ca.DM(dec_scale)) @ Cs
        has_ref = self.reference is not None
        XR = ca.SX.sym("x_ref", nx, Np + 1) if has_ref else ca.SX.zeros(nx, Np + 1)
        VR = ca.SX.sym("v_ref", nu, Np) if has_ref else ca.SX.zeros(nu, Np)

        def d_stages(k: int, D: ca.SX) -> ca.SX:
            if nd == 0:
                return ca.SX(0, 2 * M + 1)
            ends = ca.horzcat(D[0:nd, k], Ts * D[nd : 2 * nd, k], D[0:nd, k + 1], Ts * D[nd : 2 * nd, k + 1])
            return ends @ W

        qfun = sysm.quantities_function
        Wq = ca.DM(np.diag(self._q_w)) if self._q_idx else None

        def quantity_cost(x_k: ca.SX, u_k: ca.SX, D: ca.SX, k: int, pp: ca.SX | ca.DM) -> ca.SX:
            if Wq is None:
                return ca.SX(0)
            d_k = D[0:nd, k] if nd else ca.SX(0, 1)
            q_k = qfun(x_k, u_k, d_k, pp)[self._q_idx]
            return square(Wq, q_k)

        U_cols, V_cols, ends = [], [], []
        J = ca.SX(0)
        squares: list[tuple[ca.SX, ca.DM]] = []  # the cost's quadratic terms e' M e (its Gauss-Newton Hessian)

        def square(M: ca.DM, e: ca.SX) -> ca.SX:
            squares.append((e, M))
            return ca.bilin(M, e, e)

        for k in range(Np):
            if self.decision == "v":
                v_k, u_k = C[:, k], maps.input_map(X[:, k], C[:, k], Dn[0:nbm, k], p)
            else:
                u_k, v_k = C[:, k], maps.flat_input(X[:, k], C[:, k], Dn[0:nbm, k], p)
            U_cols.append(u_k)
            V_cols.append(v_k)
            ends.append(rk4_symbolic(sysm.f, X[:, k], u_k, d_stages(k, Dn), p, Ts, M))
            ev, ex = (v_k - VR[:, k], X[:, k + 1] - XR[:, k + 1]) if has_ref else (v_k, X[:, k + 1])
            J += square(ca.DM(Rm), ev) + square(ca.DM(Qm), ex)
            J += quantity_cost(X[:, k], u_k, Dn, k, p)
        exN = X[:, Np] - XR[:, Np] if has_ref else X[:, Np]
        J += square(ca.DM(Pm), exN)

        # soft limits (states, quantities) at the nodes k = 1..Np: excess e >= 0 relative to the limit's
        # width, penalty l1 e + l2 e^2 per node (the same exact penalty as MPC-DF's slack rows)
        soft = self.options.soft_limits
        ns = len(soft)
        Ss = ca.SX.sym("S", ns, Np)
        slo, shi = [], []
        if ns:
            l1, l2 = self.options.soft_penalty
            for k in range(1, Np + 1):
                uk = U_cols[min(k, Np - 1)]
                dk = Dn[0:nd, k] if nd else ca.SX(0, 1)
                qk = qfun(X[:, k], uk, dk, p)
                for j, (_, kind, i, lo, hi) in enumerate(soft):
                    val = X[i, k] if kind == "state" else qk[i]
                    wdt = Limits.soft_scale(lo, hi)
                    e = Ss[j, k - 1]
                    slo.append((val - lo) / wdt + e if math.isfinite(lo) else e)
                    shi.append((val - hi) / wdt - e if math.isfinite(hi) else -e)
            J += l1 * ca.sum1(ca.vec(Ss)) + square(l2 * ca.DM.eye(ns * Np), ca.vec(Ss))

        ixs = ca.DM(1.0 / self._xs)
        g_parts = {
            "init": (X[:, 0] - x0) * ixs,
            "dyn": ca.vertcat(*[(X[:, k + 1] - ends[k]) * ixs for k in range(Np)]),
        }
        if self._g_bound == "v":
            g_parts["v"] = ca.vertcat(*[v * ca.DM(1.0 / self._vs) for v in V_cols])
        elif self._g_bound == "u":
            g_parts["u"] = ca.vertcat(*[u * ca.DM(1.0 / self._us) for u in U_cols])
        if ns:
            g_parts["slo"], g_parts["shi"] = ca.vertcat(*slo), ca.vertcat(*shi)
        # index slices of the decision, parameter and constraint vectors, built once
        self._w_idx = _Layout({"X": (nx, Np + 1), dec: (nu, Np), **({"S": (ns, Np)} if ns else {})})
        p_blocks: dict[str, tuple[int, int]] = {"x0": (nx, 1), "dbar_nodes": (nb, Np + 1), "p": (sysm.n_p, 1)}
        if has_ref:
            p_blocks.update({"x_ref": (nx, Np + 1), "v_ref": (nu, Np)})
        self._p_idx = _Layout(p_blocks)
        g_blocks: dict[str, tuple[int, int]] = {"init": (nx, 1), "dyn": (nx, Np)}
        if self._g_bound is not None:
            g_blocks[self._g_bound] = (nu, Np)
        if ns:
            g_blocks.update({"slo": (ns, Np), "shi": (ns, Np)})
        self._g_idx = _Layout(g_blocks)
        self._dec = dec
        w = ca.vertcat(ca.vec(Xs), ca.vec(Cs), ca.vec(Ss))
        par = ca.vertcat(x0, ca.vec(Dn), p, *((ca.vec(XR), ca.vec(VR)) if has_ref else ()))
        g = ca.vertcat(*[g_parts[k] for k in self._g_idx])
        nlp = {"x": w, "p": par, "f": J, "g": g}
        plugin = "ipopt" if o.solver == "ipopt" else "sqpmethod"
        # the SQP's Hessian (NMPCOptions.hessian): the exact one, Gauss-Newton's, or the first with the second as
        # the retry of a failed solve (the "_alt" solvers, from the same guess)
        gn = {"cache": {"nlp_hess_l": _gauss_newton(squares, w, par, g)}} if (
            o.solver == "sqp" and o.hessian != "exact") else {}
        first = gn if o.hessian == "gauss-newton" else {}
        alt = gn if (o.hessian == "auto" and gn) else None  # (IPOPT: none)
        self.solver: ca.Function = ca.nlpsol(f"{self._fname}_solver", plugin, nlp, {**self._plugin_options(), **first})
        self._solver_alt: ca.Function | None = None
        if alt is not None:
            self._solver_alt = ca.nlpsol(f"{self._fname}_solver_gn", plugin, nlp, {**self._plugin_options(), **alt})
        # the converging SQP (cold starts, after a fallback, retries of a rejected short solve)
        self._solver_conv: ca.Function | None = None
        self._solver_conv_alt: ca.Function | None = None
        if o.solver == "sqp" and o.cold_sqp_iter > o.max_sqp_iter:
            conv = self._plugin_options(converge=True)
            self._solver_conv = ca.nlpsol(f"{self._fname}_solver_conv", plugin, nlp, {**conv, **first})
            if alt is not None:
                self._solver_conv_alt = ca.nlpsol(f"{self._fname}_solver_conv_gn", plugin, nlp, {**conv, **alt})
        # the plan in physical units from (w, par): evaluated once per step through a buffer
        unpack = ca.Function(
            f"{self._fname}_unpack", [w, par], [X, ca.horzcat(*U_cols), ca.horzcat(*V_cols)],
            ["w", "par"], ["X", "U", "V"],
        )
        self._unpack = FastFunction(unpack, mode="buffer")

        # rollout: single shooting of the same cost in u, for evaluating any input sequence
        Ur = ca.SX.sym("U", nu, Np)
        Dr = ca.SX.sym("dbar_nodes", nb, Np + 1)
        xr0 = ca.SX.sym("x0", nx)
        pp = ca.DM(self.p)
        Xr = [xr0]
        Jr = ca.SX(0)
        Vr = []
        for k in range(Np):
            Xr.append(rk4_symbolic(sysm.f, Xr[k], Ur[:, k], d_stages(k, Dr), pp, Ts, M))
            v = maps.flat_input(Xr[k], Ur[:, k], Dr[0:nbm, k], pp)
            Vr.append(v)
            ev, ex = (v - VR[:, k], Xr[k + 1] - XR[:, k + 1]) if has_ref else (v, Xr[k + 1])
            Jr += ca.bilin(ca.DM(Rm), ev, ev) + ca.bilin(ca.DM(Qm), ex, ex)
            Jr += quantity_cost(Xr[k], Ur[:, k], Dr, k, pp)
        exN = Xr[Np] - XR[:, Np] if has_ref else Xr[Np]
        Jr += ca.bilin(ca.DM(Pm), exN, exN)
        r_in, r_names = ([XR, VR], ["x_ref", "v_ref"]) if has_ref else ([], [])
        self.rollout: ca.Function = ca.Function(
            f"{self._fname}_rollout", [xr0, Ur, Dr, *r_in], [ca.horzcat(*Xr), ca.horzcat(*Vr), Jr],
            ["x0", "U", "dbar_nodes", *r_names], ["X", "V", "J"],
        )
        xv, uv, dv = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("dbar", nbm)
        self._v_of = FastFunction(
            ca.Function("v_of", [xv, uv, dv], [maps.flat_input(xv, uv, dv, pp)], ["x", "u", "dbar"], ["v"]),
            mode="buffer",
        )
        self._taylor = _taylor_matrices(nd, self.n_dbar_orders, Ts, Np) if nd > 0 else np.zeros((0, 0))
        self._taylor_out = np.zeros(self._taylor.shape[0])
