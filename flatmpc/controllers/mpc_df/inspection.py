"""Read-only views of an MPC-DF controller: its QP, condition numbers and a readable summary.

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`; nothing here changes the
controller's state. ``qp_problem(scaled=True)`` is the last step's QP, ``condition_numbers()``
those of H and Hs, ``describe()`` the formulation, the hot path and the solver as text.
"""

from __future__ import annotations

import numpy as np

from flatmpc.qp import QPProblem

__all__ = ["InspectionMixin"]


class InspectionMixin:
    """Read-only views of :class:`MPCDFController` (module docstring)."""

    def qp_problem(self, scaled: bool = True) -> QPProblem:
        """The QP of the last step (scaled as the solver sees it, or in V's units).

        Built from the controller's own data (H, the last gs, the box and rows), so it is the
        step's QP also when the unconstrained path did not call the backend.
        """
        p = QPProblem(self.Hs, self.ws.gs, self._lbs, self._ubs, self.rows.A, self.rows.l, self.rows.u)
        if scaled:
            return p
        dv, c = self.Dv, self.cost_scale
        A = p.A / dv[None, :]
        return QPProblem(self.H, p.g * c / dv, p.lb * dv, p.ub * dv, A, p.l, p.u)

    def condition_numbers(self) -> dict[str, float]:
        """2-norm condition numbers and diagonal ranges of H unscaled and scaled."""
        return {
            "cond_H": float(np.linalg.cond(self.H)),
            "cond_Hs": float(np.linalg.cond(self.Hs)),
            "H_minus_R_max": float(np.max(np.abs(self.H - self.Rbar))),
            "H_diag_max": float(np.max(np.diag(self.H))),
            "Hs_diag_max": float(np.max(np.diag(self.Hs))),
        }

    def divergence_advice(self) -> str | None:
        """What in this formulation can let a closed loop diverge, with the fix; None when nothing is known.

        Asked by the simulator when a run diverges. A u-held prediction whose within-sample feedback
        K = dv/dx varies with the state (decided symbolically) but is frozen at the operating point
        predicts the chain wrongly away from it, by as much as K changes (a tanh friction's slope at
        rest is many times its slope in motion).
        """
        o = self.options
        if o.prediction_hold != "u" or o.hold_update_tol is not None:
            return None
        from flatmpc.controllers.mpc_df.problem import feedback_varies

        if not feedback_varies(self.ocp):
            return None
        plan, cli = ("", "") if self.linear else (", linearization='plan'", " --set linearization=plan")
        return (f"{self.name} predicts with u held and the within-sample feedback K = dv/dx frozen at the operating "
                f"point, but K varies with the state of {self.system.name!r}, so the prediction is wrong away from "
                f"that point. Re-discretize it along the plan (hold_update_tol=0.05{plan}; CLI: --set "
                f"hold_update_tol=0.05{cli}), or predict with v held (prediction_hold='v'); a longer horizon (Np) "
                "may be needed as well.")

    def __repr__(self) -> str:
        o = getattr(self, "options", None)
        if o is None:
            return f"{type(self).__name__}(under construction)"
        return (f"{type(self).__name__}({self.name!r}, {self.system.name!r}, Ts={o.Ts:g}, Np={o.Np}, "
                f"engine={getattr(self, 'engine', '?')!r}, solver={getattr(self, 'solver_name', '?')!r})")

    def _force_rows_kind(self) -> str:
        """How the actuator rows see the input map (for :meth:`describe`)."""
        if self.monotone_rows is not None:
            return "exact on the input map's affine combination: " + self.monotone_rows.describe(
                self.system.input_names, self.maps.v_names)
        return "exact (the input map affine)" if self.rows.layout.exact else "linearized along the previous plan"

    def describe(self) -> str:
        """Readable summary of the formulation, the hot path and the solver."""
        o = self.options
        lines = [
            f"{self.name}: MPC-DF on {self.system.name}, Ts = {o.Ts} s, Np = {o.Np}, nu = {self.nu}, "
            f"disturbance model {o.disturbance_model!r} (n_preview = {self.n_preview}), terminal cost "
            f"{self.terminal_cost!r}" + (f" (chosen by 'auto'; unconstrained horizon law |lambda| "
                                         f"{self.horizon_radius:.5g})" if self.horizon_radius is not None else "")
            + (f", tail input weight x{self.terminal_rho:g}" if self.terminal_cost == "bounded_dare" else ""),
            f"state map {self.maps.state_map_kind!r}: "
            + (
                "z = M x + N dbar from precomputed matrices (no CasADi call for z)"
                + (", constant H" if self.pred.hold_jac is None else ", H re-condensed with the hold (below)")
                if self.linear
                else "linearized at (x, dbar) every step (one FastFunction call); H rebuilt when S moves by more "
                f"than {o.hessian_update_tol:g} (relative)"
            ),
            "prediction: " + (
                "v held over each sample (the Brunovsky chain's exact ZOH; the plant must hold v: inner loop)"
                if o.prediction_hold == "v"
                else "u held over each sample (the plant's zero-order hold), v moving inside it with the state"
                + (" and the previewed disturbance" if self.terms.Pd is not None else "")
                + (", K at the operating point" if self.pred.hold_jac is None else
                   f", re-discretized {'along the plan' if o.hold_update_along == 'plan' else 'at the measured state'}"
                   f" when K moves by more than {o.hold_update_tol:g} "
                   f"({self.state.n_hold_updates} times since the reset)")
            ),
            f"QP: {self.NU} variables, {self.rows.A.shape[0]} rows ({self.n_state_rows} state, {self.n_force_rows} "
            f"actuator, the latter {self._force_rows_kind()}); solver {self.qp.name!r} via {self.qp.path}",
            f"scaling: {'on' if o.scaling else 'OFF'}, cond(H) = {np.linalg.cond(self.H):.3g}, "
            f"cond(Hs) = {np.linalg.cond(self.Hs):.3g}, max diag H = {np.max(np.diag(self.H)):.3g}, cost scale "
            f"c = {self.cost_scale:.3g}",
            f"input map: {self.maps.input_map.name()} ({self.maps.input_map_kind}), "
            f"FastFunction mode {self._alpha_u.mode}",
        ]
        if self._engine is not None and self._engine.rows:
            hold = ("the constructed stage hold (a constant within-sample feedback: nothing to re-discretize, no "
                    "residual), " if self._engine.k.fixed_hold else
                    "the feedback along the plan, the re-discretization and re-condensing when it moved, residual, ")
            lines.append(f"step: one C call with QP rows (engine 'c', {self._engine.library}): flat coordinates, "
                         + hold + "gradient, state and actuator rows, DAQP with its re-linearization, input map; "
                         "recovery and fallback in Python")
        elif self._engine is not None and getattr(self._engine, "nonlinear", False):
            lines.append(f"step: one C call with QP rows, nonlinear state map (engine 'c', {self._engine.library}): "
                         "the iterations along the plan (chain, re-discretization, the plant's samples with the "
                         "merit's backtracking), state and actuator rows, DAQP, input map; recovery and fallback "
                         "in Python")
        elif self._engine is not None:
            lines.append(f"step: one C call per step (engine 'c', {self._engine.library}): flat coordinates, condensed "
                         "gradient" + ("" if self.linear else " and Hessian") + ", box QP (boxqp) and input map")
        else:
            why = "" if self.engine_reason is None else f": {self.engine_reason}"
            lines.append(f"step: Python (engine 'python'{why})")
        if self._step_ff is not None and self._engine is None:
            lines.append(
                f"hot path: one {self._step_ff.mode} call x, dbar, preview -> z, gs, -Hs^-1 gs"
                + (" and u" if self._fused else "")
                + ("; the QP backend only when that leaves the box (exact)" if self.unconstrained_path
                   else "; the QP backend every step")
            )
        lines.append("reference: flat origin (regulation)" if self.reference is None else
                     f"reference: {self.reference!r}, previewed over the horizon"
                     + (" (constant: folded into g once)" if not self._tracker.live else ""))
        if self.options.quantities:
            lines.append("quantity weights: " + ", ".join(f"{k} {w:g}" for k, w in self.options.quantities.items())
                         + " (linear in z, v, dbar; stages k = 0 .. Np-1)")
        return "\n".join(lines)
