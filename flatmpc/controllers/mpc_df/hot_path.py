"""The hot path of MPC-DF for linear state maps: one compiled call per step (package docstring).

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`. ``_build_step_function()``
(constructor, linear state maps only; MX symbols beyond a small size, :func:`step_symbols`, so
that the generated C does not grow with Np) generates the per-step FastFunction from (x, dbar,
preview, v_qp) and the constant matrices (passed as inputs, set once) to z, gs, the
unconstrained plan, its largest scaled bound violation, ``chk`` and, for an explicit input map,
u; it binds the argument and result buffers as attributes. ``step(t, x, dbar, preview)``
returns u (a buffer of the controller): one call, the QP backend only when the plan leaves the
box or there are rows, then one more call for u; a nonlinear state map is delegated to
``_step_general`` (:mod:`.nonlinear`).
"""

from __future__ import annotations

import re
import time

import casadi as ca
import numpy as np

from flatmpc.controllers.base import StepStatus
from flatmpc.errors import DimensionError, reraise_interrupt

__all__ = ["SX_MAX_PRODUCT_TERMS", "HotPathMixin", "product_terms", "step_symbols"]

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


class HotPathMixin:
    """The linear-state-map step of :class:`MPCDFController` (module docstring)."""

    def _build_step_function(self) -> None:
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
        s = self.system
        nx, nu, nb, Np, NU = self.nx, self.nu, self.n_dbar, self.Np, self.NU
        pv_model = self.preview_model and nb > 0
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
        self._fused = _sx_callable(self.maps.input_map, nx, nu, nb, s.n_p)
        if self._fused:
            outs["u"] = self.maps.input_map(x, V[:nu], d, ins["p"])
            outs["u_qp"] = self.maps.input_map(x, ins["v_qp"], d, ins["p"])
            # the decoupling check's screen at both inputs, in the same call (InputGuard.screen_expression)
            scr = self._guard.screen_expression(x, outs["u"], d, ins["p"])
            if scr is not None:
                outs["screen"] = scr
                outs["screen_qp"] = self._guard.screen_expression(x, outs["u_qp"], d, ins["p"])
        tag = re.sub(r"[^A-Za-z0-9]", "_", f"{s.name}_{nx}_{nu}_{nb}_{Np}_{'pv' if pv_model else 'nopv'}")
        f = ca.Function(f"mpcdf_step_{tag}", list(ins.values()), list(outs.values()), list(ins), list(outs))
        ff = self._reference_function(f)
        a = ff.arg

        def put(name: str, value: np.ndarray) -> None:  # a matrix with one column has a 1-D buffer
            a[name][:] = np.reshape(value, a[name].shape)

        put("p", self.p)
        put("M", self.M)
        put("z0", self.z_offset)
        if nb:
            put("N", self.N)
        put("Fs", self.terms.Fs)
        put("g0s", self.terms.g0s)
        if pv_model:
            put("Gs", self.terms.Gs)
            put("Gds", self.terms.Gds)
        put("K", -np.linalg.inv(self.Hs))
        put("Dv", self.Dv)
        put("lbs", self._lbs)
        put("ubs", self._ubs)
        self._step_ff = ff
        self._g0s_arg = a["g0s"]  # written by prediction._write_g0s (the C step points it at its own field)
        self._ax, self._avqp = a["x"], a["v_qp"]
        self._ad = a["dbar"] if nb else None
        if pv_model:
            self._dpred = a["preview"]  # the previewed dbar, used by the rows too
        self._reads_preview = pv_model
        r = ff.res
        self._z = r["z"]
        self._gs = r["gs"]
        self._resV = r["V"]
        self._viol, self._chk = r["viol"], r["chk"]
        self._u_unc = r["u"] if self._fused else None
        self._u_qp = r["u_qp"] if self._fused else None
        self._screen_unc, self._screen_qp = r.get("screen"), r.get("screen_qp")
        # after a QP solve, u from a second call of the whole function while it is small (SX); with
        # MX (large horizons) that call repeats the Np-sized products (~100 us at Np = 200): the
        # input map's own FastFunction instead
        self._fused_qp_u = self._fused and kind == "SX"

    def _wrong_shape(self, x: np.ndarray, dbar: np.ndarray) -> None:
        """DimensionError naming the argument of ``step`` whose shape is not the system's."""
        what, got, want = (("x", x.shape, self._x_shape) if x.shape != self._x_shape
                           else ("dbar", dbar.shape, self._dbar_shape))
        detail = (f"the states {list(self.system.state_names)}" if what == "x" else
                  f"{self.n_dbar_orders} derivative order(s) of the disturbances {list(self.system.disturbance_names)}"
                  ", derivative-major")
        raise DimensionError(
            f"{self.name}.step: {what} must have shape {want} ({detail}), received {got}. Pass one sample as a "
            "1-D numpy array; the simulator builds dbar with controller.n_dbar_orders orders."
        )

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """Input u (nu,) [unit(u)] for the sample at t [s] (see the package docstring).

        ``x`` (nx,) the measured state; ``dbar`` (n_dbar_orders * nd,) the disturbances and their
        derivatives, derivative-major; ``preview`` (n_preview, n_dbar) the previewed dbar at the next
        samples (``n_preview`` is Np under the preview model, else 0: an empty (0, n_dbar) array). The
        returned array is a buffer of the controller, overwritten by the next step. Raises
        DimensionError for an x or dbar of another shape than the system's, or a preview of another
        shape than (Np, n_dbar) under the preview model.
        """
        if x.shape != self._x_shape or dbar.shape != self._dbar_shape:
            self._wrong_shape(x, dbar)
        if self._engine is not None:
            return self._step_c(t, x, dbar, preview)
        ff = self._step_ff
        if ff is None:
            return self._step_general(t, x, dbar, preview)
        st = self.state
        n_qp0 = st.n_qp  # QP solves of this step (the rows' re-linearization may re-solve): last_iterations
        prof = self._profile
        if prof:
            t0 = _ns()
        if self._reads_preview:
            self._read_preview(preview)  # checked, into the step function's preview input (_dpred)
        if self.pred.hold_jac is not None:  # hold_update_tol: K at x or along the plan (.prediction), before gs
            self._update_hold(x, dbar, self.S, self.Dr)
        self._ax[:] = x
        if self._ad is not None:
            self._ad[:] = dbar
        if self._tracker is not None and self._tracker.live and self._tracker.update(t):
            self._refresh_reference_terms()
        ff()
        if prof:
            t1 = _ns()
        chk = self._chk[0]
        if self.unconstrained_path and self._viol[0] <= 0.0 and chk - chk == 0.0:
            # the unconstrained minimizer is inside the box: it is the QP's solution (convex QP)
            self._plan[:] = self._resV
            st.have_plan = True
            st.last_unconstrained = True
            st.last_status = StepStatus.OK
            st.n_unconstrained += 1
            if self._fused:
                u = self._u_unc
            else:
                u = self._input_map(x, dbar)
            if prof:
                t2 = t3 = _ns()
        else:
            st.last_unconstrained = False
            if chk - chk == 0.0:
                rows: dict[str, np.ndarray] = {}
                if self.n_state_rows:
                    rows.update(self._state_rows(self.S, self.Dr, x, dbar, self._z))
                if self.force_limits:
                    rows.update(self._force_rows(self.S, self.Dr, x, dbar, self._z))
                if prof:
                    t2 = _ns()
                res = self._solve_qp(rows)
                if self.force_limits:
                    res = self._relinearize(res, rows, self.S, self.Dr, x, dbar, self._z)
            else:
                if prof:
                    t2 = _ns()
                res = None
            if prof:
                t3 = _ns()
            self._apply(t, res)
            if self._fused_qp_u:
                self._avqp[:] = self._v
                ff()
                u = self._u_qp
            else:  # large (MX) step functions: the input map alone, not the whole call again
                u = self._input_map(x, dbar)
        if self._screen_unc is not None and (st.last_unconstrained or self._fused_qp_u):
            # the decoupling check's screen came with u
            self._finish_screened(t, x, dbar, u, (self._screen_unc if st.last_unconstrained else self._screen_qp)[0])
        elif self.force_limits or self._guard._check is not None:
            self._finish_u(t, x, dbar, u)
        else:
            s = sum(u.tolist())
            if s - s != 0.0:  # nan or inf
                self._nonfinite_u(t, u, x)
        self._u_ret = u
        if prof:
            t4 = _ns()
            tm = self.timing
            tm[0] = (t1 - t0) * 1e-9
            tm[1] = (t2 - t1) * 1e-9
            tm[2] = (t3 - t2) * 1e-9
            tm[3] = (t4 - t3) * 1e-9
        st.last_v = self._v
        st.last_iterations = st.n_qp - n_qp0
        st.n_iterations += st.last_iterations
        st.k += 1
        return u
