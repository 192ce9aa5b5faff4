"""The NLP solvers: IPOPT / sqpmethod options, buffers and bounds, one solve and its status.

:class:`_SolverMixin` is a part of :class:`~flatmpc.controllers.nmpc.NMPCController`.
:meth:`_plugin_options` gives the nlpsol options (``converge=True``: the converging SQP of cold
starts, ``cold_sqp_iter`` iterations with line search). :meth:`_alloc` (after ``_build``) binds the
solvers to preallocated buffers (``_solve``, ``_solve_conv``; views ``_w``, ``_par``, ``_lam_x``,
``_lam_g``, ``_lbx`` .. ``_ubg``, all in the NLP's scaled units), writes the bounds, builds the
input guard and the reference readers. :meth:`_solve_once` calls one solver from the prepared
guess and returns (StepStatus, failure message, result buffers); :meth:`_classify` is the
package docstring's per-step status rule (scaled constraint violation against
``feasibility_tol`` / ``rti_feasibility_tol``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.nmpc.buffers import _BufferedSolver
from flatmpc.references.base import HorizonReader, ReferenceStates


class _SolverMixin:
    """Solver setup, one solve and the status of its result (module docstring)."""

    def _plugin_options(self, converge: bool = False) -> dict[str, Any]:
        o = self.options
        # show_eval_warnings: CasADi's "NaN detected for output ..." lines; a failed solve is reported once, by flatmpc
        common: dict[str, Any] = {"print_time": False, "record_time": True, "error_on_fail": False,
                                  "show_eval_warnings": False}
        if o.solver == "ipopt":
            ipopt = {
                "tol": o.tol,
                "acceptable_tol": 1e3 * o.tol,
                "max_iter": o.max_iter,
                "print_level": 0,
                "sb": "yes",
                "mu_strategy": "adaptive",
            }
            if o.warm_start:
                ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                              "warm_start_mult_bound_push": 1e-9, "mu_init": 1e-6})
            extra = dict(o.solver_options)
            ipopt.update(extra.pop("ipopt", {}))
            return {**common, "ipopt": ipopt, **extra}
        if o.qpsol == "qrqp":
            qp: dict[str, Any] = {"print_iter": False, "print_header": False, "print_info": False,
                                  "constr_viol_tol": o.qp_tol, "dual_inf_tol": o.qp_tol, "error_on_fail": False}
        elif o.qpsol == "osqp":
            qp = {"osqp": {"eps_abs": o.qp_tol, "eps_rel": o.qp_tol, "verbose": False, "polish": True,
                           "max_iter": 20000},
                  "warm_start_primal": True, "warm_start_dual": True, "error_on_fail": False}
        else:
            qp = {"proxqp": {"eps_abs": o.qp_tol}, "error_on_fail": False}
        sqp: dict[str, Any] = {
            "qpsol": o.qpsol,
            "qpsol_options": qp,
            "max_iter": o.cold_sqp_iter if converge else o.max_sqp_iter,
            "tol_pr": o.sqp_tol,
            "tol_du": o.sqp_tol,
            "hessian_approximation": "exact",
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
        }
        if o.max_sqp_iter == 1 and not converge:
            sqp["max_iter_ls"] = 0  # real-time iteration: the full Newton step
        return {**common, **sqp, **dict(o.solver_options)}

    def _alloc(self) -> None:
        dec = self._dec
        # the solver is called through preallocated buffers (no DM conversions per step): its
        # inputs are the warm start, parameters and bounds, written in place
        self._solve = _BufferedSolver(self.solver)
        arg = self._solve.arg
        self._solve_conv = None if self._solver_conv is None else _BufferedSolver(self._solver_conv, arg)
        self._solve_conv_alt = None if self._solver_conv_alt is None else _BufferedSolver(self._solver_conv_alt, arg)
        self._solve_alt = None if self._solver_alt is None else _BufferedSolver(self._solver_alt, arg)
        self._w, self._par, self._lam_x, self._lam_g = arg["x0"], arg["p"], arg["lam_x0"], arg["lam_g0"]
        self._par[self._p_idx["p"]] = self.p
        self._lbx, self._ubx, self._lbg, self._ubg = arg["lbx"], arg["ubx"], arg["lbg"], arg["ubg"]
        self._lbx[:], self._ubx[:] = -np.inf, np.inf
        lo, hi, sc = (self.v_min, self.v_max, self._vs) if self.decision == "v" else (self.u_min, self.u_max, self._us)
        if self.decision in self._bounded:  # simple bounds on the decision
            self._w_idx.view(self._lbx, dec)[:] = (lo / sc)[:, None]
            self._w_idx.view(self._ubx, dec)[:] = (hi / sc)[:, None]
        self._lbg[:], self._ubg[:] = 0.0, 0.0
        if self._g_bound is not None:
            lo, hi, sc = ((self.v_min, self.v_max, self._vs) if self._g_bound == "v"
                          else (self.u_min, self.u_max, self._us))
            self._g_idx.view(self._lbg, self._g_bound)[:] = (lo / sc)[:, None]
            self._g_idx.view(self._ubg, self._g_bound)[:] = (hi / sc)[:, None]
        if "S" in self._w_idx:  # soft limits: e >= 0, (q - lo)/w + e >= 0, (q - hi)/w - e <= 0
            self._w_idx.view(self._lbx, "S")[:] = 0.0
            self._g_idx.view(self._ubg, "slo")[:] = np.inf
            self._g_idx.view(self._lbg, "shi")[:] = -np.inf
            for j, (_, _, _, lo_j, hi_j) in enumerate(self.options.soft_limits):
                if not math.isfinite(lo_j):
                    self._g_idx.view(self._lbg, "slo")[j, :] = -np.inf
                if not math.isfinite(hi_j):
                    self._g_idx.view(self._ubg, "shi")[j, :] = np.inf
        from flatmpc.controllers.limits_support import InputGuard

        lim = self._input_limits
        slack = np.zeros(self._nu)  # IPOPT relaxes each (scaled) bound by bound_relax_factor * max(1, |bound|)
        if self.options.solver == "ipopt" and lim[0] is not None:
            factor = float(dict(self.options.solver_options).get("ipopt", {}).get("bound_relax_factor", 1e-8))
            mag = np.maximum(np.abs(np.nan_to_num(lim[0], posinf=0.0, neginf=0.0)),
                             np.abs(np.nan_to_num(lim[1], posinf=0.0, neginf=0.0)))
            slack = 2.0 * factor * np.maximum(mag, self._us)  # u is scaled by _us in the NLP
        self._guard = InputGuard(self.system, self.maps, lim[0], lim[1], self.name, self.p, solver_slack=slack)
        self._u_last: np.ndarray | None = None
        # views by name (scaled)
        self._W_X = self._w_idx.view(self._w, "X")
        self._W_C = self._w_idx.view(self._w, dec)
        self._P_x0 = self._p_idx.view(self._par, "x0")[:, 0]
        self._P_D = self._p_idx.view(self._par, "dbar_nodes")
        self._u_out = np.zeros(self._nu)
        self._plan_U = np.zeros((self._nu, self._Np))  # last good plan, physical units
        self._ref: HorizonReader | None = None
        if self.reference is not None:
            Np, nx = self._Np, self._nx
            self._ref = HorizonReader(self.reference, self.options.Ts, np.arange(Np + 1))  # k = 0..Np
            self._ref_states = ReferenceStates(self.maps, self.p, "auto", capacity=8 * (Np + 1))
            self._ref_X = np.zeros((Np + 1, nx))
            self._P_Xref = self._p_idx.view(self._par, "x_ref")
            self._P_Vref = self._p_idx.view(self._par, "v_ref")
            self._ref_u = FastFunction(self.maps.input_map, mode="buffer") if self.decision == "u" else None
            if self._ref_u is not None:
                self._ref_u.arg["p"][:] = self.p
            self._ref_fill(0.0)

    def _solve_once(self, solver: _BufferedSolver, rti: bool) -> tuple[StepStatus, str, dict[str, np.ndarray]]:
        """One solver call from the prepared guess: (status, failure message, result buffers)."""
        t0 = time.perf_counter()
        solver()
        self.last_solver_time += time.perf_counter() - t0
        st = solver.stats()
        self.last_stats = st
        self.last_return_status = str(st.get("return_status", ""))
        self.last_iterations += int(st.get("iter_count", 0))
        res = solver.res
        status, msg = self._classify(st, res["x"], res["lam_x"], res["lam_g"], float(res["f"][0]), res["g"], rti)
        return status, msg, res

    def _solve_with_retry(self, solver: _BufferedSolver, alt: _BufferedSolver | None, rti: bool
                          ) -> tuple[StepStatus, str, dict[str, np.ndarray]]:
        """One solve from the prepared guess and, when it fails and there is one (``hessian="auto"``), the same
        solve with the Gauss-Newton Hessian from the same guess."""
        status, msg, res = self._solve_once(solver, rti=rti)
        if status is StepStatus.FALLBACK and alt is not None:
            status, msg2, res = self._solve_once(alt, rti=rti)
            if status is StepStatus.FALLBACK:
                msg = f"{msg}; with the Gauss-Newton Hessian: {msg2}"
        return status, msg, res

    def _converge(self) -> tuple[StepStatus, str, dict[str, np.ndarray]]:
        """The converging SQP from the prepared guess (its retry with Gauss-Newton's Hessian included)."""
        return self._solve_with_retry(self._solve_conv, self._solve_conv_alt, rti=False)

    def _continue_cold(self, status: StepStatus, msg: str, res: dict[str, np.ndarray]
                       ) -> tuple[StepStatus, str, dict[str, np.ndarray]]:
        """IPOPT on a cold start: a solve stopped at ``max_iter`` (rejected, or feasible but not converged)
        continues from its last iterate and multipliers until it converges or ``cold_max_iter`` iterations are
        spent in the step."""
        o = self.options
        while (status is not StepStatus.OK and o.solver == "ipopt"
               and self.last_return_status == "Maximum_Iterations_Exceeded"
               and self.last_iterations + o.max_iter <= o.cold_max_iter):
            self._w[:], self._lam_x[:], self._lam_g[:] = res["x"], res["lam_x"], res["lam_g"]
            status, msg, res = self._solve_once(self._solve, rti=False)
        return status, msg, res

    def _classify(
        self, st: Mapping[str, Any], w: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray, f: float, g: np.ndarray,
        rti: bool = True,
    ) -> tuple[StepStatus, str]:
        o = self.options
        finite = bool(np.all(np.isfinite(w)) and np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g))
                      and math.isfinite(f))
        if not finite:
            return StepStatus.FALLBACK, f"solver returned non-finite numbers ({self.last_return_status})"
        viol = float(np.max(np.maximum(self._lbg - g, g - self._ubg), initial=0.0))
        viol = max(viol, float(np.max(np.maximum(self._lbx - w, w - self._ubx), initial=0.0)))
        rs = self.last_return_status
        rti = rti and o.solver == "sqp" and o.max_sqp_iter == 1
        if st.get("success", False) and viol <= o.feasibility_tol:
            return StepStatus.OK, ""
        if rti and rs == "Maximum_Iterations_Exceeded":
            if viol <= o.rti_feasibility_tol:
                return StepStatus.OK, ""  # the real-time iteration: one full QP step by design
        elif o.solver == "sqp" and rs == "Search_Direction_Becomes_Too_Small" and viol <= o.feasibility_tol:
            return StepStatus.OK, ""  # the QP step vanished: a KKT point to the QP's accuracy
        elif rs in ("Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded",
                    "Search_Direction_Becomes_Too_Small"):
            if viol <= o.feasibility_tol:
                return StepStatus.INACCURATE, ""
        return StepStatus.FALLBACK, f"{o.solver} returned {rs!r} (scaled constraint violation {viol:.2e})"
