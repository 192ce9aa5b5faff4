"""From the QP to the applied input of MPC-DF: solve, plan, fallback, input map, input guard.

Call contract
-------------
Functions of the controller (``ctrl`` first), bound as its methods by :class:`~.controller.MPCDFController`
under the same names with a leading underscore (``solve_qp`` as ``_solve_qp``; ``apply_result`` as
``_apply``); they read its owners and call their methods, and assign none of its attributes
(tests/test_mpc_df_structure.py). ``solve_qp(ctrl, rows)`` is one backend solve with the current gs,
warm-started as the options say; ``apply_result(ctrl, t, res)`` takes the plan from a solved result or
applies the fallback (the shifted previous plan clipped to the v bounds, an event, ``last_status =
FALLBACK``); ``input_map(ctrl, x, dbar)`` evaluates u for the plan's first move into the u buffer;
``finish_u(ctrl, t, x, dbar, u)`` makes the applied u safe in place: where the input map gives no u
(non-finite or singular) and the plan's v asks beyond every input's limits, those limits in v's
direction (``InputGuard.reach``, a ``"clip"`` event); else the plant's LQR law about the current target,
or the last input where the input map's request points away from it, else the law at the operating
point (inputs asked beyond their limits kept at those); clipped to the input limits, logged.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.input_guard import NUDGE_REL
from flatmpc.controllers.mpc_df.recovery import StepQP
from flatmpc.qp import QPResult

if TYPE_CHECKING:
    from flatmpc.controllers.mpc_df.controller import MPCDFController

_INF = float("inf")

__all__ = ["apply_result", "at_limits", "fallback", "fallback_target", "finish_screened", "finish_u", "input_map",
           "nonfinite_u", "off_singular", "recover", "remember_u", "shifted_plan", "solve_qp", "step_qp", "target_law",
           "why_no_qp"]


def shifted_plan(ctrl: MPCDFController) -> np.ndarray:
    """The previous plan shifted one step, its last move repeated [unit(v)]; zeros before any plan."""
    if not ctrl.state.have_plan:
        return np.zeros(ctrl.NU)
    nu = ctrl.nu
    return np.concatenate([ctrl.ws.plan[nu:], ctrl.ws.plan[-nu:]])


def solve_qp(ctrl: MPCDFController, rows: dict[str, np.ndarray], H: np.ndarray | None = None) -> QPResult:
    """One backend solve with the current gs (and rows, and a new scaled H), warm-started as the
    options say: backends that take a primal guess get the shifted previous plan (scaled), or
    v_ref before the first plan."""
    st = ctrl.state
    x0 = None
    if ctrl.qp.accepts_x0 and ctrl.options.warm_start:
        x0 = ctrl._shifted_plan() / ctrl.Dv if st.have_plan else (
            None if ctrl._tracker is None else ctrl._tracker.warm_start(ctrl.Dv))
    if H is None and st.H_pending:  # a re-condensed prediction (.prediction)
        H = ctrl.Hs
    st.H_pending = False
    t0 = time.perf_counter()
    res = ctrl.qp.solve(ctrl.ws.gs, x0=x0, H=H, **rows)
    st.qp_seconds += time.perf_counter() - t0  # the step's backend time, for the timing breakdown
    st.last_qp = res
    st.n_qp += 1
    return res


def step_qp(ctrl: MPCDFController) -> StepQP:
    """The QP the Python step solved this step, as its recovery reads it (views of the step's arrays)."""
    return StepQP(ctrl.Hs, ctrl.ws.gs, ctrl.rows.A, ctrl.rows.l, ctrl.rows.u, ctrl.rows.row_scale,
                  ctrl.rows.force_row_div)


def apply_result(ctrl: MPCDFController, t: float, res: QPResult | None, step: StepQP | None = None) -> None:
    """The plan from a QP result; else the all-soft QP of the same data (``step``: the QP a C kernel solved;
    None: the Python step's own); else the fallback."""
    st = ctrl.state
    if res is not None and res.ok:
        np.multiply(ctrl.Dv, res.x, out=ctrl.ws.plan)
        st.have_plan = True
        st.last_status = StepStatus.OK
        st.fallback_run = 0
        return
    qp = step if step is not None else ctrl._step_qp()
    why = ctrl._why_no_qp() if res is None else (
        f"QP status {res.status.name} ({res.backend_status}, {res.iterations} iterations)"
        + ctrl.rows.violated_rows(res, qp)
    )
    if res is not None and ctrl._recover(t, why, qp):
        return
    ctrl._fallback(t, why)


def why_no_qp(ctrl: MPCDFController) -> str:
    """The reason a step solved no QP (the fallback's event): for a nonlinear state map linearized along the
    plan, where the maps had no state (:func:`~.iterated.no_state_reason`), else non-finite data."""
    st = ctrl.state
    if not ctrl.linear and st.x_step is not None and st.dbar_step is not None:
        from flatmpc.controllers.mpc_df.iterated import no_state_reason

        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            why = no_state_reason(ctrl, st.x_step, st.dbar_step)
        if why is not None:
            return why
    return "non-finite flat coordinates or QP data"


def recover(ctrl: MPCDFController, t: float, why: str, qp: StepQP) -> bool:
    """Re-solve this step's QP with every row soft (the exact penalty): the same plan where the hard
    problem is feasible, the least violation where it is not. True when it solved (an event names
    the rows it had to relax)."""
    st = ctrl.state
    from flatmpc.controllers.mpc_df.recovery import recovery_solve

    res, relaxed = recovery_solve(ctrl, qp)
    if res is None or not res.ok:
        return False
    np.multiply(ctrl.Dv, res.x, out=ctrl.ws.plan)
    st.have_plan = True
    st.sampled_plan = False
    st.last_status = StepStatus.INACCURATE
    st.n_recoveries += 1
    st.fallback_run = 0
    st.events.append(ControllerEvent(st.k, float(t), "soft_recovery",
                                       f"{why}; solved the QP with every row soft (exact penalty): "
                                       f"{relaxed or 'no row had to be relaxed'}."))
    return True


def fallback(ctrl: MPCDFController, t: float, why: str) -> None:
    """The shifted previous plan for a few steps; then (or without a plan) the flat chain's LQR law."""
    st = ctrl.state
    lo, hi = np.tile(ctrl.v_min, ctrl.Np), np.tile(ctrl.v_max, ctrl.Np)
    st.fallback_run += 1
    st.sampled_plan = False
    nu = ctrl.nu
    # the shifted plan for a few steps, but not outside the box the maps are verified on: mapped
    # through the input map there it asks for anything (full heating pulses while cooling, measured)
    x = st.x_step
    inside = x is None or not (np.any(x < ctrl._x_lo) or np.any(x > ctrl._x_hi))
    if st.have_plan and inside and st.fallback_run <= min(3, ctrl.Np - 1):
        ctrl.ws.plan[:] = np.clip(ctrl._shifted_plan(), lo, hi)
        what = "applied the shifted previous plan"
    else:
        z_ref, v_ref = ctrl._fallback_target(t)
        if ctrl._laws.flat_v(ctrl.ws.z, z_ref, v_ref, ctrl.v_min, ctrl.v_max, ctrl.ws.plan[:nu]):
            ctrl.ws.plan[nu:] = np.tile(ctrl.ws.plan[:nu], ctrl.Np - 1)
            what = "applied the flat chain's LQR law v = v_ref - K (z - z_ref), clipped to the v bounds"
        else:
            ctrl.ws.plan[:] = np.clip(ctrl._shifted_plan(), lo, hi)
            what = "applied the shifted previous plan (no flat LQR law at this point)"
    st.last_status = StepStatus.FALLBACK
    st.n_fallbacks += 1
    st.events.append(ControllerEvent(st.k, float(t), "fallback", f"{why}; {what}."))


def fallback_target(ctrl: MPCDFController, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(z_ref, v_ref) of the flat law at t: the reference's, else the operating point at rest."""
    ref = ctrl.reference
    if ref is None:
        return ctrl._z_eq, np.zeros(ctrl.nu)
    z = np.asarray(ref.z(float(t)), dtype=float).reshape(-1)
    v = np.asarray(ref.v(float(t)), dtype=float).reshape(-1)
    if z.shape != ctrl._z_eq.shape or not np.all(np.isfinite(z)):
        z = ctrl._z_eq
    if v.shape != (ctrl.nu,) or not np.all(np.isfinite(v)):
        v = np.zeros(ctrl.nu)
    return z, v


def input_map(ctrl: MPCDFController, x: np.ndarray, dbar: np.ndarray) -> np.ndarray:
    """u = input_map(x, v(k), dbar) through its own FastFunction, into the u buffer."""
    a = ctrl._alpha_u
    a.arg["x"][:] = x
    a.arg["v"][:] = ctrl.ws.v
    a.arg["dbar"][:] = dbar[: ctrl.n_dbar] if ctrl._slice_dbar else dbar
    a()
    u = ctrl.ws.u
    u[:] = a.res["u"]
    return u


def nonfinite_u(ctrl: MPCDFController, t: float, u: np.ndarray, x: np.ndarray | None = None,
                 dbar: np.ndarray | None = None) -> None:
    """A non-finite u. Inputs the plan's v asks beyond their limits (``InputGuard.reach``)
    take that limit; where the others are finite, that is all (:meth:`_at_limits`: a ``"clip"`` event, the
    step's status kept); else the others the plant's LQR law at x where there is one, else the last input
    (clipped later)."""
    st = ctrl.state
    guard = ctrl._guard
    reach = guard.reach
    n = 0 if reach is None or x is None or dbar is None else reach.beyond(x, ctrl.ws.v, dbar, st.u_last)
    if n and ctrl._at_limits(t, x, dbar, u, "the input map has no u for the plan's v", n):
        return
    st.last_status = StepStatus.FALLBACK
    if x is not None and dbar is not None and ctrl._target_law(t, x, dbar, u) == "target":
        what = f"applied the plant's LQR law about the current target, u = {u.tolist()}"
        st.n_fallbacks += 1
    elif x is not None and ctrl._laws.physical_u(x, u):
        what = f"applied the plant's LQR law at the operating point, u = {u.tolist()}"
        st.n_fallbacks += 1
    elif x is not None and dbar is not None and (i := ctrl._guard.regular_side(x, ctrl.ws.v, dbar, u)):
        what = ctrl._off_singular(i, u)
    else:
        u[:] = ctrl._guard.safe_input(st.u_last)
        what = f"applied the last input clipped to the limits, u = {u.tolist()}"
    why = "the inverse found no u for the plan's v, or the decoupling is singular here"
    if n:  # some inputs asked beyond their limits: those at the limit, the law for the rest
        reach.set_limits(u)  # type: ignore[union-attr]
        why = reach.text(ctrl.ws.v)  # type: ignore[union-attr]
        what += f", then the inputs asked beyond their limits at those limits, u = {u.tolist()}"
    st.events.append(
        ControllerEvent(st.k, float(t), "nonfinite_u", f"input map returned a non-finite u ({why}); {what}.")
    )


def at_limits(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray, why: str,
              n: int) -> bool:
    """The inputs the plan's v asks beyond their limits at those limits in v's direction
    (``n`` of them, ``InputGuard.reach`` called just before), where that leaves every other
    input finite (the input map's own value, an input map solved channel by channel): a ``"clip"`` event
    naming why the input map's u was not used, the step's status kept, the u remembered. True when it acted."""
    st = ctrl.state
    guard = ctrl._guard
    if not n:
        return False
    text = guard.reach.put_on_limits(u, ctrl.ws.v, why)  # type: ignore[union-attr]
    if text is None:  # an input not asked beyond its limits has no finite u either: the caller's law
        return False
    guard.n_clipped += 1
    st.events.append(ControllerEvent(st.k, float(t), "clip", text))
    ctrl._remember_u(u)
    return True


def off_singular(ctrl: MPCDFController, i: int, u: np.ndarray) -> str:
    """The event text of :meth:`InputGuard.regular_side`'s input (state ``i - 1`` moved); counts a fallback."""
    ctrl.state.n_fallbacks += 1
    return (f"applied the input map's request just off the singular set ({ctrl.system.state_names[i - 1]} "
            f"moved by {NUDGE_REL:g} of its range), u = {u.tolist()} before the limits")


def target_law(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray) -> str:
    """The safe input toward the flat law's target at t into u (:meth:`InputGuard.target_law`)."""
    z_ref, v_ref = ctrl._fallback_target(t)
    return ctrl._guard.target_law(x, z_ref, v_ref, dbar, ctrl._laws.K_x, u, ctrl.state.u_last)


def finish_screened(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray,
                    screen: float) -> None:
    """``_finish_u`` with the decoupling screen computed in the step's compiled call: a finite u
    at a point the screen proves regular is only clipped; anything else takes ``_finish_u``."""
    st = ctrl.state
    s = sum(u.tolist())
    if s - s == 0.0 and ctrl._guard.regular_above < screen < _INF:
        ctrl._guard.clip(u, st.events, st.k, t)
        ctrl._remember_u(u)
    else:
        ctrl._finish_u(t, x, dbar, u)


def finish_u(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray) -> None:
    """Applied-input safety: non-finite or singular -> safe input; clip to the limits (logged)."""
    st = ctrl.state
    guard = ctrl._guard
    s = sum(u.tolist())  # a Python sum: ~0.3 us against ~2.8 us for np.isfinite(u.sum()) on a few entries
    if s - s != 0.0:  # nan or inf
        ctrl._nonfinite_u(t, u, x, dbar)
    elif guard._check is not None and guard.singular(x, u, dbar) and not guard.vertical_tangent():
        # every input asked beyond its limits: those limits (no input of the map's is trusted here)
        n = 0 if guard.reach is None else guard.reach.beyond(x, ctrl.ws.v, dbar, st.u_last)
        if n == u.size and ctrl._at_limits(t, x, dbar, u, "the decoupling matrix is singular here", n):
            return
        guard.event_singular(st.events, st.k, t, x)
        safe = ctrl._target_law(t, x, dbar, u)
        if safe == "last":
            pass  # the plan asks away from the target: its last input, clipped below
        elif safe:  # the plant's LQR moves a state the input map cannot
            st.events.append(ControllerEvent(st.k, float(t), "fallback",
                                               "input map singular here; applied the plant's LQR law about "
                                               f"the current target, u = u_ref - K (x - x_ref) = {u.tolist()}."))
            st.n_fallbacks += 1
        elif ctrl._laws.physical_u(x, u):
            st.events.append(ControllerEvent(st.k, float(t), "fallback",
                                               "input map singular here; applied the plant's LQR law at "
                                               "the operating point, u = u_eq - K (x - x_eq)."))
            st.n_fallbacks += 1
        elif i := guard.regular_side(x, ctrl.ws.v, dbar, u):
            st.events.append(ControllerEvent(st.k, float(t), "fallback",
                                               f"input map singular here; {ctrl._off_singular(i, u)}."))
        else:
            u[:] = guard.safe_input(st.u_last)
        st.last_status = StepStatus.FALLBACK
    guard.clip(u, st.events, st.k, t)  # the linearization's residual overshoot: an event, status kept
    ctrl._remember_u(u)


def remember_u(ctrl: MPCDFController, u: np.ndarray) -> None:
    """Keep a copy of the applied u: the safe input of a later fallback."""
    st = ctrl.state
    if st.u_last is None:
        st.u_last = u.copy()
    else:
        st.u_last[:] = u
