"""The nonlinear-state-map step in one compiled call.

Call contract
-------------
``call = build_terms_call(ctrl)`` (the controller's constructor, after the reference is set up) builds one
CasADi Function ``mpcdf_nl_terms_*``, binds it as a :class:`~flatmpc.compiled.fast.FastFunction` and returns
it with the views of its buffers as a frozen :class:`TermsCall` (None where the numpy path runs);
``step_compiled(ctrl, call, t, x, dbar, preview) -> u`` is the controller's step on it:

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
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df.hot_path import _sx_callable

__all__ = ["TermsCall", "build_terms_call", "expanded_size_reason", "step_compiled"]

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


@dataclass(frozen=True)
class TermsCall:
    """The compiled terms call and the views of its buffers (module docstring): inputs ``x``, ``dbar``,
    ``preview``, ``vref`` (None where the configuration has none), outputs ``chk``, ``gs``, ``z``, ``viol``, ``V``,
    ``u``, ``screen`` (None where absent); ``fast``: the unconstrained shortcut is on."""

    ff: FastFunction
    x: np.ndarray
    dbar: np.ndarray
    preview: np.ndarray | None
    vref: np.ndarray | None
    chk: np.ndarray
    gs: np.ndarray
    z: np.ndarray
    viol: np.ndarray
    V: np.ndarray
    u: np.ndarray | None
    screen: np.ndarray | None
    fast: bool


def build_terms_call(ctrl: Any) -> TermsCall | None:
    """The terms call of the controller ``ctrl`` (constructor, after the reference is set up), or None where the
    numpy path runs (module docstring)."""
    o = ctrl.options
    if (ctrl.linear or ctrl.rows.A.shape[0] or ctrl.force_limits or o.hessian_update_tol != 0.0
            or o.linearization == "plan"
            or expanded_size_reason(ctrl.nx, ctrl.NU, ctrl.Np) is not None):
        return None
    s, m = ctrl.system, ctrl.maps
    nx, nb, Np, NU = ctrl.nx, ctrl.n_dbar, ctrl.Np, ctrl.NU
    # the linearization in SX: z, S = inv(dz/dx), Dr = -S dz/ddbar
    z_e = m.z_expr
    Jx = ca.jacobian(z_e, s.x)
    S_e = ca.inv(Jx)
    Dr_e = -ca.mtimes(S_e, ca.jacobian(z_e, m.dbar)) if nb else ca.SX(nx, 0)
    lin = ca.Function("mpcdf_nl_lin", [s.x, m.dbar, s.p], [z_e, S_e, Dr_e])
    pv_model = ctrl.preview_model and nb > 0
    sym = ca.SX.sym
    ins: dict[str, ca.SX] = {"x": sym("x", nx), "dbar": sym("dbar", nb), "p": sym("p", s.n_p)}
    if pv_model:
        ins["preview"] = sym("preview", Np * nb)
    if ctrl.reference is not None:
        ins["xref"] = sym("xref", Np * nx)
        ins["vref"] = sym("vref", NU)
    ins.update({"Psi": sym("Psi", Np * nx, NU), "Phi": sym("Phi", Np * nx, nx), "Qh": sym("Qh", nx, Np * nx),
                "Rbar": sym("Rbar", NU, NU), "Dv": sym("Dv", NU), "cinv": sym("cinv", 1)})
    drift = pv_model and ctrl.terms.Pd is not None  # a u-held prediction's drift (.hold)
    if drift:
        ins["Pd"] = sym("Pd", Np * nx, (Np + 1) * nb)
    x, d = ins["x"], ins["dbar"]
    z, S, Dr = lin(x, d, ins["p"])
    # x_i = S Z_i + c0 (+ Dr dbar_i): the disturbance dropped ("paper"), or held where x_ref holds it
    held = ctrl._tracker is not None and ctrl._tracker.holds_dbar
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
        if ctrl.reference is not None:
            e -= ins["xref"][blk]
        g += ca.mtimes(QW.T, e)
        H += ca.mtimes(Wi.T, QW)
    if ctrl.reference is not None:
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
    if _sx_callable(m.input_map, nx, ctrl.nu, nb, s.n_p):  # not a rootfinder map
        outs["u"] = m.input_map(x, V[: ctrl.nu], d, ins["p"])
        # the decoupling check's screen at that input, in the same call
        scr = ctrl._guard.screen_expression(x, outs["u"], d, ins["p"])
        if scr is not None:
            outs["screen"] = scr
    f = ca.Function(f"mpcdf_nl_terms_{nx}_{nb}_{Np}_{int(pv_model)}_{int(ctrl.reference is not None)}_{int(drift)}",
                    list(ins.values()), list(outs.values()), list(ins), list(outs))
    ff = FastFunction(f, mode=o.fast_mode)
    a = ff.arg
    a["p"][:] = ctrl.p
    a["Psi"][:] = ctrl.terms.Psi
    a["Phi"][:] = ctrl.terms.Phi
    if drift:
        a["Pd"][:] = ctrl.terms.Pd
    a["Qh"][:] = np.hstack(list(ctrl._Q3))
    a["Rbar"][:] = ctrl.Rbar
    a["Dv"][:] = ctrl.Dv
    a["cinv"][:] = 1.0 / ctrl.cost_scale
    a["lbs"][:] = ctrl._lbs
    a["ubs"][:] = ctrl._ubs
    if ctrl.reference is not None:  # x_ref is filled straight into the input buffer
        xr = a["xref"].reshape(Np, nx)
        ctrl._tracker.bind_states(xr)  # x_ref is written straight into the input buffer
    r = ff.res
    return TermsCall(ff, a["x"], a["dbar"], a["preview"] if pv_model else None, a.get("vref"), r["chk"], r["gs"],
                     r["z"], r["viol"], r["V"], r.get("u"), r.get("screen"),
                     bool(o.unconstrained_fast_path and o.scaling))

def step_compiled(ctrl: Any, call: TermsCall, t: float, x: np.ndarray, dbar: np.ndarray,
                  preview: np.ndarray) -> np.ndarray:
    """``step`` of the controller ``ctrl`` for a nonlinear state map without rows: one terms call, one solve, the
    input map."""
    prof = ctrl._profile
    if prof:
        t0 = time.perf_counter()
    call.x[:] = x
    if ctrl.n_dbar:
        call.dbar[:] = dbar[: ctrl.n_dbar] if ctrl._slice_dbar else dbar
    if call.preview is not None:
        ctrl._read_preview(preview)
        call.preview[:] = ctrl.ws.dpred
    if ctrl._tracker is not None and ctrl._tracker.moved(t, call.dbar):
        ctrl._ref_states()
    if call.vref is not None:
        call.vref[:] = ctrl._tracker.V
    call.ff()
    if prof:
        t1 = time.perf_counter()
    chk = call.chk[0]
    if call.fast and chk - chk == 0.0 and call.viol[0] <= 0.0:
        return _finish_unconstrained(ctrl, call, t, x, dbar, prof, t0 if prof else 0.0, t1 if prof else 0.0)
    ctrl.state.last_unconstrained = False
    res = None
    if chk - chk == 0.0:
        _take_terms(ctrl, call)  # hessian_update_tol = 0: H is new with every linearization
        if prof:
            t2 = time.perf_counter()
        res = ctrl._solve_qp({}, H=ctrl.Hs)
    elif prof:
        t2 = time.perf_counter()
    if prof:
        t3 = time.perf_counter()
    ctrl._apply(t, res)
    u = ctrl._input_map(x, dbar)
    ctrl._finish_u(t, x, dbar, u)
    ctrl.state.u_out = u
    if prof:
        t4 = time.perf_counter()
        ctrl.timing[:] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3)
    ctrl.state.last_v = ctrl.ws.v
    ctrl.state.k += 1
    return u

def _finish_unconstrained(ctrl: Any, call: TermsCall, t: float, x: np.ndarray, dbar: np.ndarray, prof: bool,
                          t0: float, t1: float) -> np.ndarray:
    """The unconstrained minimizer is inside the box: it is the QP's solution (convex QP, exact)."""
    _take_terms(ctrl, call)
    ctrl.ws.plan[:] = call.V
    ctrl.state.have_plan = True
    ctrl.state.last_unconstrained = True
    ctrl.state.last_status = StepStatus.OK
    ctrl.state.n_unconstrained += 1
    if call.u is not None:
        u = ctrl.ws.u
        u[:] = call.u
    else:
        u = ctrl._input_map(x, dbar)
    if call.screen is not None:
        ctrl._finish_screened(t, x, dbar, u, call.screen[0])
    else:
        ctrl._finish_u(t, x, dbar, u)
    ctrl.state.u_out = u
    if prof:
        t4 = time.perf_counter()
        ctrl.timing[:] = (t1 - t0, 0.0, 0.0, t4 - t1)
    ctrl.state.last_v = ctrl.ws.v
    ctrl.state.k += 1
    return u

def _take_terms(ctrl: Any, call: TermsCall) -> None:
    """This step's H, Hs, z and gs from the terms call (H is bound to its output buffer)."""
    r = call.ff.res
    ctrl.hess.take(r["H"], r["Hs"])
    ctrl.state.H_moved = True
    ctrl.ws.z[:] = call.z
    ctrl.ws.gs[:] = call.gs
