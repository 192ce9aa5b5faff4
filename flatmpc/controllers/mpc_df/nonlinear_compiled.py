"""The nonlinear-state-map step in one compiled call.

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`. ``_build_nonlinear_terms()``
(constructor, after the reference is set up) builds one CasADi Function ``mpcdf_nl_terms_*`` and
binds it as a :class:`~flatmpc.compiled.fast.FastFunction`:

    inputs   x (nx), dbar (n_dbar), p, [preview (Np*n_dbar)], [xref (Np*nx)], [vref (NU)], and
             the constant data Psi (Np*nx, NU), Phi (Np*nx, nx), Qh (nx, Np*nx: the stage weights
             side by side), Rbar (NU, NU), Dv (NU), cinv (1 / cost scale), lbs, ubs (NU), set once;
    outputs  z (nx), S (nx, nx), Dr (nx, n_dbar), gs (NU), H, Hs (NU, NU), chk, the unconstrained
             plan V = Dv (-Hs^-1 gs) [unit(v)], viol (its largest scaled box violation) and
             u = input_map(x, V_0, dbar) (explicit input maps).

It is the numpy path of :mod:`.nonlinear` written once as a graph: z, ``S = (dz/dx)^-1`` (inverted
symbolically, so nx <= ``_MAX_NX_SYMBOLIC``), ``Dr = -S dz/ddbar``, the prediction ``x_i = S Psi_i V
+ S Phi_i z + c_i``, ``gs = Dv (sum_i W_i' Q_i e_i - Rbar v_ref) / c`` and ``H = sum_i W_i' Q_i W_i +
Rbar``, expanded into scalar code (SX) while ``NU^2 Np nx <= _MAX_EXPANDED_OPS``. Per step: one
call; when the unconstrained plan lies inside the v box it is the QP's solution (a convex QP's
unconstrained minimizer, when feasible, is its minimizer) and the step ends there, with u from
the same call; otherwise one QP solve with this step's H and one input-map call. The numpy path
of :mod:`.nonlinear` runs instead with QP rows (input limits, state constraints: its rows need the
per-stage prediction), for nx above the symbolic limit, for horizons above the expanded-code cap
(BLAS is faster there, measured) and with ``hessian_update_tol > 0`` (whose point, keeping H while
S moves little, is that path's: the compiled call forms H at every step anyway).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df.hot_path import _sx_callable

__all__ = ["CompiledNonlinearMixin", "expanded_size_reason"]

_MAX_NX_SYMBOLIC = 6
"""Largest state dimension whose Jacobian is inverted symbolically in the compiled step (the
cofactor expansion grows like nx!); larger systems keep the numpy path."""

_MAX_EXPANDED_OPS = 20_000
"""Largest ``NU^2 Np nx`` (the stage sum of H, expanded into scalar operations) for the compiled
step. Measured on flexible_joint (nx = 4, nu = 1; loaded 2-core Xeon): the expanded (SX) terms
call takes 1.0 / 6.9 / 160 us at Np = 5 / 10 / 30 and the same graph with matrix loops (MX) 7.7 /
16 / 237 us, while numpy's BLAS path takes ~30 us of terms at Np = 30; so small horizons take the
expanded call (its C stays below ~1 MB) and large ones the numpy path, whose cost and build do not
grow faster than Np^2."""


def expanded_size_reason(nx: int, NU: int, Np: int) -> str | None:
    """Why a nonlinear state map of this size is not generated as expanded code (None: it is):
    nx above :data:`_MAX_NX_SYMBOLIC`, or ``NU^2 Np nx`` above :data:`_MAX_EXPANDED_OPS` (the rule of
    this module's compiled step and of the C step, :mod:`.c_engine`)."""
    if nx > _MAX_NX_SYMBOLIC:
        return f"a nonlinear state map with nx = {nx} > {_MAX_NX_SYMBOLIC} (inverted symbolically)"
    if NU**2 * Np * nx > _MAX_EXPANDED_OPS:
        return (f"a nonlinear state map at NU^2 Np nx = {NU**2 * Np * nx} > {_MAX_EXPANDED_OPS}: the expanded "
                "Hessian update grows as Np^3 (the numpy path is faster there)")
    return None


def spd_solve(H: ca.SX, g: ca.SX) -> ca.SX:
    """``H^-1 g`` for a symmetric positive definite H, symbolically: Cholesky and two substitutions.

    CasADi's ``solve`` on SX factorizes without regard to definiteness and lost four digits to it:
    relative error 1.7e-9 at cond(Hs) = 1e5 on a nonlinear-state-map system, against 3.9e-13 here
    (and 3.5x fewer operations at NU = 10).
    """
    n = H.shape[0]
    R = ca.chol(H)  # upper triangular, R' R = H
    y: list[ca.SX] = []
    for i in range(n):  # R' y = g
        acc = g[i]
        for j in range(i):
            acc = acc - R[j, i] * y[j]
        y.append(acc / R[i, i])
    x: list[ca.SX] = [ca.SX(0)] * n
    for i in reversed(range(n)):  # R x = y
        acc = y[i]
        for j in range(i + 1, n):
            acc = acc - R[i, j] * x[j]
        x[i] = acc / R[i, i]
    return ca.vertcat(*x)


class CompiledNonlinearMixin:
    """One compiled call per step for nonlinear state maps (module docstring)."""

    def _build_nonlinear_terms(self) -> None:
        self._nl_ff: FastFunction | None = None
        o = self.options
        if (self.linear or self._A.shape[0] or self.force_limits or o.hessian_update_tol != 0.0
                or o.linearization == "plan"
                or expanded_size_reason(self.nx, self.NU, self.Np) is not None):
            return
        s, m = self.system, self.maps
        nx, nb, Np, NU = self.nx, self.n_dbar, self.Np, self.NU
        # the linearization in SX: z, S = inv(dz/dx), Dr = -S dz/ddbar
        z_e = m.z_expr
        Jx = ca.jacobian(z_e, s.x)
        S_e = ca.inv(Jx)
        Dr_e = -ca.mtimes(S_e, ca.jacobian(z_e, m.dbar)) if nb else ca.SX(nx, 0)
        lin = ca.Function("mpcdf_nl_lin", [s.x, m.dbar, s.p], [z_e, S_e, Dr_e])
        pv_model = self.preview_model and nb > 0
        sym = ca.SX.sym
        ins: dict[str, ca.SX] = {"x": sym("x", nx), "dbar": sym("dbar", nb), "p": sym("p", s.n_p)}
        if pv_model:
            ins["preview"] = sym("preview", Np * nb)
        if self.reference is not None:
            ins["xref"] = sym("xref", Np * nx)
            ins["vref"] = sym("vref", NU)
        ins.update({"Psi": sym("Psi", Np * nx, NU), "Phi": sym("Phi", Np * nx, nx), "Qh": sym("Qh", nx, Np * nx),
                    "Rbar": sym("Rbar", NU, NU), "Dv": sym("Dv", NU), "cinv": sym("cinv", 1)})
        drift = pv_model and self.terms.Pd is not None  # a u-held prediction's drift (.hold)
        if drift:
            ins["Pd"] = sym("Pd", Np * nx, (Np + 1) * nb)
        x, d = ins["x"], ins["dbar"]
        z, S, Dr = lin(x, d, ins["p"])
        # x_i = S Z_i + c0 (+ Dr dbar_i): the disturbance dropped ("paper"), or held where x_ref holds it
        held = self._tracker is not None and self._tracker.holds_dbar
        c0 = x - ca.mtimes(S, z) - (ca.mtimes(Dr, d) if nb and not held else 0)
        zd = ca.mtimes(ins["Pd"], ca.vertcat(d, ins["preview"])) if drift else None
        g = ca.SX.zeros(NU)
        H = ins["Rbar"]
        for i in range(Np):
            blk = slice(i * nx, (i + 1) * nx)
            Wi = ca.mtimes(S, ins["Psi"][blk, :])
            QW = ca.mtimes(ins["Qh"][:, blk], Wi)
            e = ca.mtimes(S, ca.mtimes(ins["Phi"][blk, :], z)) + c0
            if pv_model:
                e += ca.mtimes(Dr, ins["preview"][i * nb : (i + 1) * nb])
            if zd is not None:
                e += ca.mtimes(S, zd[blk])
            if self.reference is not None:
                e -= ins["xref"][blk]
            g += ca.mtimes(QW.T, e)
            H += ca.mtimes(Wi.T, QW)
        if self.reference is not None:
            g -= ca.mtimes(ins["Rbar"], ins["vref"])
        H = 0.5 * (H + H.T)
        Dv = ins["Dv"]
        gs = Dv * g * ins["cinv"]
        Hs = ca.mtimes(ca.mtimes(ca.diag(Dv), H), ca.diag(Dv)) * ins["cinv"]
        ins.update({"lbs": sym("lbs", NU), "ubs": sym("ubs", NU)})
        Vs = -spd_solve(Hs, gs)  # the unconstrained minimizer (symbolic Cholesky: NU is small here)
        V = Dv * Vs
        outs = {"z": z, "S": S, "Dr": Dr, "gs": gs, "H": H, "Hs": Hs, "chk": ca.sum1(gs) + ca.sum1(z), "V": V,
                "viol": ca.mmax(ca.vertcat(Vs - ins["ubs"], ins["lbs"] - Vs))}
        if _sx_callable(m.input_map, nx, self.nu, nb, s.n_p):  # not a rootfinder map
            outs["u"] = m.input_map(x, V[: self.nu], d, ins["p"])
            # the decoupling check's screen at that input, in the same call
            scr = self._guard.screen_expression(x, outs["u"], d, ins["p"])
            if scr is not None:
                outs["screen"] = scr
        f = ca.Function(f"mpcdf_nl_terms_{nx}_{nb}_{Np}_{int(pv_model)}_{int(self.reference is not None)}_{int(drift)}",
                        list(ins.values()), list(outs.values()), list(ins), list(outs))
        ff = FastFunction(f, mode=o.fast_mode)
        a = ff.arg
        a["p"][:] = self.p
        a["Psi"][:] = self.terms.Psi
        a["Phi"][:] = self.terms.Phi
        if drift:
            a["Pd"][:] = self.terms.Pd
        a["Qh"][:] = np.hstack(list(self._Q3))
        a["Rbar"][:] = self.Rbar
        a["Dv"][:] = self.Dv
        a["cinv"][:] = 1.0 / self.cost_scale
        a["lbs"][:] = self._lbs
        a["ubs"][:] = self._ubs
        if self.reference is not None:  # x_ref is filled straight into the input buffer
            xr = a["xref"].reshape(Np, nx)
            self._tracker.bind_states(xr)  # x_ref is written straight into the input buffer
        self._nl_ff = ff
        self._nl_x, self._nl_d = a["x"], a["dbar"]
        self._nl_pv = a["preview"] if pv_model else None
        self._nl_vref = a.get("vref")
        r = ff.res
        self._nl_chk, self._nl_gs, self._nl_z = r["chk"], r["gs"], r["z"]
        self._nl_viol, self._nl_V = r["viol"], r["V"]
        self._nl_u = r.get("u")
        self._nl_screen = r.get("screen")
        self._nl_fast = bool(o.unconstrained_fast_path and o.scaling)

    def _step_nl_compiled(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """``step`` for a nonlinear state map without rows: one terms call, one solve, the input map."""
        prof = self._profile
        if prof:
            t0 = time.perf_counter()
        ff = self._nl_ff
        self._nl_x[:] = x
        if self.n_dbar:
            self._nl_d[:] = dbar[: self.n_dbar] if self._slice_dbar else dbar
        if self._nl_pv is not None:
            self._read_preview(preview)
            self._nl_pv[:] = self._dpred
        if self._tracker is not None and self._tracker.moved(t, self._nl_d):
            self._ref_states()
        if self._nl_vref is not None:
            self._nl_vref[:] = self._tracker.V
        ff()
        if prof:
            t1 = time.perf_counter()
        chk = self._nl_chk[0]
        if self._nl_fast and chk - chk == 0.0 and self._nl_viol[0] <= 0.0:
            return self._finish_unconstrained(t, x, dbar, prof, t0 if prof else 0.0, t1 if prof else 0.0)
        self.state.last_unconstrained = False
        res = None
        if chk - chk == 0.0:
            self._take_terms()  # hessian_update_tol = 0: H is new with every linearization
            if prof:
                t2 = time.perf_counter()
            res = self._solve_qp({}, H=self.Hs)
        elif prof:
            t2 = time.perf_counter()
        if prof:
            t3 = time.perf_counter()
        self._apply(t, res)
        u = self._input_map(x, dbar)
        self._finish_u(t, x, dbar, u)
        self._u_ret = u
        if prof:
            t4 = time.perf_counter()
            self.timing[:] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3)
        self.state.last_v = self._v
        self.state.k += 1
        return u

    def _finish_unconstrained(self, t: float, x: np.ndarray, dbar: np.ndarray, prof: bool, t0: float,
                              t1: float) -> np.ndarray:
        """The unconstrained minimizer is inside the box: it is the QP's solution (convex QP, exact)."""
        self._take_terms()
        self._plan[:] = self._nl_V
        self.state.have_plan = True
        self.state.last_unconstrained = True
        self.state.last_status = StepStatus.OK
        self.state.n_unconstrained += 1
        if self._nl_u is not None:
            u = self._u_buf
            u[:] = self._nl_u
        else:
            u = self._input_map(x, dbar)
        if self._nl_screen is not None:
            self._finish_screened(t, x, dbar, u, self._nl_screen[0])
        else:
            self._finish_u(t, x, dbar, u)
        self._u_ret = u
        if prof:
            t4 = time.perf_counter()
            self.timing[:] = (t1 - t0, 0.0, 0.0, t4 - t1)
        self.state.last_v = self._v
        self.state.k += 1
        return u

    def _take_terms(self) -> None:
        """This step's H, Hs, z and gs from the terms call (H is bound to its output buffer)."""
        r = self._nl_ff.res
        self.H, self.Hs = r["H"], r["Hs"]
        self.state.H_moved = True
        self._z[:] = self._nl_z
        self._gs[:] = self._nl_gs
