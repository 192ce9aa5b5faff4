"""Why no plan over T: the limit that cannot be met and the shortest duration that plans, verified.

Call contract
-------------
::

    T_min, binding = shortest_planning_duration(setup, T, where)   # T_min > T [s], plans from scratch
    exc = infeasible_error(setup, T, solution, where)              # PlanInfeasibleError, T_min set

:func:`shortest_planning_duration` brackets the shortest T on the feasibility NLP
(:func:`flatmpc.references.min_time.search_minimum_time` on :meth:`PlanSetup.fresh`: the grid
and limits :func:`~flatmpc.references.plan_optimal` starts from), rounds the bracket's feasible
end up to the four significant digits a message prints, and plans there again from scratch
(:func:`~flatmpc.references.optimal.solve_optimal` with the dense check), lengthening it by
``2 rtol`` until it plans. The duration a message names therefore plans when given back to
:func:`~flatmpc.references.plan_optimal` with the same arguments. The durations hold for the end
conditions asked: with the inputs continuous at rest ends (``free_end_inputs=False``) they are
longer than :func:`~flatmpc.references.plan_minimum_time`'s, whose inputs step at the ends by
default; the message says so.
"""

from __future__ import annotations

import math

from flatmpc.references.flatnlp import Solution
from flatmpc.references.optimal import BindingLimit, PlanInfeasibleError, PlanSetup, solve_optimal
from flatmpc.references.outcome import solver_words

__all__ = ["VERIFY_STEPS", "infeasible_error", "shortest_planning_duration"]

VERIFY_STEPS = 6
"""Durations tried above the search's shortest T before the error names no verified one."""


def _round_up(T: float, digits: int = 4) -> float:
    """T [s] rounded up to ``digits`` significant digits (the value a message prints)."""
    scale = 10.0 ** (digits - 1 - math.floor(math.log10(T)))
    return math.ceil(T * scale * (1.0 - 1e-12)) / scale


def shortest_planning_duration(setup: PlanSetup, T: float, where: str, rtol: float = 1e-3
                               ) -> tuple[float, tuple[BindingLimit, ...]]:
    """(the shortest duration above T [s] at which :func:`solve_optimal` plans within every limit, what binds there).

    The minimum-time search (on :meth:`PlanSetup.fresh`) brackets it on the feasibility NLP; the
    duration named is its end rounded up to four significant digits, planned again from scratch
    with the dense check, and lengthened by ``2 rtol`` until it plans.

    Raises
    ------
    PlanInfeasibleError
        No duration plans (the search found none, or none of the lengthened ones planned).
    """
    from flatmpc.references.min_time import search_minimum_time

    best, _ = search_minimum_time(setup.fresh(), T_lo=T, rtol=rtol)
    T_try = _round_up(best.T)
    for _ in range(VERIFY_STEPS):
        trial = setup.fresh()
        try:
            traj = solve_optimal(trial, T_try, where, explain=False)
        except PlanInfeasibleError:
            traj = None
        if traj is not None and not traj.check():
            return T_try, traj.report.binding if traj.report is not None else ()
        T_try = _round_up(T_try * (1.0 + 2.0 * rtol) + 1e-12 * T_try)
    raise PlanInfeasibleError(
        f"the feasibility search finds plans within every limit at the collocation points from T = {best.T:.4g} s, "
        f"but none up to T = {T_try:.4g} s stays within them between the points; give a longer T, more "
        "--coefficients (n_coefficients) or widen the limit.", limit="")


def infeasible_error(setup: PlanSetup, T: float, sol: Solution, where: str) -> PlanInfeasibleError:
    """The error for no plan over T: the limit, the shortest T that plans (verified) and what binds there."""
    worst = sol.worst()
    limit = worst[0] if worst else ""
    converged = sol.ok or sol.status.startswith("Infeasible")
    if worst:
        what = (f"{limit} cannot stay within [{setup.limits[limit][0]:g}, {setup.limits[limit][1]:g}] (it needs "
                f"{worst[1]:.3g} of the limit's width beyond it")
        what += ")" if converged else f" where the solver stopped: {solver_words(sol.status) or 'not converged'})"
    elif sol.status.startswith("its plan passes a singular point"):
        what = "the NLP finds no plan within every limit: " + sol.status
    elif sol.status.startswith("evaluation failed"):
        what = (f"the NLP's maps are not finite on the way ({sol.status}): a singular point of the flatness maps "
                "(print(maps) names the singular set) or a state outside their domain; a longer T or other end "
                "points may avoid it")
    else:
        what = ("no plan inside the verification box exists ("
                + (solver_words(sol.status) or "the solver found none") + ")")
    steps = ""
    if not setup.free_v and any(c.given in ("setpoint", "state") for c in (setup.start, setup.end)):
        steps = (" These durations keep the inputs continuous at the ends; letting them step there "
                 "(free_end_inputs=True, flatmpc plan --free-end-inputs, as plan_minimum_time does by default) "
                 "allows shorter plans.")
    try:
        T_min, bind = shortest_planning_duration(setup, T, where)
    except PlanInfeasibleError as exc:
        return PlanInfeasibleError(f"{where}: no plan over T = {T:g} s stays within every limit: {what}; {exc}",
                                   T=T, limit=limit)
    binding = list(dict.fromkeys(b.signal for b in bind))
    if worst and binding and limit not in binding:
        # the least-violation plan spreads its excess over the limits: name what binds where a plan exists
        what = (f"{', '.join(binding)} cannot stay within {'its limit' if len(binding) == 1 else 'their limits'} "
                f"(the least-violation plan over T spreads its excess; it leaves {limit} by {worst[1]:.3g} of its "
                "width)")
        limit = binding[0]
    limit = limit or (bind[0].signal if bind else "")
    at = f", where {'; '.join(str(b) for b in bind)} binds" if bind else ""
    return PlanInfeasibleError(
        f"{where}: no plan over T = {T:g} s stays within every limit: {what}. The shortest feasible duration is "
        f"T = {T_min:.4g} s{at}. Give T >= {T_min:.4g} s, or widen the limit.{steps}",
        T=T, limit=limit, T_min=T_min, binding=bind)
