"""What one solve of the planning NLP found, in words: a plan within the limits, the limit its closest plan leaves
and by how much, or why the solver stopped (no raw solver status).

Call contract
-------------
::

    line = solve_outcome(setup, sol, singular=())   # "a plan within every limit", "no plan within the limits: ..."
    text = solver_words(sol.status)                   # why IPOPT stopped, in words ("" when it converged)

``setup`` is the :class:`~flatmpc.references.optimal.PlanSetup` the solution ``sol``
(:class:`~flatmpc.references.flatnlp.Solution`) was solved on; ``singular`` the
:class:`~flatmpc.references.plan_limits.LimitViolation` s a feasible plan's dense check found where it
passes a singular point of the maps (:meth:`PlanSetup.verified`), which make it no plan. A slack is
relative to the limit's width; the line gives the excess in the signal's unit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from flatmpc.references.plan_limits import with_unit

__all__ = ["solve_outcome", "solver_words"]

_STOPPED = {
    "Infeasible_Problem_Detected": "the solver found no motion over this duration that meets the end conditions "
                                   "within the verification ranges",
    "Maximum_Iterations_Exceeded": "the solver did not converge within its iteration limit",
    "Maximum_CpuTime_Exceeded": "the solver did not converge within its time limit",
    "Maximum_WallTime_Exceeded": "the solver did not converge within its time limit",
    "Restoration_Failed": "the solver did not converge (it could not restore feasibility from where it was)",
    "Search_Direction_Becomes_Too_Small": "the solver did not converge (its steps became too small)",
    "Diverging_Iterates": "the solver diverged",
    "Error_In_Step_Computation": "the solver did not converge (its step computation failed)",
    "Invalid_Number_Detected": "the maps are not finite along the way (a singular point of the maps, or a state "
                               "outside their domain)",
    "Not_Enough_Degrees_Of_Freedom": "the end conditions fix every coefficient of the basis (give more coefficients)",
}


def solver_words(status: str) -> str:
    """Why the solver stopped without a solution, in words; "" for a converged solve (IPOPT's own status names
    never appear)."""
    if status in ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Feasible_Point_Found", ""):
        return ""
    if status.startswith("evaluation failed"):
        return _STOPPED["Invalid_Number_Detected"]
    if status in _STOPPED:
        return _STOPPED[status]
    if status[:1].isupper() and "_" in status:  # another solver status name
        return "the solver stopped without converging"
    return status  # already a sentence (the start point, the rest-to-rest polynomial, a singular point)


def _units(system: Any) -> dict[str, str]:
    return {**{s.name: s.unit for s in (*system.states, *system.inputs)}, **{q.name: q.unit for q in system.quantities}}


def solve_outcome(setup: Any, sol: Any, singular: Sequence[Any] = ()) -> str:
    """One clause: what the solve ``sol`` on ``setup`` found (module docstring)."""
    if sol.feasible and not singular:
        if sol.plan is not None:
            return "a plan within every limit (the rest-to-rest polynomial: no NLP plan held the limits densely)"
        if sol.status.startswith("the start point"):
            return "a plan within every limit (the solver's start point: the solver did not improve on it)"
        return "a plan within every limit"
    if singular:
        return ("no plan within the limits: the solve converged to a plan within them at the collocation points, "
                "but where it passes a singular point of the maps it leaves " + "; ".join(str(v) for v in singular))
    worst = sol.worst()
    if worst is not None:
        name, slack = worst
        lo, hi = setup.limits.get(name, (float("nan"), float("nan")))
        unit = _units(setup.maps.system).get(name, "")
        widths = setup.nlp.widths if setup.nlp is not None else {}
        width = widths.get(name, (lo, hi, 1.0))[2]
        excess = with_unit(f"{slack * width:.3g}", unit)
        by = f"by {excess} ({slack:.3g} of its width)"
        bound = with_unit(f"[{lo:g}, {hi:g}]", unit)
        if sol.ok:
            return f"no plan within the limits: the solve converged, and its closest plan leaves {name} {bound} {by}"
        why = solver_words(sol.status) or "the solver stopped"
        return f"no plan found: {why} (where it stopped, the plan leaves {name} {bound} {by})"
    if sol.ok:  # converged within the limits but refused (a start point that leaves one)
        return "no plan within the limits: " + (solver_words(sol.status) or "the plan was refused")
    return "no plan found: " + (solver_words(sol.status) or "the solver stopped without converging")
