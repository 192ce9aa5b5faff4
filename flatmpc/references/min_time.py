"""Minimum time: the shortest T for which a plan within every limit exists, and the limit that binds.

Call contract
-------------
::

    plan = plan_minimum_time(maps, start, end, t0=0.0, *, limits=None, scenario=None,
                             basis="bspline", n_coefficients=20, rtol=1e-3)
    plan.report.T, plan.report.binding            # the shortest T [s] (T_min) and what binds there
    plan.report.T_infeasible                      # the longest T found infeasible [s] (the bracket's low end)
    T = point_to_point_minimum_duration(maps, start, end, limits=...)   # the fixed polynomial's

:func:`plan_minimum_time` bisects T on the feasibility NLP of :mod:`flatmpc.references.flatnlp`
(a plan within every limit exists iff its slacks vanish), from a bracket [T_lo, T_hi] found by
halving and doubling, until ``(T_hi - T_lo) <= rtol T_hi``; the plan returned is the optimal one
(the cost as in :func:`~flatmpc.references.optimal.plan_optimal`) at T_hi, checked densely (the
grid refined where it leaves a limit between collocation points, and the search repeated). A
duration counts as feasible only with a plan that holds the limits also where it passes a singular
point of the maps (:mod:`flatmpc.references.singular_plans`), or with the rest-to-rest polynomial
when IPOPT does not converge there; the limit a shorter plan left at such a point is reported as
binding (``source == "singular"``). ``progress`` hears one line per duration tried, in words
(:func:`~flatmpc.references.outcome.solve_outcome`: a plan within every limit, the limit the closest
plan leaves and by how much, or why the solver stopped), and one line when the dense check sends the
search again (the limit the plan left between collocation points): the lines after it are on the
finer grid, the one the verdict (``report.T`` and ``report.T_infeasible``) comes from.
The bang-bang optimum is approached as the basis grows (a double integrator with |u| <= 1 from
rest to rest over D: 2 sqrt(D), within 0.1 % with 20 B-spline coefficients and the inputs free to step at the ends).

:func:`point_to_point_minimum_duration` bisects the duration of the rest-to-rest polynomial of
:func:`~flatmpc.references.plan_point_to_point` on its dense limit check (no NLP): the shortest T
of that fixed shape within every limit and range.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from flatmpc.errors import reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.endpoints import Point
from flatmpc.references.flatnlp import Solution
from flatmpc.references.optimal import MAX_REFINE, PlanInfeasibleError, PlanSetup
from flatmpc.references.outcome import solve_outcome
from flatmpc.references.trajectory import After, FlatTrajectory, check_duration, plan_point_to_point

__all__ = ["plan_minimum_time", "point_to_point_minimum_duration", "search_minimum_time"]

T_GROW = 1e6
"""Largest factor the search grows T by before it gives up."""


def search_minimum_time(setup: PlanSetup, *, T_lo: float | None = None, T_hi: float | None = None,
                        rtol: float = 1e-3, progress: Callable[[str], None] | None = None
                        ) -> tuple[Solution, float | None]:
    """(the feasible solution at the shortest T found, the longest T found infeasible or None).

    A duration is feasible when the feasibility NLP's plan is within every limit at the collocation
    points and, where it passes a singular point of the maps, densely (:meth:`PlanSetup.verified`;
    else the start point, the rest-to-rest polynomial in the basis, when that is). ``progress``
    receives one line per duration tried, saying what the solve found in words.

    Raises
    ------
    PlanInfeasibleError
        No feasible T up to ``T_GROW`` times the first guess.
    """
    feasible: dict[float, Solution] = {}

    def ok(T: float) -> bool:
        sol = setup.solve(T, "feasibility", warm=feasible[min(feasible)] if feasible else None)
        good = sol.feasible and setup.verified(sol)
        if not good and feasible:  # a warm start far away may fail: retry cold
            sol = setup.solve(T, "feasibility")
            good = sol.feasible and setup.verified(sol)
        singular: list[Any] = []
        if sol.feasible and not good:  # the input unbounded at a singular point: the start point
            singular = list(setup.singular_failures.get(T, ()))
            start = setup.solve(T, "feasibility", start_only=True)
            if start.feasible and setup.verified(start):
                sol, singular = start, []
            else:
                sol = replace(sol, ok=False)
        if not sol.ok:  # IPOPT did not converge, or its plan is unbounded at a singular point: the polynomial may hold
            poly = setup.polynomial(T)
            if poly is not None:
                sol, singular = poly, []
        if sol.feasible:
            feasible[T] = sol
        if progress is not None:
            progress(f"T = {T:.6g} s: {solve_outcome(setup, sol, singular)}")
        return sol.feasible

    if T_hi is None:
        T_hi = _first_guess(setup) if T_lo is None else 2.0 * T_lo
    lo: float | None = T_lo
    start = T_hi
    while not ok(T_hi):
        lo = T_hi
        T_hi *= 2.0
        if T_hi > T_GROW * start:
            raise PlanInfeasibleError(
                f"{setup.where}: no duration up to {T_hi:.3g} s gives a plan within every limit (the limits cannot be "
                "met on the way, however slowly: a limit the flat outputs' end values need, or a basis too small). "
                "Widen the limits or move the end points.", limit="")
    if lo is None:
        lo = T_hi / 2.0
        while ok(lo):
            T_hi, lo = lo, lo / 2.0
            if lo < 1e-9 * start:
                return feasible[T_hi], None
    while T_hi - lo > rtol * T_hi:
        mid = 0.5 * (lo + T_hi)
        if ok(mid):
            T_hi = mid
        else:
            lo = mid
    return feasible[T_hi], lo


def _first_guess(setup: PlanSetup) -> float:
    """The fixed polynomial's shortest duration (cheap), or 1 s when it has none."""
    try:
        T = point_to_point_minimum_duration(setup.maps, setup.start, setup.end,  # type: ignore[arg-type]
                                            limits=setup.limits, p=setup.p, dbar=setup.dbar, box=setup.box_arg,
                                            after="continue")
    except Exception as exc:
        reraise_interrupt(exc)
        return 1.0
    return T if T is not None else 1.0


