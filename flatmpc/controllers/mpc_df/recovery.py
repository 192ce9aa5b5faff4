"""The all-soft re-solve of an MPC-DF step whose QP failed (infeasible rows, a backend error).

Call contract
-------------
``recovery_solve(ctrl, qp) -> (QPResult | None, relaxed)`` re-solves the step's QP (``qp``, a
:class:`StepQP`: the scaled Hessian, linear term and rows the step solved, from the Python step's
own arrays or a C kernel's; ``ctrl``'s v box) with **every** row soft: one slack per row
with the exact penalty ``l1 e + l2 e^2`` of ``options.soft_penalty``, e the row's excess in units
of its limit's width (the input limits' for actuator rows, the constraint's for state rows), as
the soft state rows already have (:class:`~flatmpc.controllers.limits_support.SoftRowsQP`).
With l1 above the rows' multipliers this is the hard QP's solution wherever the hard QP is
feasible, and the least-violation plan where its rows contradict each other (a linearization
that asks the impossible); the v box stays hard and is never empty. ``relaxed`` names the rows
whose slack is positive (at most eight, then a count), "" when none was needed. When even that
QP fails (the later actuator rows are linearized along a plan the prediction no longer supports,
their bounds at 1e8 widths and more), it is solved once more with the measured stage's actuator
rows only, which are exact in v_0 for a control-affine input map.

The softened backend (:data:`RECOVERY_SOLVER`) is built on the first failure of a controller and kept in
its :class:`RecoveryQP` (``ctrl._qp_recovery``): a failure-free run never pays for it. Returns (None, "") when the step
has no rows (nothing to relax) or the QP data are not finite.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from flatmpc.controllers.limits_support import SoftRowsQP
from flatmpc.errors import FlatMPCError
from flatmpc.qp import QPProblem, QPResult

__all__ = ["RECOVERY_ITER_FACTOR", "RECOVERY_SOLVER", "RecoveryQP", "StepQP", "recovery_solve"]


class RecoveryQP:
    """The all-soft backend of a controller's recovery, built on the first step that needs it (module docstring)."""

    def __init__(self) -> None:
        self.qp: SoftRowsQP | None = None

    def get(self, make: Any) -> SoftRowsQP:
        """The backend, made by ``make()`` on the first call (FlatMPCError from ``make`` propagates)."""
        if self.qp is None:
            self.qp = make()
        return self.qp


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class StepQP:
    """The QP a step solved, handed to its recovery and to the fallback's event (module docstring).

    Attributes
    ----------
    Hs : numpy.ndarray, shape (NU, NU)
        The scaled Hessian.
    gs : numpy.ndarray, shape (NU,)
        The scaled linear term.
    A : numpy.ndarray, shape (m, NU)
        The rows (state rows first, then the actuator rows), scaled.
    l, u : numpy.ndarray, shape (m,)
        Their bounds.
    row_scale : numpy.ndarray, shape (m,)
        Scaled row units per physical unit (the state rows' entries are read).
    force_div : numpy.ndarray or None, shape (m - n_state_rows,)
        The actuator rows' divisors (their u-unit row / divisor is the QP's row); None: row_scale's.
    """

    Hs: np.ndarray
    gs: np.ndarray
    A: np.ndarray
    l: np.ndarray
    u: np.ndarray
    row_scale: np.ndarray
    force_div: np.ndarray | None

RECOVERY_ITER_FACTOR = 10
"""The all-soft QP's iteration cap, in multiples of the step's QP cap: the last resort before the fallback,
where every row can enter the working set at its limit and at its penalty's kink. Measured on
highway_bump with the travel limit as a hard +-3 mm row (infeasible on most steps of the bump): at the
step's cap (120) the recovery stopped at the cap on 7 steps and 8 steps fell back; at 5x and more, none."""

RECOVERY_SOLVER = "daqp"
"""The backend of the softened QP, whatever the controller's: a dual active set solves these small dense
QPs in a few iterations and proves nothing infeasible (measured on an own pendulum whose v bounds
contradict its input limits: DAQP recovered every step in about the feasible step's time, ProxSuite
ran into its iteration cap, 38x the feasible step's time)."""


def recovery_solve(ctrl: Any, step: StepQP) -> tuple[QPResult | None, str]:
    """The step's QP ``step`` with every row soft (module docstring)."""
    A, lo, hi = step.A, step.l, step.u
    m = A.shape[0]
    if m == 0 or not (np.all(np.isfinite(step.gs)) and np.all(np.isfinite(A)) and np.all(np.isfinite(step.Hs))):
        return None, ""
    nr = ctrl.n_state_rows
    rs = np.array(step.row_scale, dtype=float, copy=True)  # scaled row units per physical unit
    div = step.force_div
    if div is not None and m > nr:
        rs[nr:] = 1.0 / div
    per_width = rs * ctrl.rows.layout.row_width
    per_width[~(per_width > 0)] = 1.0
    l1, l2 = ctrl.options.soft_penalty
    c = ctrl.cost_scale
    # rows in units of their limit's width: one unit of slack is one width, the same penalty on every row
    A = A / per_width[:, None]
    lo, hi = lo / per_width, hi / per_width
    ones = np.ones(m)
    lin, quad = ones * (l1 / (2.0 * c)), ones * (l2 / c)
    holder = ctrl._qp_recovery
    fresh = holder.qp is None

    def make() -> SoftRowsQP:
        problem = QPProblem(np.array(step.Hs, copy=True), np.array(step.gs, copy=True), ctrl._lbs, ctrl._ubs,
                            A, lo, hi)
        settings = ctrl.options.qp_settings()
        settings = dataclasses.replace(settings, max_iter=settings.max_iter * RECOVERY_ITER_FACTOR)
        return SoftRowsQP(RECOVERY_SOLVER, problem, settings, np.ones(m, dtype=bool), lin, quad)

    try:
        qp = holder.get(make)
    except FlatMPCError:  # e.g. a Hessian the backend rejects at a singular point: no recovery here
        return None, ""
    if not fresh:
        qp.set_penalty(lin, quad)
    res = _solve(qp, step, A, lo, hi)
    stage0 = ""
    if (res is None or not res.ok) and m - nr > ctrl.nu:
        # the later actuator rows are linearized along a plan the prediction no longer supports (their bounds
        # then reach 1e8 widths and more): keep the measured stage's rows, exact in v_0, and drop the others
        lo[nr + ctrl.nu:], hi[nr + ctrl.nu:] = -np.inf, np.inf
        res = _solve(qp, step, A, lo, hi)
        stage0 = "; the actuator rows after stage 0 dropped (linearized along an unusable plan)"
    if res is None or not res.ok:
        return res, ""
    slack = qp.last_slack
    bad = np.flatnonzero(slack > 1e-9 * (1.0 + np.abs(slack).max()))
    if not bad.size:
        return res, stage0.lstrip("; ")
    names = [ctrl.rows.layout.names[i] for i in bad[:8]]
    worst = int(bad[np.argmax(slack[bad])])
    more = f" and {bad.size - 8} more" if bad.size > 8 else ""
    return res, (f"relaxed {', '.join(names)}{more} (largest excess {slack[worst]:.3g} limit widths, row "
                 f"{ctrl.rows.layout.names[worst]}){stage0}")


def _solve(qp: SoftRowsQP, step: StepQP, A: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> QPResult | None:
    try:
        return qp.solve(step.gs, A=A, l=lo, u=hi, H=step.Hs)
    except FlatMPCError:  # a backend error on these data: no recovery at this step
        return None
