"""Optimal plans under limits: one CasADi NLP (IPOPT) over a flat output in a basis.

Call contract
-------------
::

    plan = plan_optimal(maps, start, end, T, t0=0.0, *, cost=None, scenario=None, limits=None,
                        basis="bspline", n_coefficients=20, degree=None, n_intervals=None)
    plan.report                       # PlanReport: cost, binding limits, basis, solver status
    plan.check()                      # [] : every declared and planned limit holds, densely

The end points are those of :func:`~flatmpc.references.plan_point_to_point` (setpoints,
derivatives, states with inputs; ``after=`` as there). The limits enforced are the declared
ones (``Signal.limits``, ``Quantity.limits``), overridden by ``scenario.limits``, then by
``limits``; states and inputs also stay in their verification range. They hold at the
collocation points of :mod:`flatmpc.references.flatnlp`; the plan is then checked densely
(:meth:`FlatTrajectory.check`) and, where it leaves a limit between the points, solved again
on a grid twice as fine (up to twice). The cost is ``cost`` (None: the integral of |v|^2; a
``CostWeights``; a callable ``cost(x, u, v)``), or the scenario's weights when only a scenario
is given.

The collocation grid (default :func:`default_intervals`) holds every break of a B-spline
basis, where v^(r) kinks and an input is most often extreme. No plan within the limits over T
(the feasibility NLP on the grid, without the back-offs a dense check adds):
:class:`PlanInfeasibleError` names the limit that cannot be met, the shortest T that plans
(:mod:`flatmpc.references.infeasible`: searched, then planned again from scratch) and the
limit that binds there.

A feasibility plan that passes a singular point of the maps and leaves a limit there between
collocation points within them is no plan (:mod:`flatmpc.references.singular_plans`); the
rest-to-rest polynomial, when its dense check holds every limit, is the floor: it is returned
(``report.basis == "polynomial"``) when no NLP plan holds them densely.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.basis import Basis
from flatmpc.references.endpoints import Conditions, Point, box_of, check_in_box, within_bound
from flatmpc.references.flatnlp import FEASIBLE_SLACK, FlatNLP, Solution
from flatmpc.references.plan_report import BindingLimit, PlanInfeasibleError, PlanReport
from flatmpc.references.trajectory import (
    After,
    FlatTrajectory,
    _plan,
    check_after,
    check_duration,
    plan_vectors,
    resolve_ends,
    segment_from_outputs,
)

__all__ = ["FEASIBLE_SLACK", "BindingLimit", "PlanInfeasibleError", "PlanReport", "PlanSetup", "default_intervals",
           "plan_optimal", "solve_optimal"]

MAX_REFINE = 4


def default_intervals(basis: Basis) -> int:
    """Collocation intervals for ``basis``: at least 40 (four per coefficient of a polynomial), and for a
    B-spline a multiple of its pieces, so that every break (where v^(r) kinks and an input is most
    often extreme) is a collocation point, also after the grid is refined (doubled)."""
    if basis.kind != "bspline":
        return max(40, 4 * basis.n)
    pieces = basis.n - basis.degree
    return pieces * max(2, math.ceil(40 / pieces))


def _limits_for(maps: FlatnessMaps, scenario: Any, limits: Any, where: str
                ) -> tuple[dict[str, tuple[float, float]], dict[str, tuple[float, float]]]:
    """(every limit to enforce, the limits given here or by the scenario) by name; ``limits`` a mapping or a
    resolved Limits (:func:`~flatmpc.limits.limit_pairs`)."""
    from flatmpc.limits import Limits, limit_pairs

    limits = limit_pairs(limits, where)

    system = maps.system
    if scenario is not None:
        resolved = scenario.resolve_limits(system, limits)
    else:
        resolved = Limits.resolve(system, None, limits)
    named = dict(getattr(scenario, "limits", None) or {})
    named.update(dict(limits or {}))
    return {k: (float(v[0]), float(v[1])) for k, v in resolved.names.items()}, named


@dataclass
class PlanSetup:
    """Everything a planner solves with: the resolved ends, limits, basis and NLP (built once)."""

    maps: FlatnessMaps
    start: Conditions
    end: Conditions
    t0: float
    after: After
    limits: dict[str, tuple[float, float]]
    named_limits: dict[str, tuple[float, float]]
    box: dict[str, tuple[float, float]]
    box_arg: Mapping[str, tuple[float, float]] | None
    p: np.ndarray
    dbar: np.ndarray
    basis: Basis
    n_intervals: int
    cost: Any
    free_v: tuple[str, ...] = ()
    backoff: dict[str, float] = field(default_factory=dict)
    range_backoff: dict[str, float] = field(default_factory=dict)
    nlp: FlatNLP | None = None
    solves: int = 0
    base_intervals: int = 0
    built: dict[int, FlatNLP] = field(default_factory=dict, repr=False)
    singular_failures: dict[float, list[Any]] = field(default_factory=dict, repr=False)
    where: str = "plan_optimal"
    """The function the user called: every message starts with it."""

    @classmethod
    def make(cls, maps: FlatnessMaps, start: Point, end: Point, t0: float, *, after: After, start_input: Any,
             end_input: Any, cost: Any, scenario: Any, limits: Any, basis: str, n_coefficients: int,
             degree: int | None, n_intervals: int | None, p: Any, dbar: Any, box: Any, where: str,
             free_end_inputs: bool = False) -> PlanSetup:
        pv, db = plan_vectors(maps, p, dbar, where)
        after = check_after(after, where)
        check_duration(1.0, t0, where)
        b = box_of(maps, box)
        a, e = resolve_ends(maps, start, end, b, pv, db, after, start_input, end_input, where)
        lim, named = _limits_for(maps, scenario, limits, where)
        r_max = max(int(r) for r in maps.relative_degrees)
        bs = Basis.make(basis, n_coefficients, degree, min_n=2 * r_max + 2, min_degree=r_max + 1)
        if n_intervals is None:
            n_intervals = default_intervals(bs)
        if not (isinstance(n_intervals, (int, np.integer)) and n_intervals >= 2):
            raise ConfigurationError(f"{where}: n_intervals must be an integer >= 2, received {n_intervals!r}.")
        if cost is None and scenario is not None:
            cost = scenario.cost
        free = tuple(w for w, c in (("start", a), ("end", e)) if free_end_inputs and c.given in ("setpoint", "state"))
        setup = cls(maps, a, e, float(t0), after, lim, named, b, box, pv, db, bs, int(n_intervals), cost, free,
                    base_intervals=int(n_intervals), where=where)
        setup._check_ends_within()
        return setup

    def _check_ends_within(self) -> None:
        """An end point outside a limit: no duration helps (PlanInfeasibleError naming it). A value on a limit
        up to rounding (:func:`~flatmpc.references.endpoints.within_bound`) is within it."""
        where = self.where
        system = self.maps.system
        from flatmpc.references.plan_limits import quantities_along, with_unit

        units = {s.name: s.unit for s in (*system.states, *system.inputs, *system.quantities)}
        for what, cond in (("start", self.start), ("end", self.end)):
            x, u = check_in_box(self.maps, cond, what, self.box, self.p, self.dbar, where)
            q = quantities_along(system, x[None, :], u[None, :], self.dbar, self.p)[0]
            vals = {**dict(zip(system.state_names, x, strict=True)), **dict(zip(system.input_names, u, strict=True)),
                    **dict(zip(system.quantity_names, q, strict=True))}
            for name, (lo, hi) in self.limits.items():
                val = float(vals[name])
                if not within_bound(val, lo, hi):
                    unit = units.get(name, "")
                    by = f" by {with_unit(f'{max(val - hi, lo - val):.3g}', unit)}" if np.isfinite(val) else ""
                    raise PlanInfeasibleError(
                        f"{where}: the {what} point itself has {name} = {with_unit(f'{val:.10g}', unit)}, outside its "
                        f"limit {with_unit(f'[{lo:g}, {hi:g}]', unit)}{by}: no plan of any duration starts or ends "
                        f"there within the limits. Move the {what} point or widen the limit.", limit=name)

    def ensure_nlp(self) -> FlatNLP:
        if self.nlp is None:
            self.nlp = self.built.get(self.n_intervals)
        if self.nlp is None:
            x_end, u_end = check_in_box(self.maps, self.end, "end", self.box, self.p, self.dbar, self.where)
            self.nlp = FlatNLP(self.maps, self.basis, self.n_intervals, self.limits, self.box, self.cost, self.p,
                               self.dbar, x_end, u_end)
            self.built[self.n_intervals] = self.nlp
        return self.nlp

    def fresh(self) -> PlanSetup:
        """This setup as :meth:`make` built it: its first grid, no back-off (the NLPs built so far shared).

        What :func:`plan_optimal` called again with the same arguments starts from, so a duration
        verified on it plans there too.
        """
        return replace(self, n_intervals=self.base_intervals, backoff={}, range_backoff={}, nlp=None, solves=0,
                       singular_failures={})

    def has_backoff(self) -> bool:
        """A dense check tightened some limit or range (:meth:`adjust`)."""
        return any(v > 0.0 for v in (*self.backoff.values(), *self.range_backoff.values()))

    def drop_backoff(self) -> None:
        """Forget the back-offs and refine the grid instead (a back-off that made the NLP infeasible)."""
        self.backoff, self.range_backoff = {}, {}
        self.refine()

    def refine(self) -> None:
        """Twice as many collocation intervals (the NLP is rebuilt at the next solve)."""
        self.n_intervals *= 2
        self.nlp = None

    def adjust(self, found: list[Any], attempt: int) -> None:
        """After a dense check found ``found`` (LimitViolations): tighten the limits left between the
        collocation points by twice their excess, or (a range left, or the first time) refine the grid."""
        nlp = self.ensure_nlp()
        if attempt == 0 or any(not np.isfinite(v.value) for v in found):
            self.refine()
            return
        for v in found:
            excess = max(v.value - v.hi, v.lo - v.value, 0.0)
            if v.source == "range" or v.signal not in nlp.widths:
                half = 0.5 * (v.hi - v.lo)
                self.range_backoff[v.signal] = self.range_backoff.get(v.signal, 0.0) + 2.0 * excess / half
            else:
                w = nlp.widths[v.signal][2]
                self.backoff[v.signal] = self.backoff.get(v.signal, 0.0) + 2.0 * excess / w

    def solve(self, T: float, phase: str, warm: Solution | None = None, start_only: bool = False) -> Solution:
        """One NLP solve at duration T [s] (warm-started from ``warm`` when given; ``start_only``: the
        start point itself, the rest-to-rest polynomial in the basis, when it is within every limit)."""
        nlp = self.ensure_nlp()
        P = nlp.parameters(T, self.start, self.end, 1.0)
        if warm is not None and warm.w.size == nlp.nw:
            w0 = warm.w
        else:
            guess = _plan(self.maps, self.start, self.end, T, self.t0, self.box_arg, self.p, self.dbar,
                          after="continue")
            w0 = nlp.guess(guess, T, P)
        if phase == "optimal":  # normalize the cost by its value at the start point
            j0 = abs(nlp.cost_of(w0, P))
            P[-1] = 1.0 / j0 if j0 > 1e-300 else 1.0
        else:
            P[-1] = 1e-6 / max(abs(nlp.cost_of(w0, P)), 1e-300)
        self.solves += 0 if start_only else 1
        return nlp.solve(P, w0, phase, self.free_v, self.backoff, self.range_backoff, start_only=start_only)

    def singular_note(self, sol: Solution) -> str:
        """What the plan of ``sol`` needs at the singular points of the maps it passes (its dense check)."""
        from flatmpc.references.singular_plans import singular_note

        return singular_note(self.singular_failures.get(sol.T) or self.trajectory(sol, "optimal").check())

    def verified(self, sol: Solution) -> bool:
        """False when the plan of a feasible ``sol`` passes a singular point of the maps and its dense check
        finds a limit left there (kept in ``singular_failures`` by T); True otherwise
        (:func:`~flatmpc.references.singular_plans.singular_violations`)."""
        from flatmpc.references.singular_plans import singular_violations

        found = singular_violations(self, sol)
        if found:
            self.singular_failures[sol.T] = found
        return not found

    def polynomial(self, T: float) -> Solution | None:
        """The rest-to-rest polynomial over T [s] as a solution, None unless it holds every limit densely
        (:func:`~flatmpc.references.singular_plans.polynomial_solution`)."""
        from flatmpc.references.singular_plans import polynomial_solution

        return polynomial_solution(self, T)

    def trajectory(self, sol: Solution, kind: str, **report: Any) -> FlatTrajectory:
        """The solution as a FlatTrajectory (one piece per basis piece, or its ``plan``) with its PlanReport."""
        if sol.plan is not None:
            traj = sol.plan
            traj.report = PlanReport(kind, sol.T, sol.cost, self.binding(sol), "polynomial", 0, self.n_intervals,
                                     sol.status, solves=self.solves, limits=dict(self.limits), **report)
            return traj
        segs = []
        T = sol.T
        pieces = [self.basis.local_polys(sol.coeffs[i]) for i in range(sol.coeffs.shape[0])]
        for k, (sa, sb, _) in enumerate(pieces[0]):
            segs.append(segment_from_outputs(self.maps, self.t0 + sa * T, (sb - sa) * T, [pc[k][2] for pc in pieces]))
        ends = [(self.start.z, self.start.v), (self.end.z, self.end.v)]
        if self.after == "continue":  # the chain continues with the plan's own v at its ends
            for k, s_end in enumerate((0.0, 1.0)):
                v = np.array([float((self.basis.matrix(np.array([s_end]), r) @ sol.coeffs[i])[0]) / T**r
                              for i, r in enumerate(self.maps.relative_degrees)])
                ends[k] = (ends[k][0], v)
        traj = FlatTrajectory(self.maps, tuple(segs), ends[0], ends[1],
                              self.box_arg, self.p, self.dbar, after=self.after, motions=((self.t0, T),),
                              limits=self.named_limits)
        binding = self.binding(sol)
        rep = PlanReport(kind, T, sol.cost, binding, self.basis.kind, self.basis.n, self.n_intervals, sol.status,
                         solves=self.solves, limits=dict(self.limits), **report)
        traj.report = rep
        return traj

    def binding(self, sol: Solution, tol: float = 1e-4) -> tuple[BindingLimit, ...]:
        """The limits (and verification ranges) within ``tol`` of their width at some collocation point."""
        system = self.maps.system
        from flatmpc.references.plan_limits import quantities_along

        nlp = self.ensure_nlp()
        t = self.t0 + nlp.s * sol.T
        Q = quantities_along(system, sol.X, sol.U, self.dbar, self.p)
        units = {**{s.name: s.unit for s in (*system.states, *system.inputs)},
                 **{q.name: q.unit for q in system.quantities}}
        out = []
        layers = [("limit", self.limits), ("range", self.box)]
        seen = set()
        for source, layer in layers:
            for name, (lo, hi) in layer.items():
                if name in seen:
                    continue
                if name in system.state_names:
                    kind, vals = "state", sol.X[:, system.state_names.index(name)]
                elif name in system.input_names:
                    kind, vals = "input", sol.U[:, system.input_names.index(name)]
                else:
                    kind, vals = "quantity", Q[:, system.quantity_names.index(name)]
                w = nlp.widths.get(name, (lo, hi, max(hi - lo, 1.0) if np.isfinite(hi - lo) else 1.0))[2]
                for side, bound, gap in (("upper", hi, hi - vals), ("lower", lo, vals - lo)):
                    extra = self.backoff.get(name, 0.0) if source == "limit" else self.range_backoff.get(name, 0.0)
                    if np.isfinite(bound) and float(np.min(gap)) <= (tol + 2.0 * extra) * w:
                        k = int(np.argmin(gap))
                        out.append(BindingLimit(name, kind, side, float(bound), float(t[k]), source, units[name]))
                        seen.add(name)
        return tuple(out)


def plan_optimal(
    maps: FlatnessMaps,
    start: Point,
    end: Point,
    T: float,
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
    free_end_inputs: bool = False,
    p: np.ndarray | None = None,
    dbar: np.ndarray | None = None,
    box: Mapping[str, tuple[float, float]] | None = None,
) -> FlatTrajectory:
    """The plan of least cost from ``start`` to ``end`` over [t0, t0 + T] within every limit (module docstring).

    Parameters
    ----------
    maps, start, end, T, t0, start_input, end_input, after, p, dbar, box
        As :func:`~flatmpc.references.plan_point_to_point`.
    cost : None, CostWeights or callable, optional
        None: the scenario's weights if a scenario is given, else the integral of |v|^2.
    scenario : Scenario, optional
        Its limits override the declared ones; its cost is the default.
    limits : mapping of name to (lo, hi), or Limits, optional
        Limits on states, inputs and quantities (over the scenario's and the declared ones); a
        resolved :class:`~flatmpc.scenario.Limits` (``Experiment.limits``) gives its named ones.
    basis : {"bspline", "poly"}
        The flat outputs' basis.
    n_coefficients : int
        Coefficients per flat output (>= 2 r + 2).
    degree : int, optional
        B-spline degree (default r_max + 1: v continuous and piecewise linear).
    n_intervals : int, optional
        Collocation intervals (default: twice the B-spline's pieces or four per polynomial
        coefficient, at least 40).
    free_end_inputs : bool
        Ends given without inputs (setpoints, states) leave v free there: z matches the end
        point, v may jump at t0 and t0 + T (the input steps, as in a bang-bang optimum). False
        (default): v = 0 at a rest end, continuous.

    Returns
    -------
    FlatTrajectory
        With ``report`` a :class:`PlanReport`.

    Raises
    ------
    PlanInfeasibleError
        No plan within the limits over T: names the limit, the smallest feasible T and the
        limit that binds there; or an end point outside a limit.
    ConfigurationError, UnknownOptionError, DimensionError
        Bad input, as :func:`plan_point_to_point`.
    """
    T, t0 = check_duration(T, t0, "plan_optimal")
    setup = PlanSetup.make(maps, start, end, t0, after=after, start_input=start_input, end_input=end_input,
                           cost=cost, scenario=scenario, limits=limits, basis=basis, n_coefficients=n_coefficients,
                           degree=degree, n_intervals=n_intervals, p=p, dbar=dbar, box=box, where="plan_optimal",
                           free_end_inputs=free_end_inputs)
    return solve_optimal(setup, T, "plan_optimal")


def solve_optimal(setup: PlanSetup, T: float, where: str, *, explain: bool = True) -> FlatTrajectory:
    """Feasibility, then the optimum, then the dense check (refining the grid), at duration T.

    The verdict "no plan" comes from the feasibility NLP on the grid without back-off: when a
    back-off a dense check added makes it infeasible, the back-off is dropped and the grid refined
    instead. ``explain`` False: the error is raised without searching the shortest feasible T.
    """
    traj = None
    for attempt in range(MAX_REFINE + 1):
        feas = setup.solve(T, "feasibility")
        if feas.feasible and not setup.verified(feas):  # unbounded at a singular point: the start point if within
            start = setup.solve(T, "feasibility", start_only=True)
            feas = start if start.feasible and setup.verified(start) else replace(
                feas, ok=False, status=setup.singular_note(feas))
        if not feas.feasible and setup.has_backoff():
            setup.drop_backoff()
            continue
        if not feas.feasible:
            poly = setup.polynomial(T)
            if poly is not None:
                return setup.trajectory(poly, "optimal")
            if not explain:
                raise PlanInfeasibleError(f"{where}: no plan over T = {T:g} s stays within every limit.", T=T)
            from flatmpc.references.infeasible import infeasible_error

            raise infeasible_error(setup, T, feas, where)
        opt = setup.solve(T, "optimal", warm=feas)
        sol = opt if opt.ok and (setup.verified(opt) or not setup.verified(feas)) else feas
        traj = setup.trajectory(sol, "optimal")
        found = traj.check()
        if not found:
            return traj
        setup.adjust(found, attempt)
    poly = setup.polynomial(T)
    if poly is not None:
        return setup.trajectory(poly, "optimal")
    return traj  # type: ignore[return-value]  (the dense check's violations stay visible in traj.check())
