"""Physical limits of one system, resolved by name: hard input limits, soft state and quantity limits.

:meth:`Limits.resolve` merges the limits a system declares on its signals and quantities with a
scenario's and the command line's overrides (``--limit``); :meth:`flatmpc.scenario.Scenario.
resolve_limits` is the usual way in. Arrays hold -inf/inf where a side has no limit.
:func:`limit_pairs` reads a ``limits=`` argument: a mapping ``{name: (lo, hi)}`` or a resolved
:class:`Limits` (e.g. ``Experiment.limits``: its named limits).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from flatmpc.system import FlatSystem

__all__ = ["VIOLATION_REL_TOL", "Limits", "frozen_map", "limit_pairs", "limit_scale"]

VIOLATION_REL_TOL = 1e-6
"""An excess counts as a violation above this fraction of the limit's scale (:meth:`Limits.violations`): the
QP solvers' primal tolerance, well below anything a plant feels (0.16 um on a +-8 cm travel limit)."""


def limit_scale(lo: float, hi: float) -> float:
    """The width a limit's excess is measured against [unit of the signal]: hi - lo, or for a one-sided or empty
    interval the largest finite bound's magnitude (1 when there is none or it is 0)."""
    if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
        return float(hi - lo)
    return max((abs(float(b)) for b in (lo, hi) if np.isfinite(b) and b != 0.0), default=1.0)


def frozen_map(m: Mapping[str, Any] | None) -> Mapping[str, Any]:
    """A read-only copy of ``m`` (an empty one for None)."""
    return MappingProxyType(dict(m or {}))


def limit_pairs(limits: object, where: str) -> Mapping[str, Any] | None:
    """A ``limits=`` argument as ``{name: (lo, hi)}``: a mapping as given, a :class:`Limits` by its
    :attr:`~Limits.names`, None as None.

    Raises
    ------
    ConfigurationError
        Anything else: says what to pass (``where`` names the function called).
    """
    if limits is None or isinstance(limits, Mapping):
        return limits
    if isinstance(limits, Limits):
        return dict(limits.names)
    from flatmpc.errors import ConfigurationError

    raise ConfigurationError(
        f"{where}: limits must be a mapping {{name: (lo, hi)}} of states, inputs and quantities (e.g. "
        f"{{'u': (0.0, 10.0)}}) or a Limits object (Experiment.limits, Scenario.resolve_limits(system)), received "
        f"{type(limits).__name__} {limits!r:.80}."
    )


