"""Planned motions through singular points of the maps: which NLP plans to trust, and the polynomial floor.

Call contract
-------------
::

    found = singular_violations(setup, sol)      # [] or the LimitViolations of sol's plan (dense check)
    note = singular_note(found)                  # one sentence: what the plan needs there
    sol = polynomial_solution(setup, T)          # Solution with .plan, or None
    extra = singular_binding(setup, found, T_from, T_to)   # BindingLimits (source "singular")

The planning NLP (:mod:`flatmpc.references.flatnlp`) holds the limits at its collocation points.
Where the decoupling matrix dv/du vanishes between two of them (a propeller reversing through
n = 0), the input map is 0/0 and the input can grow without bound there, both points within the
limits (:mod:`flatmpc.references.singular`). :func:`singular_violations` is empty for a plan
free of singular points (the collocation points bracket every one: narrowing from them costs a
few hundred map evaluations, no dense sampling), and for one that passes them is its dense
check: a plan leaving a limit there is no plan at that duration. :func:`polynomial_solution` is
the rest-to-rest polynomial of :func:`~flatmpc.references.plan_point_to_point` over T when its
dense check holds every limit: whatever the NLP finds, a plan of that shape exists, the floor of
the searches. :func:`singular_binding` names, for a minimum-time plan, the limit the shorter
duration's plan left at a singular point (what binds there, not seen at the collocation points).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from flatmpc.errors import FlatMPCError, reraise_interrupt
from flatmpc.references.singular import may_be_singular, singular_points
from flatmpc.references.trajectory import _plan

if TYPE_CHECKING:
    from flatmpc.references.flatnlp import Solution
    from flatmpc.references.optimal import BindingLimit, PlanSetup

__all__ = ["polynomial_solution", "singular_binding", "singular_note", "singular_violations"]


def singular_violations(setup: PlanSetup, sol: Solution) -> list[Any]:
    """The dense check's LimitViolations of ``sol``'s plan when it passes a singular point of the maps, else []."""
    if sol.plan is not None or not may_be_singular(setup.maps, sol.X, sol.U, setup.dbar, setup.p):
        return []  # checked densely when it was made; or no collocation point near a singular one
    traj = setup.trajectory(sol, "optimal")
    t = setup.t0 + setup.ensure_nlp().s * sol.T
    if singular_points(traj, t, sol.X, sol.U, setup.dbar, setup.p)[0].size == 0:
        return []
    return list(traj.check())


def singular_note(found: list[Any]) -> str:
    """One sentence: the plan passes a singular point, and the limits its input leaves (``found``)."""
    left = "; ".join(str(v) for v in found) or "no limit left"
    return ("its plan passes a singular point of the flatness maps (the decoupling dv/du vanishes there, so the input "
            "is unbounded unless the flat output's highest derivative vanishes with it), between collocation points "
            f"within the limits: {left}")


def polynomial_solution(setup: PlanSetup, T: float) -> Solution | None:
    """The rest-to-rest polynomial over T [s] as a solution (its ``plan``), None unless its dense check
    (singular points included) holds every limit and range.

    Its coefficients, X, U, cost and binding limits are those of its projection on the basis at
    the collocation points (the NLP's start point).
    """
    try:
        poly = _plan(setup.maps, setup.start, setup.end, T, setup.t0, setup.box_arg, setup.p, setup.dbar,
                     after=setup.after, limits=setup.named_limits)
        if poly.check():
            return None
    except FlatMPCError as exc:
        reraise_interrupt(exc)
        return None
    start = setup.solve(T, "feasibility", start_only=True)
    X, U = poly.state_input(setup.t0 + setup.ensure_nlp().s * T, setup.dbar, setup.p)
    return replace(start, ok=True, status="the rest-to-rest polynomial (no NLP plan verified within the limits)",
                   X=X, U=np.nan_to_num(U), slack=dict.fromkeys(start.slack, 0.0), plan=poly)


def singular_binding(setup: PlanSetup, found: list[Any], T_from: float, T_to: float) -> tuple[BindingLimit, ...]:
    """The limits ``found`` (a plan over ``T_from`` [s] left them at a singular point) as BindingLimits of the
    plan over ``T_to`` [s], their times scaled from one duration to the other."""
    from flatmpc.references.optimal import BindingLimit

    out = []
    for v in found:
        if not np.isfinite(v.value):
            continue
        side, bound = ("upper", v.hi) if v.value > v.hi else ("lower", v.lo)
        t = setup.t0 + (v.t_worst - setup.t0) * T_to / T_from
        out.append(BindingLimit(v.signal, v.kind, side, float(bound), float(t), "singular", v.unit))
    return tuple(out)
