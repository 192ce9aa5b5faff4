"""What an optimal or minimum-time plan reports: its limits that bind, the report, the refusal.

Call contract
-------------
``plan.report`` (:class:`PlanReport`) of :func:`~flatmpc.references.plan_optimal` and
:func:`~flatmpc.references.plan_minimum_time`: the duration, cost, binding limits
(:class:`BindingLimit`: a physical limit, a verification range, or a limit the input reaches at a
singular point of the maps) and the solver's status. :class:`PlanInfeasibleError`: no plan within
every limit over the asked duration (a usage error, exit code 2), with the limit, the shortest
feasible duration and what binds there.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from flatmpc.errors import ConfigurationError
from flatmpc.references.plan_limits import with_unit

__all__ = ["BindingLimit", "PlanInfeasibleError", "PlanReport"]


class PlanInfeasibleError(ConfigurationError):
    """No plan within every limit exists over the asked duration (a usage error: exit code 2).

    Attributes
    ----------
    T : float
        The duration asked for [s].
    limit : str
        The limit that cannot be met (a state, input or quantity name; "" when unknown).
    T_min : float or None
        The smallest feasible duration [s], None when none was found.
    binding : tuple of BindingLimit
        The limits that bind at T_min.
    """

    usage_error = True

    def __init__(self, message: str, T: float = float("nan"), limit: str = "", T_min: float | None = None,
                 binding: tuple[BindingLimit, ...] = ()) -> None:
        super().__init__(message)
        self.T, self.limit, self.T_min, self.binding = float(T), limit, T_min, tuple(binding)


@dataclass(frozen=True)
class BindingLimit:
    """A limit the plan touches.

    Attributes
    ----------
    signal : str
        State, input or quantity name.
    kind : str
        ``"state"``, ``"input"`` or ``"quantity"``.
    side : str
        ``"upper"`` or ``"lower"``.
    bound : float
        The limit's value [unit].
    t : float
        Where the plan comes closest to it [s].
    source : str
        ``"limit"`` (a physical limit), ``"range"`` (the verification range) or ``"singular"`` (a
        limit the input reaches where the plan passes a singular point of the maps: the shorter
        duration the search found infeasible needed more there).
    unit : str
        The signal's unit.
    """

    signal: str
    kind: str
    side: str
    bound: float
    t: float
    source: str
    unit: str = ""

    def __str__(self) -> str:
        bound = with_unit(f"{self.bound:g}", self.unit)
        if self.source == "singular":
            return (f"{self.kind} {self.signal} at its {self.side} limit {bound} where the plan "
                    f"passes a singular point of the maps (t = {self.t:.4g} s: a shorter plan needs more there)")
        what = "limit" if self.source == "limit" else "verification range"
        return f"{self.kind} {self.signal} at its {self.side} {what} {bound} (t = {self.t:.4g} s)"


@dataclass(frozen=True)
class PlanReport:
    """What an optimal or minimum-time plan found.

    Attributes
    ----------
    kind : str
        ``"optimal"`` or ``"minimum_time"``.
    T : float
        Duration of the motion [s]; for a minimum-time plan the shortest duration found (T_min, within
        ``rtol`` of ``T_infeasible``).
    cost : float
        The cost of the plan (the integral over [t0, t0 + T]).
    binding : tuple of BindingLimit
        Limits the plan touches (within 1e-4 of their width).
    basis : str
    n_coefficients : int
    n_intervals : int
        Collocation intervals of the last solve.
    status : str
        IPOPT's return status of the last solve (or a sentence when the plan is not IPOPT's: the
        start point, the rest-to-rest polynomial).
    T_infeasible : float or None
        Minimum time: the longest duration found infeasible [s] (the bracket's lower end).
    solves : int
        NLP solves it took.
    """

    kind: str
    T: float
    cost: float
    binding: tuple[BindingLimit, ...]
    basis: str
    n_coefficients: int
    n_intervals: int
    status: str
    T_infeasible: float | None = None
    solves: int = 1
    limits: Mapping[str, tuple[float, float]] = field(default_factory=dict, repr=False)

    def __str__(self) -> str:
        bind = "; ".join(str(b) for b in self.binding) or "none"
        head = (f"minimum-time plan: T = {self.T:.6g} s" if self.kind == "minimum_time"
                else f"optimal plan over T = {self.T:.6g} s")
        extra = f" (infeasible at {self.T_infeasible:.6g} s)" if self.T_infeasible is not None else ""
        shape = (f"{self.basis} basis, {self.n_coefficients} coefficients per output" if self.basis != "polynomial"
                 else "the rest-to-rest polynomial (no NLP plan held the limits densely)")
        return (f"{head}{extra}, cost {self.cost:.6g}, binding limits: {bind}; {shape}, "
                f"{self.n_intervals} collocation intervals, {self.solves} NLP solve(s)")
