"""Symbolic definition of a nonlinear system with a candidate flat output.

Call contract (shapes stated once for the whole package)
--------------------------------------------------------
========  ==========  =====================================================================
symbol    shape       meaning
========  ==========  =====================================================================
x         (nx,)       state
u         (nu,)       input
d         (nd,)       exogenous disturbance (known or previewed, e.g. road height)
p         (np,)       parameters (defaults in :attr:`FlatSystem.p_default`)
y         (ny,)       candidate flat output, ny == nu
========  ==========  =====================================================================

The continuous dynamics are ``x' = f(x, u, d, p)`` and the flat output is ``y = h(x, d, p)``.
All symbols are scalar CasADi ``SX`` symbols; their CasADi names are the names users see in
summaries, plots and error messages, so they must be unique.

Example
-------
>>> import casadi as ca
>>> from flatmpc.system import FlatSystem, Parameter, Signal
>>> q, w, tau = ca.SX.sym("q"), ca.SX.sym("w"), ca.SX.sym("tau")
>>> J = ca.SX.sym("J")
>>> sys = FlatSystem(
...     name="rotor",
...     states=[Signal(q, "rad"), Signal(w, "rad/s")],
...     inputs=[Signal(tau, "N m")],
...     parameters=[Parameter(J, 0.1, "kg m^2")],
...     dynamics=[w, tau / J],
...     flat_output=[q],
... )
>>> sys.nx, sys.nu
(2, 1)
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, NameClashError
from flatmpc.sensors import Sensor, SensorSet

__all__ = ["FlatSystem", "Parameter", "Quantity", "Signal", "check_limit_pair", "with_disturbances"]

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_scalar_symbol(sym: object, where: str) -> ca.SX:
    if not isinstance(sym, ca.SX):
        raise DimensionError(
            f"{where}: expected a scalar casadi.SX symbol, received {type(sym).__name__}. "
            "Create it with casadi.SX.sym('name')."
        )
    if sym.shape != (1, 1) or not sym.is_symbolic():
        raise DimensionError(
            f"{where}: expected a scalar casadi.SX symbol (shape (1, 1)), received an expression "
            f"of shape {sym.shape}{'' if sym.is_symbolic() else ' that is not a pure symbol'}. "
            "Declare one SX.sym per scalar signal."
        )
    name = sym.name()
    if not _NAME_RE.match(name):
        raise ConfigurationError(
            f"{where}: symbol name {name!r} is not an identifier (letters, digits, underscore). "
            "Rename the symbol."
        )
    return sym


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
    """

    symbol: ca.SX
    unit: str = ""
    description: str = ""
    range: tuple[float, float] = (-1.0, 1.0)
    limits: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        _check_scalar_symbol(self.symbol, "Signal")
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


def _vec(exprs: Sequence[ca.SX] | ca.SX, where: str) -> ca.SX:
    if isinstance(exprs, ca.SX):
        if exprs.shape[1] != 1 and exprs.shape[0] != 1:
            raise DimensionError(f"{where}: expected a vector expression, received shape {exprs.shape}.")
        return ca.vec(exprs)
    items = []
    for i, e in enumerate(exprs):
        if isinstance(e, (int, float)):
            e = ca.SX(float(e))
        if not isinstance(e, ca.SX):
            raise DimensionError(f"{where}[{i}]: expected a casadi.SX expression, received {type(e).__name__}.")
        if e.shape != (1, 1):
            raise DimensionError(f"{where}[{i}]: expected a scalar expression, received shape {e.shape}.")
        items.append(e)
    return ca.vertcat(*items) if items else ca.SX(0, 1)


def _check_constants(expr: ca.SX, args: ca.SX, where: str, rows: Sequence[str]) -> None:
    """ConfigurationError when a row of ``expr`` holds a nan or inf constant (e.g. ``m = float("nan")``)."""
    for i, row in enumerate(rows):
        fn = ca.Function("chk", [args], [expr[i]])
        for k in range(fn.n_instructions()):
            if fn.instruction_id(k) == ca.OP_CONST and not np.isfinite(fn.instruction_constant(k)):
                raise ConfigurationError(
                    f"{where}: the expression of {row} holds the constant {fn.instruction_constant(k)}; expected "
                    "finite constants. Check the model's numeric values (a nan or inf in a constant, or a "
                    "division by zero of constants), or make the value a Parameter."
                )


