"""The named scalars a :class:`~flatmpc.system.FlatSystem` is declared with: signals, parameters, quantities.

Call contract
-------------
* :class:`Signal` (a state, input or disturbance), :class:`Parameter` (a value with its
  admissible set) and :class:`Quantity` (an expression of ``(x, u, d, p)`` for metrics, plots and
  soft limits) are frozen dataclasses validated in ``__post_init__``; ranges and limits are
  ``(low, high)`` in the signal's unit.
* ``check_limit_pair(value, where) -> (low, high) | None``: the one check of every limit pair
  (signals, quantities, scenarios, experiments).
* ``SignalLike`` is a Signal or a bare scalar ``casadi.SX`` symbol; ``_as_signal`` wraps the
  latter in a Signal with the defaults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError
from flatmpc.symbols import _check_scalar_symbol


def check_limit_pair(value: object, where: str) -> tuple[float, float] | None:
    """A validated ``(low, high)`` limit pair (None passes through).

    Raises
    ------
    ConfigurationError
        Not a pair of numbers, a NaN, both sides infinite in the same direction, or low >= high
        (``where`` names the argument in the message).
    """
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ConfigurationError(
            f"{where}: expected a pair (low, high) of numbers, received {value!r}. Give e.g. (-1500.0, 1500.0), "
            "with -inf or inf for a one-sided limit."
        ) from None
    if np.isnan(lo) or np.isnan(hi):
        raise ConfigurationError(f"{where}: received NaN in {value!r}; give numbers (use -inf/inf for no bound).")
    if not lo < hi:
        raise ConfigurationError(
            f"{where}: expected low < high, received ({lo:g}, {hi:g}). Swap the bounds or widen them."
        )
    return (lo, hi)


@dataclass(frozen=True)
class Signal:
    """A named scalar signal: a state, an input or a disturbance.

    Parameters
    ----------
    symbol : casadi.SX
        Scalar symbol; its name (``symbol.name()``) is the signal's name.
    unit : str
        Physical unit, for display only (e.g. ``"m/s"``).
    description : str
        Human-readable meaning (e.g. ``"chassis velocity"``).
    range : tuple of float
        ``(low, high)`` box used when sampling for verification and tests, in ``unit``.
    limits : tuple of float, optional
        ``(low, high)`` physical limits, in ``unit`` (inputs: actuator limits, enforced as hard
        constraints; states: soft constraints), distinct from the verification ``range``; one
        side may be infinite. None: no limit. A scenario may override them
        (:attr:`flatmpc.scenario.Scenario.limits`).
    constant : bool
        Disturbances only: the disturbance is a constant of unknown value (an offset, a load),
        not a signal that moves; estimators model it as one (a random walk,
        ``DisturbanceModel("constant")``) unless told otherwise. Every channel that
        :func:`flatmpc.system.with_disturbances` adds is constant.
    """

    symbol: ca.SX
    unit: str = ""
    description: str = ""
    range: tuple[float, float] = (-1.0, 1.0)
    limits: tuple[float, float] | None = None
    constant: bool = False

    def __post_init__(self) -> None:
        _check_scalar_symbol(self.symbol, "Signal")
        if not isinstance(self.constant, bool):
            raise ConfigurationError(f"signal {self.name!r}: constant must be True or False, received "
                                     f"{self.constant!r}.")
        lo, hi = (float(v) for v in self.range)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ConfigurationError(
                f"signal {self.name!r}: range must be finite with low < high, received {self.range}. "
                "Give e.g. range=(-0.1, 0.1)."
            )
        object.__setattr__(self, "range", (lo, hi))
        object.__setattr__(self, "limits", check_limit_pair(self.limits, f"signal {self.name!r}: limits"))

    @property
    def name(self) -> str:
        """Name of the signal (the CasADi symbol's name)."""
        return str(self.symbol.name())

    def label(self) -> str:
        """``"name [unit]"`` for axis labels and tables."""
        return f"{self.name} [{self.unit}]" if self.unit else self.name


@dataclass(frozen=True)
class Parameter:
    """A named scalar parameter with its default value and, optionally, its admissible values.

    Parameters
    ----------
    symbol : casadi.SX
        Scalar symbol; its name is the parameter's name.
    value : float
        Default value, in ``unit``.
    unit : str
        Physical unit, for display only.
    description : str
        Human-readable meaning.
    range : tuple of float, optional
        Admissible closed interval ``(low, high)`` [unit]; either end may be infinite, e.g.
        ``(0.0, inf)`` for a damping that may vanish. None: any finite value.
    positive : bool
        The value must be > 0 (a mass, a stiffness, a length); combines with ``range``.

    Every value the parameter takes (its default, ``FlatSystem.params``, a plant value or a
    dispersed sample, the vector a simulation is given) is checked by :meth:`check`: finite,
    and admissible when declared.
    """

    symbol: ca.SX
    value: float
    unit: str = ""
    description: str = ""
    range: tuple[float, float] | None = None
    positive: bool = False

    def __post_init__(self) -> None:
        _check_scalar_symbol(self.symbol, "Parameter")
        if self.range is not None:
            try:
                lo, hi = (float(v) for v in self.range)
            except (TypeError, ValueError):
                lo, hi = math.nan, math.nan
            if math.isnan(lo) or math.isnan(hi) or not lo <= hi:
                raise ConfigurationError(
                    f"parameter {self.name!r}: range must be (low, high) with low <= high (either may be infinite), "
                    f"received {self.range!r}. Give e.g. range=(0.0, math.inf)."
                )
            object.__setattr__(self, "range", (lo, hi))
        if not isinstance(self.positive, bool):
            raise ConfigurationError(f"parameter {self.name!r}: positive must be True or False, received "
                                     f"{self.positive!r}.")
        v = float(self.value)
        if not np.isfinite(v):
            raise ConfigurationError(f"parameter {self.name!r}: default value must be finite, received {self.value}.")
        object.__setattr__(self, "value", self.check(v, "default value of"))

    @property
    def name(self) -> str:
        """Name of the parameter (the CasADi symbol's name)."""
        return str(self.symbol.name())

    def admissible(self) -> str:
        """The admissible values in words, e.g. ``"> 0"``, ``"in [0, inf]"``, ``"finite"``."""
        parts = ["> 0"] if self.positive else []
        if self.range is not None:
            parts.append(f"in [{self.range[0]:g}, {self.range[1]:g}]")
        return " and ".join(parts) or "finite"

    def check(self, value: float, what: str = "value of") -> float:
        """``value`` as a float after checking it is finite and admissible (class docstring).

        Raises
        ------
        ConfigurationError
            ``"<what> parameter 'ms' must be > 0 [kg] (sprung mass), received -100"``.
        """
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        ok = math.isfinite(v) and not (self.positive and v <= 0)
        if ok and self.range is not None:
            ok = self.range[0] <= v <= self.range[1]
        if not ok:
            desc = f" ({self.description})" if self.description else ""
            unit = f" [{self.unit}]" if self.unit else ""
            need = self.admissible() if math.isfinite(v) else "finite" + (
                f" and {self.admissible()}" if self.admissible() != "finite" else "")
            raise ConfigurationError(
                f"{what} parameter {self.name!r} must be {need}{unit}{desc}, received {value!r}. Give a physical "
                "value (the model declares what is admissible)."
            )
        return v


@dataclass(frozen=True)
class Quantity:
    """A named performance quantity, an expression of ``(x, u, d, p)``.

    Used by the metrics (peak, RMS) and plots, e.g. suspension deflection ``zs - zu`` or chassis
    acceleration (write it with the dynamics expression of the velocity state).

    Parameters
    ----------
    name : str
        Identifier, unique among states, inputs, disturbances, parameters and quantities.
    expression : casadi.SX
        Scalar expression of the system's x, u, d, p.
    unit : str
        Physical unit.
    description : str
        Human-readable meaning.
    limits : tuple of float, optional
        ``(low, high)`` limits on the quantity [unit] (e.g. suspension travel), enforced by the
        constrained controllers as soft constraints; one side may be infinite. None: no limit.
    """

    name: str
    expression: ca.SX
    unit: str = ""
    description: str = ""
    limits: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "limits", check_limit_pair(self.limits, f"quantity {self.name!r}: limits"))

    def label(self) -> str:
        """``"name [unit]"``."""
        return f"{self.name} [{self.unit}]" if self.unit else self.name


SignalLike = Signal | ca.SX


def _as_signal(s: SignalLike, where: str) -> Signal:
    return s if isinstance(s, Signal) else Signal(_check_scalar_symbol(s, where))
