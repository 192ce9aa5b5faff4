"""From the QP to the applied input of MPC-DF: solve, plan, fallback, input map, input guard.

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`. ``_solve_qp(rows)`` is one
backend solve with the current gs, warm-started as the options say; ``_apply(t, res)`` takes the
plan from a solved result or applies the fallback (the shifted previous plan clipped to the v
bounds, an event, ``last_status = FALLBACK``); ``_input_map(x, dbar)`` evaluates u for the
plan's first move into the u buffer; ``_finish_u(t, x, dbar, u)`` makes the applied u safe in
place: where the input map gives no u (non-finite or singular) and the plan's v asks beyond every
input's limits, those limits in v's direction (``InputGuard.reach``, a ``"clip"`` event);
else the plant's LQR law about the current target, or the last input where the input map's request
points away from it, else the law at the operating point (inputs asked beyond their limits kept
at those); clipped to the input limits, logged.
"""

from __future__ import annotations

import time

import numpy as np

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.input_guard import NUDGE_REL
from flatmpc.controllers.mpc_df.recovery import StepQP
from flatmpc.qp import QPResult

_INF = float("inf")

__all__ = ["ApplyMixin"]


class ApplyMixin:
    """Solve, plan update, fallback and applied input of :class:`MPCDFController` (module docstring)."""

    def _shifted_plan(self) -> np.ndarray:
        """The previous plan shifted one step, its last move repeated [unit(v)]; zeros before any plan."""
        if not self.state.have_plan:
            return np.zeros(self.NU)
        nu = self.nu
        return np.concatenate([self.ws.plan[nu:], self.ws.plan[-nu:]])

    def _solve_qp(self, rows: dict[str, np.ndarray], H: np.ndarray | None = None) -> QPResult:
        """One backend solve with the current gs (and rows, and a new scaled H), warm-started as the
        options say: backends that take a primal guess get the shifted previous plan (scaled), or
        v_ref before the first plan."""
        st = self.state
        x0 = None
        if self.qp.accepts_x0 and self.options.warm_start:
            x0 = self._shifted_plan() / self.Dv if st.have_plan else (
                None if self._tracker is None else self._tracker.warm_start(self.Dv))
        if H is None and st.H_pending:  # a re-condensed prediction (.prediction)
            H = self.Hs
        st.H_pending = False
        t0 = time.perf_counter()
        res = self.qp.solve(self.ws.gs, x0=x0, H=H, **rows)
        st.qp_seconds += time.perf_counter() - t0  # the step's backend time, for the timing breakdown
        st.last_qp = res
        st.n_qp += 1
        return res

    def _step_qp(self) -> StepQP:
        """The QP the Python step solved this step, as its recovery reads it (views of the step's arrays)."""
        return StepQP(self.Hs, self.ws.gs, self.rows.A, self.rows.l, self.rows.u, self.rows.row_scale,
                      self.rows.force_row_div)

    def _apply(self, t: float, res: QPResult | None, step: StepQP | None = None) -> None:
        """The plan from a QP result; else the all-soft QP of the same data (``step``: the QP a C kernel solved;
        None: the Python step's own); else the fallback."""
        st = self.state
        if res is not None and res.ok:
            np.multiply(self.Dv, res.x, out=self.ws.plan)
            st.have_plan = True
            st.last_status = StepStatus.OK
            st.fallback_run = 0
            return
        qp = step if step is not None else self._step_qp()
        why = self._why_no_qp() if res is None else (
            f"QP status {res.status.name} ({res.backend_status}, {res.iterations} iterations)"
            + self.rows.violated_rows(res, qp)
        )
        if res is not None and self._recover(t, why, qp):
            return
        self._fallback(t, why)

    def _why_no_qp(self) -> str:
        """The reason a step solved no QP (the fallback's event): for a nonlinear state map linearized along the
        plan, where the maps had no state (:func:`~.iterated.no_state_reason`), else non-finite data."""
        st = self.state
        if not self.linear and st.x_step is not None and st.dbar_step is not None:
            from flatmpc.controllers.mpc_df.iterated import no_state_reason

            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                why = no_state_reason(self, st.x_step, st.dbar_step)
            if why is not None:
                return why
        return "non-finite flat coordinates or QP data"

    def _recover(self, t: float, why: str, qp: StepQP) -> bool:
        """Re-solve this step's QP with every row soft (the exact penalty): the same plan where the hard
        problem is feasible, the least violation where it is not. True when it solved (an event names
        the rows it had to relax)."""
        st = self.state
        from flatmpc.controllers.mpc_df.recovery import recovery_solve

        res, relaxed = recovery_solve(self, qp)
        if res is None or not res.ok:
            return False
        np.multiply(self.Dv, res.x, out=self.ws.plan)
        st.have_plan = True
        st.sampled_plan = False
        st.last_status = StepStatus.INACCURATE
        st.n_recoveries += 1
        st.fallback_run = 0
        st.events.append(ControllerEvent(st.k, float(t), "soft_recovery",
                                           f"{why}; solved the QP with every row soft (exact penalty): "
                                           f"{relaxed or 'no row had to be relaxed'}."))
        return True

    def _fallback(self, t: float, why: str) -> None:
        """The shifted previous plan for a few steps; then (or without a plan) the flat chain's LQR law."""
        st = self.state
        lo, hi = np.tile(self.v_min, self.Np), np.tile(self.v_max, self.Np)
        st.fallback_run += 1
        st.sampled_plan = False
        nu = self.nu
        # the shifted plan for a few steps, but not outside the box the maps are verified on: mapped
        # through the input map there it asks for anything (full heating pulses while cooling, measured)
        x = st.x_step
        inside = x is None or not (np.any(x < self._x_lo) or np.any(x > self._x_hi))
        if st.have_plan and inside and st.fallback_run <= min(3, self.Np - 1):
            self.ws.plan[:] = np.clip(self._shifted_plan(), lo, hi)
            what = "applied the shifted previous plan"
        else:
            z_ref, v_ref = self._fallback_target(t)
            if self._laws.flat_v(self.ws.z, z_ref, v_ref, self.v_min, self.v_max, self.ws.plan[:nu]):
                self.ws.plan[nu:] = np.tile(self.ws.plan[:nu], self.Np - 1)
                what = "applied the flat chain's LQR law v = v_ref - K (z - z_ref), clipped to the v bounds"
            else:
                self.ws.plan[:] = np.clip(self._shifted_plan(), lo, hi)
                what = "applied the shifted previous plan (no flat LQR law at this point)"
        st.last_status = StepStatus.FALLBACK
        st.n_fallbacks += 1
        st.events.append(ControllerEvent(st.k, float(t), "fallback", f"{why}; {what}."))

    def _fallback_target(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(z_ref, v_ref) of the flat law at t: the reference's, else the operating point at rest."""
        ref = self.reference
        if ref is None:
            return self._z_eq, np.zeros(self.nu)
        z = np.asarray(ref.z(float(t)), dtype=float).reshape(-1)
        v = np.asarray(ref.v(float(t)), dtype=float).reshape(-1)
        if z.shape != self._z_eq.shape or not np.all(np.isfinite(z)):
            z = self._z_eq
        if v.shape != (self.nu,) or not np.all(np.isfinite(v)):
            v = np.zeros(self.nu)
        return z, v

    def _input_map(self, x: np.ndarray, dbar: np.ndarray) -> np.ndarray:
        """u = input_map(x, v(k), dbar) through its own FastFunction, into the u buffer."""
        a = self._alpha_u
        a.arg["x"][:] = x
        a.arg["v"][:] = self.ws.v
        a.arg["dbar"][:] = dbar[: self.n_dbar] if self._slice_dbar else dbar
        a()
        u = self.ws.u
        u[:] = a.res["u"]
        return u

    def _nonfinite_u(self, t: float, u: np.ndarray, x: np.ndarray | None = None,
                     dbar: np.ndarray | None = None) -> None:
        """A non-finite u. Inputs the plan's v asks beyond their limits (``InputGuard.reach``)
        take that limit; where the others are finite, that is all (:meth:`_at_limits`: a ``"clip"`` event, the
        step's status kept); else the others the plant's LQR law at x where there is one, else the last input
        (clipped later)."""
        st = self.state
        guard = self._guard
        reach = guard.reach
        n = 0 if reach is None or x is None or dbar is None else reach.beyond(x, self.ws.v, dbar, st.u_last)
        if n and self._at_limits(t, x, dbar, u, "the input map has no u for the plan's v", n):
            return
        st.last_status = StepStatus.FALLBACK
        if x is not None and dbar is not None and self._target_law(t, x, dbar, u) == "target":
            what = f"applied the plant's LQR law about the current target, u = {u.tolist()}"
            st.n_fallbacks += 1
        elif x is not None and self._laws.physical_u(x, u):
            what = f"applied the plant's LQR law at the operating point, u = {u.tolist()}"
            st.n_fallbacks += 1
        elif x is not None and dbar is not None and (i := self._guard.regular_side(x, self.ws.v, dbar, u)):
            what = self._off_singular(i, u)
        else:
            u[:] = self._guard.safe_input(st.u_last)
            what = f"applied the last input clipped to the limits, u = {u.tolist()}"
        why = "the inverse found no u for the plan's v, or the decoupling is singular here"
        if n:  # some inputs asked beyond their limits: those at the limit, the law for the rest
            reach.set_limits(u)  # type: ignore[union-attr]
            why = reach.text(self.ws.v)  # type: ignore[union-attr]
            what += f", then the inputs asked beyond their limits at those limits, u = {u.tolist()}"
        st.events.append(
            ControllerEvent(st.k, float(t), "nonfinite_u", f"input map returned a non-finite u ({why}); {what}.")
        )

    def _at_limits(self, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray, why: str, n: int) -> bool:
        """The inputs the plan's v asks beyond their limits at those limits in v's direction
        (``n`` of them, ``InputGuard.reach`` called just before), where that leaves every other
        input finite (the input map's own value, an input map solved channel by channel): a ``"clip"`` event
        naming why the input map's u was not used, the step's status kept, the u remembered. True when it acted."""
        st = self.state
        guard = self._guard
        if not n:
            return False
        text = guard.reach.put_on_limits(u, self.ws.v, why)  # type: ignore[union-attr]
        if text is None:  # an input not asked beyond its limits has no finite u either: the caller's law
            return False
        guard.n_clipped += 1
        st.events.append(ControllerEvent(st.k, float(t), "clip", text))
        self._remember_u(u)
        return True

    def _off_singular(self, i: int, u: np.ndarray) -> str:
        """The event text of :meth:`InputGuard.regular_side`'s input (state ``i - 1`` moved); counts a fallback."""
        self.state.n_fallbacks += 1
        return (f"applied the input map's request just off the singular set ({self.system.state_names[i - 1]} "
                f"moved by {NUDGE_REL:g} of its range), u = {u.tolist()} before the limits")

    def _target_law(self, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray) -> str:
        """The safe input toward the flat law's target at t into u (:meth:`InputGuard.target_law`)."""
        z_ref, v_ref = self._fallback_target(t)
        return self._guard.target_law(x, z_ref, v_ref, dbar, self._laws.K_x, u, self.state.u_last)

    def _finish_screened(self, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray, screen: float) -> None:
        """``_finish_u`` with the decoupling screen computed in the step's compiled call: a finite u
        at a point the screen proves regular is only clipped; anything else takes ``_finish_u``."""
        st = self.state
        s = sum(u.tolist())
        if s - s == 0.0 and self._guard.regular_above < screen < _INF:
            self._guard.clip(u, st.events, st.k, t)
            self._remember_u(u)
        else:
            self._finish_u(t, x, dbar, u)

    def _finish_u(self, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray) -> None:
        """Applied-input safety: non-finite or singular -> safe input; clip to the limits (logged)."""
        st = self.state
        guard = self._guard
        s = sum(u.tolist())  # a Python sum: ~0.3 us against ~2.8 us for np.isfinite(u.sum()) on a few entries
        if s - s != 0.0:  # nan or inf
            self._nonfinite_u(t, u, x, dbar)
        elif guard._check is not None and guard.singular(x, u, dbar) and not guard.vertical_tangent():
            # every input asked beyond its limits: those limits (no input of the map's is trusted here)
            n = 0 if guard.reach is None else guard.reach.beyond(x, self.ws.v, dbar, st.u_last)
            if n == u.size and self._at_limits(t, x, dbar, u, "the decoupling matrix is singular here", n):
                return
            guard.event_singular(st.events, st.k, t, x)
            safe = self._target_law(t, x, dbar, u)
            if safe == "last":
                pass  # the plan asks away from the target: its last input, clipped below
            elif safe:  # the plant's LQR moves a state the input map cannot
                st.events.append(ControllerEvent(st.k, float(t), "fallback",
                                                   "input map singular here; applied the plant's LQR law about "
                                                   f"the current target, u = u_ref - K (x - x_ref) = {u.tolist()}."))
                st.n_fallbacks += 1
            elif self._laws.physical_u(x, u):
                st.events.append(ControllerEvent(st.k, float(t), "fallback",
                                                   "input map singular here; applied the plant's LQR law at "
                                                   "the operating point, u = u_eq - K (x - x_eq)."))
                st.n_fallbacks += 1
            elif i := guard.regular_side(x, self.ws.v, dbar, u):
                st.events.append(ControllerEvent(st.k, float(t), "fallback",
                                                   f"input map singular here; {self._off_singular(i, u)}."))
            else:
                u[:] = guard.safe_input(st.u_last)
            st.last_status = StepStatus.FALLBACK
        guard.clip(u, st.events, st.k, t)  # the linearization's residual overshoot: an event, status kept
        self._remember_u(u)

    def _remember_u(self, u: np.ndarray) -> None:
        """Keep a copy of the applied u: the safe input of a later fallback."""
        st = self.state
        if st.u_last is None:
            st.u_last = u.copy()
        else:
            st.u_last[:] = u
