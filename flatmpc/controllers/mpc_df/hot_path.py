"""The hot path of MPC-DF for linear state maps: one compiled call per step (package docstring).

Call contract
-------------
``build_step_function(ocp, problem, Hs, guard, make_function) -> StepFunction`` (constructor,
linear state maps only; MX symbols beyond a small size, :func:`step_symbols`, so that the generated
C does not grow with Np) generates the per-step FastFunction from (x, dbar, preview, v_qp) and the
constant matrices (passed as inputs, set once) to z, gs, the unconstrained plan, its largest
scaled bound violation, ``chk`` and, for an explicit input map, u; the frozen
:class:`StepFunction` names its argument and result buffers (the controller's z, gs and preview
are views of them). ``linear_step(ctrl, sf, t, x, dbar, preview)`` is the controller's Python
step on it and returns u (a buffer of the controller): one call, the QP backend only when the plan
leaves the box or there are rows, then one more call for u.
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df.ocp import FlatOCP
from flatmpc.errors import DimensionError, reraise_interrupt

if TYPE_CHECKING:
    from flatmpc.controllers.input_guard import InputGuard
    from flatmpc.controllers.mpc_df.problem import CondensedProblem, CondensedTerms

__all__ = ["SX_MAX_PRODUCT_TERMS", "StepFunction", "build_step_function", "linear_step", "product_terms",
           "step_symbols", "wrong_shape"]

_ns = time.perf_counter_ns


SX_MAX_PRODUCT_TERMS = 200
"""Largest :func:`product_terms` built with SX symbols; larger step functions use MX (see
:func:`step_symbols`, where the value is measured)."""


def product_terms(NU: int, nx: int, n_pv: int, Np: int) -> int:
    """Scalar multiply-adds of the step function's matrix products with SX symbols.

    M x (nx^2), Fs z (NU nx), K gs (NU^2) and, with the preview model (``n_pv`` = n_dbar, else
    0), Gs preview + Gds dbar (NU (Np + 1) n_pv); N dbar (nx n_dbar, independent of Np) is left
    out. This is what makes an SX source grow with Np (NU = Np nu).
    """
    return nx * nx + NU * nx + NU * NU + NU * (Np + 1) * n_pv


def step_symbols(NU: int, nx: int, n_pv: int, Np: int) -> str:
    """``"SX"`` when ``product_terms(...) <= SX_MAX_PRODUCT_TERMS``, else ``"MX"``.

    Why (measured 2026-12-15, compiled step function of the quarter car, nx = 4, nu = 1,
    n_dbar = 3, min of 7 x 20000 calls, machine shared, load average 1.9-2.4 on 2 vCPUs, so the
    call times scatter by about +-0.3 us between runs):

    ============================  ======  ===========================  ==================
    case (product terms)          NU      call SX / MX [us]            C source SX / MX [MB]
    ============================  ======  ===========================  ==================
    default, Np 3 (37)            3       0.26 / 0.88                  0.013 / 0.013
    default, Np 5 (61)            5       0.48-0.70 / 0.51-1.18        0.015 / 0.013
    default, Np 10 (156)          10      0.79-1.02 / 0.67-1.27        0.023 / 0.013
    default, Np 20 (496)          20      1.38 / 1.16                  0.048 / 0.013
    highway_bump, Np 5 (151)      5       0.36-0.76 / 0.64-0.71        0.022 / 0.013
    highway_bump, Np 10 (486)     10      0.72 / 1.06                  0.047 / 0.014
    highway_bump, Np 20 (1756)    20      2.26 / 2.93                  0.136 / 0.014
    ============================  ======  ===========================  ==================

    The MX source is ~0.013 MB at any Np (0.0128 MB at Np 20 and at Np 400 on the default
    scenario); the SX source grows with the product terms (about Np^2: 3.1 MB at Np 200, 12.4 MB
    with preview). SX is at most ~0.7 us per call faster, and only on the small cases; the rule
    keeps it where its source stays within 2x of the MX one (<= 200 terms, <= 0.023 MB) and the
    difference is within the scatter or in SX's favour, and uses MX from there on so that the
    build cost does not grow with Np. Both give the same results (the buffer-mode closed loops
    of tests/test_mpc_df_build_size.py agree to 1e-10 relative).
    """
    return "SX" if product_terms(NU, nx, n_pv, Np) <= SX_MAX_PRODUCT_TERMS else "MX"


def _sx_callable(f: ca.Function, nx: int, nu: int, nb: int, n_p: int) -> bool:
    """Whether the input map ``f(x, v, dbar, p)`` takes SX symbols (not a rootfinder)."""
    try:
        f(ca.SX.sym("x", nx), ca.SX.sym("v", nu), ca.SX.sym("d", nb), ca.SX.sym("p", n_p))
    except (RuntimeError, NotImplementedError, TypeError) as exc:
        reraise_interrupt(exc)
        return False
    return True


@dataclasses.dataclass(frozen=True, eq=False)
class StepFunction:
    """The per-step FastFunction of a linear state map and its buffers (module docstring).

    Inputs written per step: ``x`` (nx,), ``dbar`` (n_dbar,) or None, ``preview`` (Np n_dbar,) or None
    (the preview model only), ``v_qp`` (nu,) the QP's first move, ``g0s`` (NU,) the constant part of gs
    (the reference's terms and the residual's gradient added by the controller). Outputs: ``z``, ``gs``,
    ``V`` (the unconstrained plan [unit(v)]), ``viol`` (its largest scaled bound violation), ``chk``
    (non-finite when z or gs is) and, for an explicit input map (``fused``), ``u`` = input_map(x, V_0,
    dbar), ``u_qp`` = input_map(x, v_qp, dbar) and the decoupling check's ``screen`` / ``screen_qp`` at
    them (None without the check). ``fused_qp_u``: u after a QP solve from a second call of the whole
    function (small SX functions; else the input map's own call).
    """

    ff: FastFunction
    x: np.ndarray
    dbar: np.ndarray | None
    preview: np.ndarray | None
    v_qp: np.ndarray
    g0s: np.ndarray
    z: np.ndarray
    gs: np.ndarray
    V: np.ndarray
    viol: np.ndarray
    chk: np.ndarray
    u: np.ndarray | None
    u_qp: np.ndarray | None
    screen: np.ndarray | None
    screen_qp: np.ndarray | None
    fused: bool
    fused_qp_u: bool

    def load_terms(self, terms: CondensedTerms, Hs: np.ndarray) -> None:
        """The condensed terms' matrices into the function's inputs: Fs, with the preview model Gs and Gds, and
        K = -Hs^-1 (at construction, and after a re-condensed prediction; g0s is the caller's)."""
        a = self.ff.arg  # a matrix with one row or column has a 1-D buffer
        a["Fs"][:] = terms.Fs.reshape(a["Fs"].shape)
        if "Gs" in a:
            a["Gs"][:] = terms.Gs.reshape(a["Gs"].shape)
            a["Gds"][:] = terms.Gds.reshape(a["Gds"].shape)
        a["K"][:] = -np.linalg.inv(Hs).reshape(a["K"].shape)


def build_step_function(ocp: FlatOCP, problem: CondensedProblem, Hs: np.ndarray, guard: InputGuard,
                        make_function: Callable[[ca.Function], FastFunction]) -> StepFunction:
    """The per-step FastFunction of a linear state map (package docstring, "Hot path").

    Inputs: x, dbar, preview (row-major (Np, n_dbar)), v_qp, and the constant matrices, set
    once here (they are inputs, not constants, so the generated C depends only on the
    dimensions and the input map and is compiled once per model, horizon and model kind).
    Outputs: z, gs, the unconstrained plan V = Dv (-Hs^-1 gs) [unit(v)], viol = the largest
    scaled bound violation of that plan (<= 0: inside the box), chk = sum(gs) + sum(z) (non-finite
    when any of them is), and, for an explicit input map, u = input_map(x, V_0, dbar) and
    u_qp = input_map(x, v_qp, dbar).

    Symbols: see :func:`step_symbols`. With MX the products with the constant matrices are
    ``casadi_mtimes`` loops in the generated C, whose size does not depend on Np; with SX
    every product expands into its scalar operations (NU^2 for K gs alone).
    """
    s, maps, terms = ocp.system, ocp.maps, problem.terms
    nx, nu, nb, Np, NU = ocp.nx, ocp.nu, ocp.n_dbar, ocp.Np, ocp.NU
    pv_model = ocp.preview_model and nb > 0
    kind = step_symbols(NU, nx, nb if pv_model else 0, Np)
    T = ca.SX if kind == "SX" else ca.MX
    sx = T.sym
    ins: dict[str, ca.SX | ca.MX] = {"x": sx("x", nx)}
    if nb:
        ins["dbar"] = sx("dbar", nb)
    if pv_model:
        ins["preview"] = sx("preview", Np * nb)
    ins.update({"v_qp": sx("v_qp", nu), "p": sx("p", s.n_p), "M": sx("M", nx, nx), "z0": sx("z0", nx)})
    if nb:
        ins["N"] = sx("N", nx, nb)
    ins.update({"Fs": sx("Fs", NU, nx), "g0s": sx("g0s", NU)})
    if pv_model:
        ins.update({"Gs": sx("Gs", NU, Np * nb), "Gds": sx("Gds", NU, nb)})
    ins.update({"K": sx("K", NU, NU), "Dv": sx("Dv", NU), "lbs": sx("lbs", NU), "ubs": sx("ubs", NU)})
    x = ins["x"]
    d = ins.get("dbar", T(0, 1))
    z = ca.mtimes(ins["M"], x) + ins["z0"]
    if nb:
        z += ca.mtimes(ins["N"], d)
    gs = ca.mtimes(ins["Fs"], z) + ins["g0s"]
    if pv_model:
        gs += ca.mtimes(ins["Gs"], ins["preview"]) + ca.mtimes(ins["Gds"], d)
    Vs = ca.mtimes(ins["K"], gs)
    V = ins["Dv"] * Vs
    outs: dict[str, ca.SX | ca.MX] = {
        "z": z,
        "gs": gs,
        "V": V,
        "viol": ca.mmax(ca.vertcat(Vs - ins["ubs"], ins["lbs"] - Vs)),
        "chk": ca.sum1(gs) + ca.sum1(z),
    }
    # Fused only for an input map that can be generated to C (SX-callable): an MX call would
    # accept a rootfinder map too, but CasADi's Newton rootfinder has no C code generation,
    # so the whole step function would lose its compiled build.
    fused = _sx_callable(maps.input_map, nx, nu, nb, s.n_p)
    if fused:
        outs["u"] = maps.input_map(x, V[:nu], d, ins["p"])
        outs["u_qp"] = maps.input_map(x, ins["v_qp"], d, ins["p"])
        # the decoupling check's screen at both inputs, in the same call (InputGuard.screen_expression)
        scr = guard.screen_expression(x, outs["u"], d, ins["p"])
        if scr is not None:
            outs["screen"] = scr
            outs["screen_qp"] = guard.screen_expression(x, outs["u_qp"], d, ins["p"])
    tag = re.sub(r"[^A-Za-z0-9]", "_", f"{s.name}_{nx}_{nu}_{nb}_{Np}_{'pv' if pv_model else 'nopv'}")
    f = ca.Function(f"mpcdf_step_{tag}", list(ins.values()), list(outs.values()), list(ins), list(outs))
    ff = make_function(f)
    a = ff.arg

    def put(name: str, value: np.ndarray) -> None:  # a matrix with one column has a 1-D buffer
        a[name][:] = np.reshape(value, a[name].shape)

    put("p", ocp.p)
    put("M", problem.M)
    put("z0", problem.z_offset)
    if nb:
        put("N", problem.N)
    put("g0s", terms.g0s)
    put("Dv", terms.Dv)
    put("lbs", problem.lbs)
    put("ubs", problem.ubs)
    r = ff.res
    # after a QP solve, u from a second call of the whole function while it is small (SX); with
    # MX (large horizons) that call repeats the Np-sized products (~100 us at Np = 200): the
    # input map's own FastFunction instead
    sf = StepFunction(
        ff=ff, x=a["x"], dbar=a["dbar"] if nb else None, preview=a["preview"] if pv_model else None, v_qp=a["v_qp"],
        g0s=a["g0s"], z=r["z"], gs=r["gs"], V=r["V"], viol=r["viol"], chk=r["chk"], u=r["u"] if fused else None,
        u_qp=r["u_qp"] if fused else None, screen=r.get("screen"), screen_qp=r.get("screen_qp"), fused=fused,
        fused_qp_u=fused and kind == "SX")
    sf.load_terms(terms, Hs)
    return sf


def wrong_shape(ctrl: Any, x: np.ndarray, dbar: np.ndarray) -> DimensionError:
    """The DimensionError naming the argument of ``step`` whose shape is not the system's."""
    what, got, want = (("x", x.shape, ctrl._x_shape) if x.shape != ctrl._x_shape
                       else ("dbar", dbar.shape, ctrl._dbar_shape))
    detail = (f"the states {list(ctrl.system.state_names)}" if what == "x" else
              f"{ctrl.n_dbar_orders} derivative order(s) of the disturbances {list(ctrl.system.disturbance_names)}"
              ", derivative-major")
    return DimensionError(
        f"{ctrl.name}.step: {what} must have shape {want} ({detail}), received {got}. Pass one sample as a "
        "1-D numpy array; the simulator builds dbar with controller.n_dbar_orders orders."
    )


def linear_step(ctrl: Any, sf: StepFunction, t: float, x: np.ndarray, dbar: np.ndarray,
                preview: np.ndarray) -> np.ndarray:
    """The Python step of a linear state map on its step function ``sf`` (module docstring): u (nu,)."""
    st = ctrl.state
    n_qp0 = st.n_qp  # QP solves of this step (the rows' re-linearization may re-solve): last_iterations
    prof = ctrl._profile
    if prof:
        t0 = _ns()
    if sf.preview is not None:
        ctrl._read_preview(preview)  # checked, into the step function's preview input (ctrl.ws.dpred)
    pred = ctrl.pred
    if pred.hold_jac is not None:  # hold_update_tol: K at x or along the plan (.prediction), before gs
        ctrl._update_hold(x, dbar, ctrl.S, ctrl.Dr)
    sf.x[:] = x
    if sf.dbar is not None:
        sf.dbar[:] = dbar
    tracker = ctrl._tracker
    if tracker is not None and tracker.live and tracker.update(t):
        ctrl._refresh_reference_terms()
    sf.ff()
    if prof:
        t1 = _ns()
    chk = sf.chk[0]
    if ctrl.unconstrained_path and sf.viol[0] <= 0.0 and chk - chk == 0.0:
        # the unconstrained minimizer is inside the box: it is the QP's solution (convex QP)
        ctrl.ws.plan[:] = sf.V
        st.have_plan = True
        st.last_unconstrained = True
        st.last_status = StepStatus.OK
        st.n_unconstrained += 1
        if sf.fused:
            u = sf.u
        else:
            u = ctrl._input_map(x, dbar)
        if prof:
            t2 = t3 = _ns()
    else:
        st.last_unconstrained = False
        if chk - chk == 0.0:
            rows: dict[str, np.ndarray] = {}
            if ctrl.n_state_rows:
                rows.update(ctrl._state_rows(ctrl.S, ctrl.Dr, x, dbar, sf.z))
            if ctrl.force_limits:
                rows.update(ctrl._force_rows(ctrl.S, ctrl.Dr, x, dbar, sf.z))
            if prof:
                t2 = _ns()
            res = ctrl._solve_qp(rows)
            if ctrl.force_limits:
                res = ctrl._relinearize(res, rows, ctrl.S, ctrl.Dr, x, dbar, sf.z)
        else:
            if prof:
                t2 = _ns()
            res = None
        if prof:
            t3 = _ns()
        ctrl._apply(t, res)
        if sf.fused_qp_u:
            sf.v_qp[:] = ctrl.ws.v
            sf.ff()
            u = sf.u_qp
        else:  # large (MX) step functions: the input map alone, not the whole call again
            u = ctrl._input_map(x, dbar)
    guard = ctrl._guard
    if sf.screen is not None and (st.last_unconstrained or sf.fused_qp_u):
        # the decoupling check's screen came with u
        ctrl._finish_screened(t, x, dbar, u, (sf.screen if st.last_unconstrained else sf.screen_qp)[0])
    elif ctrl.force_limits or guard._check is not None:
        ctrl._finish_u(t, x, dbar, u)
    else:
        s = sum(u.tolist())
        if s - s != 0.0:  # nan or inf
            ctrl._nonfinite_u(t, u, x)
    ctrl.state.u_out = u
    if prof:
        t4 = _ns()
        tm = ctrl.timing
        tm[0] = (t1 - t0) * 1e-9
        tm[1] = (t2 - t1) * 1e-9
        tm[2] = (t3 - t2) * 1e-9
        tm[3] = (t4 - t3) * 1e-9
    st.last_v = ctrl.ws.v
    st.last_iterations = st.n_qp - n_qp0
    st.n_iterations += st.last_iterations
    st.k += 1
    return u