@dataclass(frozen=True, eq=False)
class FlatSystem:
    """A nonlinear system ``x' = f(x, u, d, p)`` with a candidate flat output ``y = h(x, d, p)``.

    Parameters
    ----------
    name : str
        Identifier of the system (used for file names and caches).
    states, inputs : sequence of Signal or casadi.SX
        The scalar state and input signals, in order.
    dynamics : sequence of casadi.SX or mapping of state symbol name to expression
        ``f``: one scalar expression per state, in state order (or keyed by state name).
    flat_output : sequence of casadi.SX
        ``h``: one scalar expression per input (ny == nu); may depend on x, d and p, not on u.
    disturbances : sequence of Signal or casadi.SX, optional
        Exogenous signals whose time derivatives are known (measured or previewed).
    parameters : sequence of Parameter, optional
        Parameters with default values.
    output_names : sequence of str, optional
        Names of the flat outputs (default ``y0, y1, ...``).
    quantities : sequence of Quantity, optional
        Named performance quantities for metrics and plots.
    description : str
        One line shown in summaries.
    sensors : SensorSet, sequence of Sensor, or None
        What is measured (:mod:`flatmpc.sensors`): named signals or quantities with their noise
        densities and a sample rate, for the estimators of :mod:`flatmpc.estimation`. A sequence
        is a set sampled at the control rate. None: no sensors declared (the estimators then need
        a set from the scenario or the caller).

    Raises
    ------
    DimensionError
        A symbol is not scalar, a dynamics entry is missing, or ny != nu.
    NameClashError
        Two symbols or quantities share a name.
    ConfigurationError
        An expression depends on a symbol that is not declared, or y depends on u.
    """

    name: str
    states: Sequence[SignalLike]
    inputs: Sequence[SignalLike]
    dynamics: Sequence[ca.SX] | Mapping[str, ca.SX]
    flat_output: Sequence[ca.SX]
    disturbances: Sequence[SignalLike] = ()
    parameters: Sequence[Parameter] = ()
    output_names: Sequence[str] | None = None
    quantities: Sequence[Quantity] = ()
    description: str = ""
    sensors: SensorSet | Sequence[Sensor] | None = None
    # Derived in __post_init__ (not constructor arguments).
    x: ca.SX = field(init=False, repr=False)
    u: ca.SX = field(init=False, repr=False)
    d: ca.SX = field(init=False, repr=False)
    p: ca.SX = field(init=False, repr=False)
    f_expr: ca.SX = field(init=False, repr=False)
    y_expr: ca.SX = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        if not _NAME_RE.match(self.name):
            raise ConfigurationError(f"system name {self.name!r} must be an identifier (letters, digits, _).")
        states = tuple(_as_signal(s, f"states[{i}]") for i, s in enumerate(self.states))
        inputs = tuple(_as_signal(s, f"inputs[{i}]") for i, s in enumerate(self.inputs))
        dists = tuple(_as_signal(s, f"disturbances[{i}]") for i, s in enumerate(self.disturbances))
        params = tuple(self.parameters)
        for i, prm in enumerate(params):
            if not isinstance(prm, Parameter):
                raise ConfigurationError(
                    f"parameters[{i}]: expected flatmpc.Parameter(symbol, value, unit), received "
                    f"{type(prm).__name__}. Wrap the symbol with its default value."
                )
        if not states:
            raise DimensionError("states: expected at least one state, received none.")
        if not inputs:
            raise DimensionError("inputs: expected at least one input, received none.")
        set_("states", states)
        set_("inputs", inputs)
        set_("disturbances", dists)
        set_("parameters", params)

        # Names: unique across every kind of symbol and quantity.
        seen: dict[str, str] = {}
        for kind, items in (("state", states), ("input", inputs), ("disturbance", dists), ("parameter", params)):
            for s in items:
                if s.name in seen:
                    raise NameClashError(
                        f"name {s.name!r} is used by a {seen[s.name]} and a {kind}; every symbol needs its "
                        "own name. Rename one of them."
                    )
                seen[s.name] = kind

        set_("x", ca.vertcat(*[s.symbol for s in states]))
        set_("u", ca.vertcat(*[s.symbol for s in inputs]))
        set_("d", ca.vertcat(*[s.symbol for s in dists]) if dists else ca.SX(0, 1))
        set_("p", ca.vertcat(*[s.symbol for s in params]) if params else ca.SX(0, 1))

        dyn = self.dynamics
        if isinstance(dyn, Mapping):
            missing = [s.name for s in states if s.name not in dyn]
            extra = [k for k in dyn if k not in {s.name for s in states}]
            if missing or extra:
                raise DimensionError(
                    f"dynamics: expected one expression per state {[s.name for s in states]}; "
                    f"missing {missing}, unknown {extra}."
                )
            dyn = [dyn[s.name] for s in states]
        f_expr = _vec(dyn, "dynamics")
        if f_expr.numel() != len(states):
            raise DimensionError(
                f"dynamics: expected {len(states)} expressions (one per state), received {f_expr.numel()}."
            )
        y_expr = _vec(self.flat_output, "flat_output")
        if y_expr.numel() != len(inputs):
            raise DimensionError(
                f"flat_output: a flat output needs as many components as inputs (ny == nu); expected "
                f"{len(inputs)}, received {y_expr.numel()}. Give one output expression per input."
            )
        allowed = ca.vertcat(self.x, self.u, self.d, self.p)
        self._check_free(f_expr, allowed, "dynamics")
        if ca.depends_on(y_expr, self.u):
            raise ConfigurationError(
                "flat_output: y must not depend on the inputs u (it is a function of x, d, p); received one that "
                f"uses the inputs {[str(s) for s in ca.symvar(y_expr) if ca.depends_on(s, self.u)]}. "
                "Remove the inputs from the flat output."
            )
        self._check_free(y_expr, ca.vertcat(self.x, self.d, self.p), "flat_output")
        _check_constants(f_expr, allowed, "dynamics", [f"d{s.name}/dt" for s in states])
        _check_constants(y_expr, allowed, "flat_output", [f"y[{i}]" for i in range(len(inputs))])
        set_("f_expr", f_expr)
        set_("y_expr", y_expr)

        names = tuple(self.output_names) if self.output_names is not None else tuple(
            f"y{i}" for i in range(len(inputs))
        )
        if len(names) != len(inputs):
            raise DimensionError(f"output_names: expected {len(inputs)} names, received {len(names)}.")
        for n in names:
            if not _NAME_RE.match(n):
                raise ConfigurationError(f"output name {n!r} must be an identifier.")
            if n in seen:
                raise NameClashError(f"output name {n!r} is already used by a {seen[n]}; rename the output.")
            seen[n] = "output"
        set_("output_names", names)

        quants = []
        for q in self.quantities:
            if not isinstance(q, Quantity):
                raise ConfigurationError(f"quantities: expected flatmpc.Quantity, received {type(q).__name__}.")
            if not _NAME_RE.match(q.name):
                raise ConfigurationError(f"quantity name {q.name!r} must be an identifier.")
            if q.name in seen:
                raise NameClashError(f"quantity name {q.name!r} is already used by a {seen[q.name]}; rename it.")
            seen[q.name] = "quantity"
            e = _vec([q.expression], f"quantity {q.name!r}")
            self._check_free(e, allowed, f"quantity {q.name!r}")
            quants.append(dataclasses.replace(q, expression=e))
        set_("quantities", tuple(quants))
        if self.sensors is not None:
            sens = self.sensors if isinstance(self.sensors, SensorSet) else SensorSet(tuple(self.sensors))
            sens.expressions(self)  # names resolve and expressions use declared symbols, at construction
            set_("sensors", sens)

    @staticmethod
    def _check_free(expr: ca.SX, allowed: ca.SX, where: str) -> None:
        free = ca.symvar(expr)
        allowed_ids = {s.__hash__() for s in ca.symvar(allowed)} if allowed.numel() else set()
        unknown = [str(s) for s in free if s.__hash__() not in allowed_ids]
        if unknown:
            raise ConfigurationError(
                f"{where}: depends on undeclared symbols {unknown}. Declare each as a state, input, "
                "disturbance or parameter."
            )

    # ----------------------------------------------------------------- sizes and names
    @property
    def nx(self) -> int:
        """Number of states."""
        return len(self.states)

    @property
    def nu(self) -> int:
        """Number of inputs (== number of flat outputs)."""
        return len(self.inputs)

    @property
    def nd(self) -> int:
        """Number of disturbances."""
        return len(self.disturbances)

    @property
    def n_p(self) -> int:
        """Number of parameters."""
        return len(self.parameters)

    @property
    def state_names(self) -> tuple[str, ...]:
        """State names, in order."""
        return tuple(s.name for s in self.states)

    @property
    def input_names(self) -> tuple[str, ...]:
        """Input names, in order."""
        return tuple(s.name for s in self.inputs)

    @property
    def disturbance_names(self) -> tuple[str, ...]:
        """Disturbance names, in order."""
        return tuple(s.name for s in self.disturbances)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Parameter names, in order."""
        return tuple(s.name for s in self.parameters)

    @property
    def quantity_names(self) -> tuple[str, ...]:
        """Performance quantity names, in order."""
        return tuple(q.name for q in self.quantities)

    @property
    def p_default(self) -> np.ndarray:
        """Default parameter vector, shape (np,)."""
        return np.array([prm.value for prm in self.parameters], dtype=float)

    def params(self, **overrides: float) -> np.ndarray:
        """Parameter vector with some defaults overridden by name.

        Raises
        ------
        UnknownOptionError
            A name is not a parameter of this system.
        """
        from flatmpc.errors import UnknownOptionError

        p = self.p_default.copy()
        names = self.parameter_names
        for k, v in overrides.items():
            if k not in names:
                raise UnknownOptionError("parameter", k, names)
            p[names.index(k)] = self.parameters[names.index(k)].check(v, "params:")
        return p

    def check_parameter_vector(self, p: np.ndarray, what: str = "value of") -> None:
        """Check every entry of a parameter vector of shape (n_p,) with :meth:`Parameter.check`.

        Raises
        ------
        ConfigurationError
            The first entry that is not finite or not admissible (the message names it).
        """
        for par, v in zip(self.parameters, np.asarray(p, dtype=float).reshape(-1), strict=True):
            par.check(float(v), what)

    def index(self, name: str) -> tuple[str, int]:
        """Kind (``"state"``, ``"input"``, ``"disturbance"``, ``"parameter"``) and index of a name."""
        from flatmpc.errors import UnknownOptionError

        for kind, names in (
            ("state", self.state_names),
            ("input", self.input_names),
            ("disturbance", self.disturbance_names),
            ("parameter", self.parameter_names),
        ):
            if name in names:
                return kind, names.index(name)
        raise UnknownOptionError(
            "signal", name, self.state_names + self.input_names + self.disturbance_names + self.parameter_names
        )

    def state_vector(self, values: Mapping[str, float] | Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        """A state vector from a mapping by name (missing names are 0) or an array of shape (nx,)."""
        from flatmpc.errors import UnknownOptionError

        x = np.zeros(self.nx)
        if values is None:
            return x
        if isinstance(values, Mapping):
            for k, v in values.items():
                if k not in self.state_names:
                    raise UnknownOptionError("state", k, self.state_names)
                x[self.state_names.index(k)] = float(v)
            return x
        arr = np.asarray(values, dtype=float).reshape(-1)
        if arr.shape != (self.nx,):
            raise DimensionError(f"state vector: expected shape ({self.nx},), received {np.shape(values)}.")
        return arr.copy()

    # ----------------------------------------------------------------- CasADi functions
    @cached_property
    def f(self) -> ca.Function:
        """``f(x, u, d, p) -> xdot``, the continuous dynamics."""
        return ca.Function(
            f"{self.name}_f", [self.x, self.u, self.d, self.p], [self.f_expr], ["x", "u", "d", "p"], ["xdot"]
        )

    @cached_property
    def h(self) -> ca.Function:
        """``h(x, d, p) -> y``, the candidate flat output."""
        return ca.Function(f"{self.name}_h", [self.x, self.d, self.p], [self.y_expr], ["x", "d", "p"], ["y"])

    @cached_property
    def quantities_function(self) -> ca.Function:
        """``quantities(x, u, d, p) -> q`` with q of shape (n_quantities,), in declaration order."""
        q = ca.vertcat(*[qq.expression for qq in self.quantities]) if self.quantities else ca.SX(0, 1)
        return ca.Function(
            f"{self.name}_quantities", [self.x, self.u, self.d, self.p], [q], ["x", "u", "d", "p"], ["q"]
        )

    def with_flat_output(self, flat_output: Sequence[ca.SX], output_names: Sequence[str] | None = None) -> FlatSystem:
        """The same system with another candidate flat output."""
        return FlatSystem(
            name=self.name,
            states=self.states,
            inputs=self.inputs,
            dynamics=[self.f_expr[i] for i in range(self.nx)],
            flat_output=flat_output,
            disturbances=self.disturbances,
            parameters=self.parameters,
            output_names=output_names,
            quantities=self.quantities,
            description=self.description,
            sensors=self.sensors,
        )

    def __repr__(self) -> str:
        return (
            f"FlatSystem({self.name!r}, states={list(self.state_names)}, inputs={list(self.input_names)}, "
            f"disturbances={list(self.disturbance_names)}, parameters={list(self.parameter_names)}, "
            f"outputs={list(self.output_names)})"
        )


def with_disturbances(
    system: FlatSystem,
    *,
    inputs: Sequence[str] | Mapping[str, tuple[float, float]] = (),
    states: Sequence[str] | Mapping[str, tuple[float, float]] = (),
) -> FlatSystem:
    """``system`` with unknown input or load disturbances added as new disturbance channels.

    For offset-free control on a model whose error has no disturbance channel of its own: the
    flatness maps of the returned system are derived with the new channels in dbar, an estimator
    (:mod:`flatmpc.estimation`, ``DisturbanceModel(kind="constant")``) estimates them, and every
    controller then cancels them through the maps it is built on.

    Parameters
    ----------
    system : FlatSystem
        The nominal system.
    inputs : sequence of input names, or mapping of input name to (low, high)
        For each, a disturbance ``<input>_offset`` [the input's unit] added to the input wherever
        it acts (the dynamics, the quantities and the sensors see ``u + offset``; the flat output
        does not depend on u). The range (for the maps' verification) defaults to the input's.
    states : sequence of state names, or mapping of state name to (low, high)
        For each, a disturbance ``<state>_load`` [state unit / s] added to that state's
        derivative (a generalized force divided by the inertia, a leak, a heat load). The range
        defaults to +-max |state range| per second.

    Returns
    -------
    FlatSystem
        Named ``<name>_dist``; the original disturbances first, then the input offsets in the
        order given, then the loads. Its disturbance profile needs the extra channels (zero for a
        plant without them: :class:`flatmpc.roads.ZeroDisturbance`, or ``pad_disturbance``).

    Raises
    ------
    UnknownOptionError
        A name is not an input / state of the system.
    ConfigurationError
        Nothing to add, or a name given twice.
    """
    from flatmpc.errors import UnknownOptionError

    def ranges(spec: Sequence[str] | Mapping[str, tuple[float, float]], valid: tuple[str, ...], kind: str,
               default: Mapping[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        items = dict(spec) if isinstance(spec, Mapping) else {str(n): None for n in spec}
        if not isinstance(spec, Mapping) and len(items) != len(list(spec)):
            raise ConfigurationError(f"with_disturbances: {kind} {list(spec)} names one twice; give each once.")
        out = {}
        for n, r in items.items():
            if n not in valid:
                raise UnknownOptionError(f"{kind} of {system.name!r}", n, valid)
            out[n] = default[n] if r is None else (float(r[0]), float(r[1]))
        return out

    in_r = ranges(inputs, system.input_names, "input", {s.name: s.range for s in system.inputs})
    st_r = ranges(states, system.state_names, "state",
                  {s.name: (-max(map(abs, s.range)), max(map(abs, s.range))) for s in system.states})
    if not in_r and not st_r:
        raise ConfigurationError("with_disturbances: nothing to add; name inputs=[...] and/or states=[...].")
    new: list[Signal] = []
    u_eff = []
    for i, s in enumerate(system.inputs):
        if s.name in in_r:
            sym = ca.SX.sym(f"{s.name}_offset")
            new.append(Signal(sym, s.unit, f"unknown offset added to {s.name}", in_r[s.name]))
            u_eff.append(system.u[i] + sym)
        else:
            u_eff.append(system.u[i])
    u_sub = ca.vertcat(*u_eff)
    f_expr = ca.substitute(system.f_expr, system.u, u_sub)
    rows = [f_expr[i] for i in range(system.nx)]
    for i, s in enumerate(system.states):
        if s.name in st_r:
            sym = ca.SX.sym(f"{s.name}_load")
            unit = f"{s.unit}/s" if s.unit else "1/s"
            new.append(Signal(sym, unit, f"unknown load on d{s.name}/dt", st_r[s.name]))
            rows[i] = rows[i] + sym
    quants = [dataclasses.replace(q, expression=ca.substitute(q.expression, system.u, u_sub))
              for q in system.quantities]
    sensors = None
    if system.sensors is not None:
        sset = system.sensors
        sensors = dataclasses.replace(sset, sensors=tuple(
            dataclasses.replace(s, expression=None if s.expression is None else
                                ca.substitute(s.expression, system.u, u_sub)) for s in sset.sensors))
    return FlatSystem(
        name=f"{system.name}_dist",
        states=system.states,
        inputs=system.inputs,
        dynamics=rows,
        flat_output=[system.y_expr[i] for i in range(system.nu)],
        disturbances=(*system.disturbances, *new),
        parameters=system.parameters,
        output_names=system.output_names,
        quantities=quants,
        description=f"{system.description or system.name} (with unknown "
        + ", ".join([*(f"{n} offset" for n in in_r), *(f"{n} load" for n in st_r)]) + ")",
        sensors=sensors,
    )