def plan_minimum_time(
    maps: FlatnessMaps,
    start: Point,
    end: Point,
    t0: float = 0.0,
    *,
    start_input: Any = None,
    end_input: Any = None,
    after: After = "hold",
    cost: Any = None,
    scenario: Any = None,
    limits: Mapping[str, tuple[float, float]] | None = None,
    basis: str = "bspline",
    n_coefficients: int = 20,
    degree: int | None = None,
    n_intervals: int | None = None,
    rtol: float = 1e-3,
    T_guess: float | None = None,
    free_end_inputs: bool = True,
    p: np.ndarray | None = None,
    dbar: np.ndarray | None = None,
    box: Mapping[str, tuple[float, float]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> FlatTrajectory:
    """The plan from ``start`` to ``end`` of the shortest duration within every limit (module docstring).

    Parameters
    ----------
    maps, start, end, t0, start_input, end_input, after, cost, scenario, limits, basis, n_coefficients, degree,
    n_intervals, p, dbar, box
        As :func:`~flatmpc.references.plan_optimal`.
    rtol : float
        Relative width of the final bracket [T_lo, T_hi] (default 0.1 %).
    T_guess : float, optional
        Where the bracket search starts [s] (default: the rest-to-rest polynomial's shortest T).
    free_end_inputs : bool
        Ends given without inputs leave v free there (default True: the input may step at t0 and
        at the end, as a bang-bang optimum does; z still matches the end points). False: v = 0
        at a rest end, continuous (the time is then longer by about 1 / n_coefficients).
    progress : callable, optional
        ``progress(line)`` with one line per duration the search tries (a long search says what
        it does).

    Returns
    -------
    FlatTrajectory
        Over [t0, t0 + T_min]; ``report`` (:class:`~flatmpc.references.plan_report.PlanReport`) holds
        T_min as ``report.T`` [s], the bracket's infeasible end as ``report.T_infeasible`` [s] (None when
        every duration tried planned) and the binding limits as ``report.binding``.

    Raises
    ------
    PlanInfeasibleError
        No duration gives a plan within the limits (an end point outside one, or a limit the
        motion cannot meet however slow).
    """
    _, t0 = check_duration(1.0, t0, "plan_minimum_time")
    if not (isinstance(rtol, (int, float)) and 0 < rtol < 1):
        from flatmpc.errors import ConfigurationError

        raise ConfigurationError(f"plan_minimum_time: rtol must be in (0, 1), received {rtol!r}.")
    if T_guess is not None:
        check_duration(T_guess, t0, "plan_minimum_time")
    setup = PlanSetup.make(maps, start, end, t0, after=after, start_input=start_input, end_input=end_input,
                           cost=cost, scenario=scenario, limits=limits, basis=basis, n_coefficients=n_coefficients,
                           degree=degree, n_intervals=n_intervals, p=p, dbar=dbar, box=box,
                           where="plan_minimum_time", free_end_inputs=free_end_inputs)
    lo = None
    hi = T_guess
    for attempt in range(MAX_REFINE + 1):
        best, lo = search_minimum_time(setup, T_lo=lo if attempt else None, T_hi=hi, rtol=rtol, progress=progress)
        opt = setup.solve(best.T, "optimal", warm=best) if best.plan is None else best
        sol = opt if opt.feasible and setup.verified(opt) else best
        traj = setup.trajectory(sol, "minimum_time", T_infeasible=lo)
        if lo is not None and setup.singular_failures.get(lo) and traj.report is not None:
            from flatmpc.references.singular_plans import singular_binding

            extra = singular_binding(setup, setup.singular_failures[lo], lo, sol.T)
            traj.report = replace(traj.report, binding=traj.report.binding + extra)
        found = traj.check()
        if not found:
            return traj
        if attempt == MAX_REFINE:
            if progress is not None:
                progress(f"the plan at T = {sol.T:.6g} s still leaves a limit between collocation points after "
                         f"{MAX_REFINE} refinements: {_by(found[0])}; it is returned as it is (its check() names it)")
            return traj
        setup.adjust(found, attempt)  # it leaves a limit between collocation points: the search again
        hi = best.T * (1.0 + 4 * rtol)
        if progress is not None:
            how = (f"a grid of {setup.n_intervals} collocation intervals" if setup.nlp is None
                   else "the limits it left tightened at the collocation points")
            progress(f"the plan at T = {sol.T:.6g} s leaves a limit between collocation points ({_by(found[0])}): "
                     f"searching again with {how}; the durations below are judged that way (one found infeasible "
                     "above stays so: the search again only adds constraints)")
    return traj


def _by(v: Any) -> str:
    """A LimitViolation with its excess: ``"<violation>, by <excess> <unit>"``."""
    from flatmpc.references.plan_limits import with_unit

    return f"{v}, by {with_unit(f'{v.excess:.3g}', v.unit)}" if np.isfinite(v.excess) else str(v)


def point_to_point_minimum_duration(
    maps: FlatnessMaps, start: Point, end: Point, *, limits: Mapping[str, tuple[float, float]] | None = None,
    scenario: Any = None, start_input: Any = None, end_input: Any = None, after: After = "hold",
    p: np.ndarray | None = None, dbar: np.ndarray | None = None, box: Mapping[str, tuple[float, float]] | None = None,
    T_start: float = 1.0, rtol: float = 1e-3,
) -> float | None:
    """The shortest T [s] for which :func:`plan_point_to_point`'s polynomial stays within every limit and range.

    ``limits`` are checked over the declared (and ``scenario``) ones, with the ranges. None when
    no T up to ``T_GROW * T_start`` does (a limit the end points themselves leave).
    """
    def ok(T: float) -> bool:
        plan = plan_point_to_point(maps, start, end, T, start_input=start_input, end_input=end_input, after=after,
                                   p=p, dbar=dbar, box=box)
        try:
            return not _leaves(plan, limits, scenario)
        except Exception as exc:
            reraise_interrupt(exc)
            return False

    hi = float(T_start)
    while not ok(hi):
        hi *= 2.0
        if hi > T_GROW * T_start:
            return None
    lo = hi / 2.0
    while ok(lo):
        hi, lo = lo, lo / 2.0
        if lo < 1e-12:
            return hi
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        hi, lo = (mid, lo) if ok(mid) else (hi, mid)
    return hi


def _leaves(plan: FlatTrajectory, limits: Mapping[str, tuple[float, float]] | None, scenario: Any) -> bool:
    if limits is None:
        return bool(plan.check(scenario=scenario))
    planned = FlatTrajectory(plan.maps, plan._segments, (plan._start_z, plan._start_v), (plan._end_z, plan._end_v),
                             plan._box, plan._plan_p, plan._plan_dbar, after=plan.after, limits=limits)
    return bool(planned.check(scenario=scenario))
