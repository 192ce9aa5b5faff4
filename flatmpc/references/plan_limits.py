"""Limits of a plan: which states, inputs and quantities a planned motion leaves, sampled densely.

Call contract
-------------
::

    layers = limit_layers(system, limits, scenario, planned)   # [(source, {name: (lo, hi)}), ...]
    found = violations(system, times, X, U, Q, layers)          # -> list[LimitViolation]

``limits`` is a mapping or a resolved :class:`~flatmpc.scenario.Limits` (its named limits).
``limits=None`` checks the declared physical limits (``Signal.limits``, ``Quantity.limits``,
overridden by the scenario's, then by the limits the plan was planned under) and every state's
and input's verification range; given ``limits`` are checked alone. X (n, nx), U (n, nu) and
Q (n, n_quantities) are the plan mapped at ``times`` (n,). One violation per signal, against
the first layer it leaves (the physical limit before the range).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.references.endpoints import END_ROUNDING_TOL, bound_scale

__all__ = ["LimitViolation", "limit_layers", "quantities_along", "violations", "with_unit"]


def with_unit(text: str, unit: str) -> str:
    """``"<text> <unit>"``; a dimensionless unit ("1", "-" or none) leaves the number alone (not "1 1")."""
    return text if unit in ("", "1", "-") else f"{text} {unit}"


@dataclass(frozen=True)
class LimitViolation:
    """Where a planned signal leaves its limits.

    Attributes
    ----------
    signal : str
        State, input or quantity name.
    kind : str
        ``"state"``, ``"input"`` or ``"quantity"``.
    unit : str
        The signal's unit.
    lo, hi : float
        The limits [unit].
    t_first : float
        First sampled time outside [lo, hi] [s].
    t_worst : float
        Time of the largest excursion [s].
    value : float
        The value at ``t_worst`` [unit].
    source : str
        Which bound: ``"limit"`` (a physical limit: ``Signal.limits``, the scenario's or one
        given), ``"range"`` (the verification ``Signal.range``), "" when not said.
    """

    signal: str
    kind: str
    unit: str
    lo: float
    hi: float
    t_first: float
    t_worst: float
    value: float
    source: str = ""

    @property
    def excess(self) -> float:
        """How far beyond [lo, hi] the worst value is [unit] (inf when it has no value)."""
        return max(self.value - self.hi, self.lo - self.value) if np.isfinite(self.value) else float("inf")

    def __str__(self) -> str:
        src = {"limit": " [limit]", "range": " [verification range]"}.get(self.source, "")
        if not np.isfinite(self.value):  # the plan's flat coordinates have no state (or input) there
            return (f"{self.kind} {self.signal} leaves {with_unit(f'[{self.lo:g}, {self.hi:g}]', self.unit)} at t = "
                    f"{self.t_first:.4g} s and has no value at t = {self.t_worst:.4g} s: the plan leaves the region "
                    f"where the flatness maps have a solution (too fast a motion){src}")
        return (f"{self.kind} {self.signal} leaves {with_unit(f'[{self.lo:g}, {self.hi:g}]', self.unit)} at t = "
                f"{self.t_first:.4g} s (worst {with_unit(f'{self.value:.4g}', self.unit)} at t = {self.t_worst:.4g} s)"
                f"{src}")


def _signals(system: Any) -> dict[str, tuple[str, int, str]]:
    out = {s.name: ("state", i, s.unit) for i, s in enumerate(system.states)}
    out.update({s.name: ("input", i, s.unit) for i, s in enumerate(system.inputs)})
    out.update({q.name: ("quantity", i, q.unit) for i, q in enumerate(system.quantities)})
    return out


def _pair(k: str, lim: object, where: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in lim)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ConfigurationError(f"{where}: limits[{k!r}] must be (lo, hi), received {lim!r}.") from None
    if math.isnan(lo) or math.isnan(hi):
        raise ConfigurationError(
            f"{where}: limits[{k!r}] is NaN, received ({lo}, {hi}); give numbers (-inf/inf for no bound)."
        )
    if not lo <= hi:
        raise ConfigurationError(f"{where}: limits[{k!r}] needs lo <= hi, received ({lo}, {hi}).")
    return lo, hi


def limit_layers(system: Any, limits: Mapping[str, tuple[float, float]] | None, scenario: Any = None,
                 planned: Mapping[str, tuple[float, float]] | None = None,
                 where: str = "check") -> list[tuple[str, dict[str, tuple[float, float]]]]:
    """The limits to check, as ordered layers (module docstring).

    Raises
    ------
    UnknownOptionError
        A limit names no state, input or quantity.
    ConfigurationError
        A limit is not a pair lo <= hi, or is NaN.
    """
    from flatmpc.limits import limit_pairs

    signals = _signals(system)
    limits = limit_pairs(limits, where)
    if limits is not None:
        for k in limits:
            if k not in signals:
                raise UnknownOptionError(f"signal in {where}(limits)", k, list(signals),
                                         hint="Limits name states, inputs and quantities.")
        return [("", {k: _pair(k, v, where) for k, v in limits.items()})]
    from flatmpc.scenario import Limits

    declared = dict((scenario.resolve_limits(system) if scenario is not None else Limits.resolve(system)).names)
    for k, v in (planned or {}).items():
        declared[k] = _pair(k, v, where)
    ranges = {s.name: (float(s.range[0]), float(s.range[1])) for s in (*system.states, *system.inputs)}
    return [("limit", {k: (float(v[0]), float(v[1])) for k, v in declared.items() if k in signals}),
            ("range", ranges)]


def quantities_along(system: Any, X: np.ndarray, U: np.ndarray, dbar: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The system's quantities (n, n_quantities) along X (n, nx), U (n, nu); d = dbar's first nd entries."""
    n = X.shape[0]
    if not system.quantities or n == 0:
        return np.zeros((n, len(system.quantities)))
    db = np.asarray(dbar, dtype=float).reshape(-1)
    d = db[: system.nd] if db.size >= system.nd else np.zeros(system.nd)
    qf = system.quantities_function.map(n)
    Q = qf(X.T, U.T, np.tile(d[:, None], (1, n)), np.tile(np.asarray(p, dtype=float)[:, None], (1, n)))
    return np.array(Q, dtype=float).reshape(-1, n).T


def violations(system: Any, times: np.ndarray, X: np.ndarray, U: np.ndarray, Q: np.ndarray,
               layers: list[tuple[str, dict[str, tuple[float, float]]]]) -> list[LimitViolation]:
    """One LimitViolation per signal that leaves a layer's limit by more than rounding (:data:`~.endpoints.
    END_ROUNDING_TOL` of its width: a valve closed at rest planned at -1.8e-15), states first (module docstring)."""
    signals = _signals(system)
    arrays = {"state": X, "input": U, "quantity": Q}
    out = []
    for name, (kind, i, unit) in signals.items():
        vals = arrays[kind][:, i]
        for source, layer in layers:
            if name not in layer:
                continue
            lo, hi = layer[name]
            exc = np.maximum(vals - hi, lo - vals)
            tol = END_ROUNDING_TOL * bound_scale(lo, hi)  # a plan at rest on a limit maps onto it to rounding
            if np.any(exc > tol) or not np.all(np.isfinite(vals)):
                exc = np.where(np.isfinite(exc), exc, np.inf)
                first = int(np.argmax(exc > tol))
                worst = int(np.argmax(exc))
                out.append(LimitViolation(name, kind, unit, lo, hi, float(times[first]), float(times[worst]),
                                          float(vals[worst]), source))
                break  # one report per signal: the first layer (the physical limit) it leaves
    return out