@dataclass(frozen=True, eq=False)
class Limits:
    """Physical limits of one system, resolved by name (:meth:`Scenario.resolve_limits`).

    Inputs are hard limits (constrained controllers enforce them, the others saturate at them,
    and every controller clips its applied u to them); states and quantities are soft limits.
    Arrays hold -inf/inf where a side has no limit.

    Attributes
    ----------
    u_lo, u_hi : numpy.ndarray, shape (nu,)
        Input limits [unit(u)].
    x_lo, x_hi : numpy.ndarray, shape (nx,)
        State limits [unit(x)].
    quantity_index : tuple of int
        Indices (into ``system.quantity_names``) of the limited quantities.
    q_lo, q_hi : numpy.ndarray, shape (len(quantity_index),)
        Their limits [unit(q)].
    soft_penalty : (float, float)
        ``(l1, l2)`` of the soft penalty on the excess relative to :meth:`soft_scale`.
    names : mapping of name to (low, high)
        Every limited signal or quantity by name.
    input_names, state_names, quantity_names : tuple of str
        The system's names (the quantity names of all quantities, limited or not).
    """

    u_lo: np.ndarray
    u_hi: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    quantity_index: tuple[int, ...]
    q_lo: np.ndarray
    q_hi: np.ndarray
    soft_penalty: tuple[float, float]
    names: Mapping[str, tuple[float, float]]
    input_names: tuple[str, ...]
    state_names: tuple[str, ...]
    quantity_names: tuple[str, ...]

    @classmethod
    def resolve(
        cls,
        system: FlatSystem,
        scenario_limits: Mapping[str, tuple[float, float]] | Limits | None = None,
        overrides: Mapping[str, tuple[float, float]] | Limits | None = None,
        soft_penalty: tuple[float, float] = (1e4, 1e6),
    ) -> Limits:
        """Declared limits of ``system``, overridden by ``scenario_limits`` then ``overrides``.

        Each layer is a mapping ``{name: (lo, hi)}`` or a resolved :class:`Limits` (its named limits,
        :func:`limit_pairs`).
        """
        from flatmpc.errors import UnknownOptionError
        from flatmpc.system import check_limit_pair

        merged: dict[str, tuple[float, float] | None] = {}
        for s in (*system.states, *system.inputs):
            merged[s.name] = s.limits
        for q in system.quantities:
            merged[q.name] = q.limits
        valid = list(system.state_names + system.input_names + system.quantity_names)
        for where, given in (("Scenario.limits", scenario_limits), ("limit override (--limit)", overrides)):
            layer = limit_pairs(given, f"Limits.resolve ({where})")
            for k, v in (layer or {}).items():
                if k not in merged:
                    hint = ""
                    if k in system.disturbance_names or k in system.parameter_names:
                        hint = f"{k!r} is a disturbance or parameter; only states, inputs and quantities take limits."
                    raise UnknownOptionError(f"state, input or quantity in {where}", str(k), valid, hint=hint)
                merged[k] = check_limit_pair(v, f"{where}[{k!r}]")

        def arrays(names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
            lo = np.array([(merged[n] or (-np.inf, np.inf))[0] for n in names], dtype=float)
            hi = np.array([(merged[n] or (-np.inf, np.inf))[1] for n in names], dtype=float)
            return lo, hi

        u_lo, u_hi = arrays(system.input_names)
        x_lo, x_hi = arrays(system.state_names)
        qi = tuple(i for i, n in enumerate(system.quantity_names) if merged[n] is not None)
        q_lo, q_hi = arrays(tuple(system.quantity_names[i] for i in qi))
        named = {k: v for k, v in merged.items() if v is not None}
        for a in (u_lo, u_hi, x_lo, x_hi, q_lo, q_hi):
            a.flags.writeable = False
        return cls(u_lo, u_hi, x_lo, x_hi, qi, q_lo, q_hi, (float(soft_penalty[0]), float(soft_penalty[1])),
                   frozen_map(named), system.input_names, system.state_names, system.quantity_names)

    @property
    def has_input_limits(self) -> bool:
        """True when some input has a finite limit."""
        return bool(np.any(np.isfinite(self.u_lo)) or np.any(np.isfinite(self.u_hi)))

    @property
    def soft(self) -> tuple[tuple[str, str, int, float, float], ...]:
        """The soft limits ``(name, kind, index, low, high)``, kind ``"state"`` or ``"quantity"``.

        ``index`` is the state's index, or the quantity's index in ``quantity_names``.
        """
        out = [(n, "state", i, float(self.x_lo[i]), float(self.x_hi[i])) for i, n in enumerate(self.state_names)
               if np.isfinite(self.x_lo[i]) or np.isfinite(self.x_hi[i])]
        out += [(self.quantity_names[i], "quantity", i, float(lo), float(hi))
                for i, lo, hi in zip(self.quantity_index, self.q_lo, self.q_hi, strict=True)]
        return tuple(out)

    @staticmethod
    def soft_scale(lo: float, hi: float) -> float:
        """The width the soft penalty's excess is divided by: hi - lo, or the finite side's magnitude."""
        if np.isfinite(lo) and np.isfinite(hi):
            return float(hi - lo)
        side = lo if np.isfinite(lo) else hi
        return float(abs(side)) if np.isfinite(side) and side != 0 else 1.0

    def clip_input(self, u: np.ndarray) -> bool:
        """Clip u (nu,) in place to the input limits; True when the clip acted (a NaN stays NaN)."""
        acted = bool(np.any(u < self.u_lo) or np.any(u > self.u_hi))
        if acted:
            np.clip(u, self.u_lo, self.u_hi, out=u)
        return acted

    def violations(self, x: np.ndarray, u: np.ndarray, q: np.ndarray) -> dict[str, tuple[int, float]]:
        """Per limited name: (number of samples beyond the limit, largest excess [unit]).

        A sample counts when its excess is more than :data:`VIOLATION_REL_TOL` of the limit's scale (its
        width, or the finite bound's magnitude for a one-sided limit, 1 unit for a one-sided limit at 0):
        an excess at the level of rounding and of a solver's primal tolerance on a solution at the limit
        is not a violation.
        The largest excess is the exact one, whatever its size.

        Parameters
        ----------
        x : numpy.ndarray, shape (N, nx) or (N + 1, nx)
            Logged states (the first N rows are used, N = len(u)).
        u : numpy.ndarray, shape (N, nu)
            Applied inputs.
        q : numpy.ndarray, shape (N, n_quantities)
            Logged quantities (all of the system's, in order).
        """
        n = len(u)
        out: dict[str, tuple[int, float]] = {}

        def add(name: str, series: np.ndarray, lo: float, hi: float) -> None:
            exc = np.maximum(np.maximum(series - hi, lo - series), 0.0)
            exc = np.where(np.isfinite(series), exc, np.inf)
            scale = limit_scale(lo, hi)
            out[name] = (int(np.sum(exc > VIOLATION_REL_TOL * scale)), float(np.max(exc, initial=0.0)))

        for i, name in enumerate(self.input_names):
            if np.isfinite(self.u_lo[i]) or np.isfinite(self.u_hi[i]):
                add(name, u[:, i], self.u_lo[i], self.u_hi[i])
        for name, kind, i, lo, hi in self.soft:
            add(name, x[:n, i] if kind == "state" else q[:n, i], lo, hi)
        return out

    def saturated_beyond(self, name: str, x: np.ndarray, u: np.ndarray, q: np.ndarray) -> tuple[int, int]:
        """``(samples beyond the soft limit name, those of them with every input on one of its hard limits)``: where
        all the inputs are on their limits the controller has no authority left to hold the soft one, and no
        penalty makes it (within :data:`VIOLATION_REL_TOL` of a limit's scale counts as on it). One input of several
        on a limit is not that: the others can still act (two pumps, the cold one at 0 V, the hot one free).
        ``(0, 0)`` for a name that is no soft limit. Shapes as :meth:`violations`."""
        n = len(u)
        soft = next(((kind, i, lo, hi) for nm, kind, i, lo, hi in self.soft if nm == name), None)
        if soft is None or not n:
            return 0, 0
        kind, i, lo, hi = soft
        series = x[:n, i] if kind == "state" else q[:n, i]
        beyond = np.maximum(series - hi, lo - series) > VIOLATION_REL_TOL * limit_scale(lo, hi)
        on = np.ones(n, dtype=bool) if len(self.input_names) else np.zeros(n, dtype=bool)
        for j in range(len(self.input_names)):
            a, b = self.u_lo[j], self.u_hi[j]
            tol = VIOLATION_REL_TOL * limit_scale(a, b)
            on &= (np.isfinite(a) & (u[:, j] <= a + tol)) | (np.isfinite(b) & (u[:, j] >= b - tol))
        return int(np.sum(beyond)), int(np.sum(beyond & on))

    def describe(self) -> str:
        """One line: every limit by name."""
        if not self.names:
            return "no limits"
        return ", ".join(f"{k} in [{lo:g}, {hi:g}]" for k, (lo, hi) in self.names.items())
