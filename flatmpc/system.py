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

The named scalars (:class:`Signal`, :class:`Parameter`, :class:`Quantity`, ``check_limit_pair``)
live in :mod:`flatmpc.signals`, the checks on symbols and expressions in :mod:`flatmpc.symbols`,
:func:`with_disturbances` in :mod:`flatmpc.disturbance_channels`; all are importable from here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from flatmpc.disturbance_channels import with_disturbances
from flatmpc.errors import ConfigurationError, DimensionError, NameClashError
from flatmpc.sensors import Sensor, SensorSet
from flatmpc.signals import Parameter, Quantity, Signal, SignalLike, _as_signal, check_limit_pair
from flatmpc.symbols import _NAME_RE, _check_constants, _check_free, _vec

__all__ = ["FlatSystem", "Parameter", "Quantity", "Signal", "check_limit_pair", "with_disturbances"]


def _article(noun: str) -> str:
    """``"an"`` before a vowel, else ``"a"`` (in messages)."""
    return "an" if noun[:1].lower() in "aeiou" else "a"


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
                raise NameClashError(f"output name {n!r} is already used by {_article(seen[n])} {seen[n]}; "
                                     "rename the output.")
            seen[n] = "output"
        set_("output_names", names)

        quants = []
        for q in self.quantities:
            if not isinstance(q, Quantity):
                raise ConfigurationError(f"quantities: expected flatmpc.Quantity, received {type(q).__name__}.")
            if not _NAME_RE.match(q.name):
                raise ConfigurationError(f"quantity name {q.name!r} must be an identifier.")
            if q.name in seen:
                raise NameClashError(f"quantity name {q.name!r} is already used by {_article(seen[q.name])} "
                                     f"{seen[q.name]}; rename it.")
            seen[q.name] = "quantity"
            e = _vec([q.expression], f"quantity {q.name!r}")
            self._check_free(e, allowed, f"quantity {q.name!r}")
            quants.append(dataclasses.replace(q, expression=e))
        set_("quantities", tuple(quants))
        if self.sensors is not None:
            sens = self.sensors if isinstance(self.sensors, SensorSet) else SensorSet(tuple(self.sensors))
            sens.expressions(self)  # names resolve and expressions use declared symbols, at construction
            set_("sensors", sens)

    _check_free = staticmethod(_check_free)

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
