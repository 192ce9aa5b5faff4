"""A model's default closed-loop scenario: sample time, horizon, weights, road, initial state.

Each model file in ``models/`` may define ``scenario() -> Scenario``; the CLI (``simulate``,
``compare``, ``bench``, ``reproduce``) and the controller registry build every controller from
it, so that all controllers of one comparison share the same optimal-control problem.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from flatmpc.flatness.maps import FlatnessMaps
    from flatmpc.roads.base import Disturbance
    from flatmpc.system import FlatSystem

import numpy as np

from flatmpc.errors import ConfigurationError
from flatmpc.limits import Limits, frozen_map
from flatmpc.uncertainty import MeasurementModel, parse_plant_parameters

__all__ = ["CostWeights", "InitialState", "Limits", "Scenario"]

InitialState = Literal["given", "flat_origin"]
_INITIAL = ("given", "flat_origin")
_HOLDS = ("zoh", "inner_loop")


def _positive_number(value: object) -> bool:
    """True for a real, finite number > 0 (not a bool, None or a string)."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool) and bool(
        np.isfinite(value) and value > 0
    )


@dataclass(frozen=True)
class CostWeights:
    """Stage cost ``x' Q x + v' R v + q' W q`` shared by MPC-DF, NMPC and the closed-loop cost J.

    Parameters
    ----------
    Q : mapping of state name to weight
        Diagonal weights on the physical states [1/unit^2]; states not named get 0.
    R : float or sequence of float
        Weight(s) on the auxiliary input v [1/unit(v)^2]; a scalar applies to every v_i.
    terminal : mapping of state name to weight, optional
        Extra diagonal weight on the last predicted state (None: no terminal weight).
    quantities : mapping of quantity name to weight
        Diagonal weights W on the system's named performance quantities
        (:attr:`flatmpc.system.FlatSystem.quantity_names`, e.g. ``chassis_acceleration``)
        [1/unit(q)^2], evaluated at each stage's (x_k, u_k, d_k), k = 0 .. Np-1; quantities not
        named get 0. The names are checked against the system where the matrices are built
        (:meth:`quantity_vector`), since the weights do not know the system.
    """

    Q: Mapping[str, float]
    R: float | Sequence[float]
    terminal: Mapping[str, float] | None = None
    quantities: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "Q", frozen_map(self.Q))
        object.__setattr__(self, "quantities", frozen_map(self.quantities))
        if self.terminal is not None:
            object.__setattr__(self, "terminal", frozen_map(self.terminal))
        r = np.atleast_1d(np.asarray(self.R, dtype=float))
        if np.any(~np.isfinite(r)) or np.any(r <= 0):
            raise ConfigurationError(f"CostWeights.R must be finite and > 0, received {self.R}.")
        weights = list(self.Q.items()) + list((self.terminal or {}).items()) + list(self.quantities.items())
        for k, w in weights:
            if not isinstance(w, (int, float, np.floating, np.integer)) or not np.isfinite(w) or w < 0:
                raise ConfigurationError(f"CostWeights: weight of {k!r} must be finite and >= 0, received {w!r}.")

    def quantity_vector(self, quantity_names: Sequence[str]) -> np.ndarray:
        """The quantity weights as an array of shape (n_quantities,) in the order of ``quantity_names``.

        Raises
        ------
        UnknownOptionError
            A weighted quantity is not one of ``quantity_names`` (the message lists them).
        """
        from flatmpc.errors import UnknownOptionError

        names = list(quantity_names)
        w = np.zeros(len(names))
        for k, val in self.quantities.items():
            if k not in names:
                raise UnknownOptionError("quantity in CostWeights.quantities", k, names)
            w[names.index(k)] = float(val)
        return w

    def Q_matrix(self, state_names: Sequence[str]) -> np.ndarray:
        """Diagonal Q as an (nx, nx) array in the order of ``state_names``."""
        return self._diag(self.Q, state_names, "Q")

    def terminal_matrix(self, state_names: Sequence[str]) -> np.ndarray:
        """Diagonal terminal weight as an (nx, nx) array (zeros when there is none)."""
        return self._diag(self.terminal or {}, state_names, "terminal")

    def R_matrix(self, nu: int) -> np.ndarray:
        """R as a (nu, nu) diagonal array."""
        r = np.atleast_1d(np.asarray(self.R, dtype=float))
        if r.size == 1:
            r = np.full(nu, float(r[0]))
        if r.size != nu:
            raise ConfigurationError(f"CostWeights.R: expected 1 or {nu} weights, received {r.size}.")
        return np.diag(r)

    @staticmethod
    def _diag(weights: Mapping[str, float], state_names: Sequence[str], what: str) -> np.ndarray:
        from flatmpc.errors import UnknownOptionError

        q = np.zeros(len(state_names))
        for k, w in weights.items():
            if k not in state_names:
                raise UnknownOptionError(f"state in CostWeights.{what}", k, list(state_names))
            q[list(state_names).index(k)] = float(w)
        return np.diag(q)


@dataclass(frozen=True)
class Scenario:
    """Default closed-loop experiment of a model.

    Parameters
    ----------
    cost : CostWeights
        Shared stage cost.
    v_bounds : tuple of float or sequence of tuples
        ``(v_min, v_max)`` on every auxiliary input, or one pair per input.
    Ts : float
        Control sample time [s].
    duration : float
        Simulated time [s].
    Np : int
        Prediction horizon [steps].
    x0 : mapping of state name to value
        Initial state (missing states are 0).
    road : str, Disturbance or None
        Name of the disturbance profile in :mod:`flatmpc.roads`, or a Disturbance object (e.g.
        ``Bump(height=0.08, speed=25.0)``); None: d = 0.
    dfff_bandwidth : float
        Repeated closed-loop pole magnitude of DF-FF [rad/s].
    controller_options : mapping of controller name to mapping
        Per-controller option overrides (e.g. ``{"skyhook": {"c_sky": 2500.0}}``).
    plant_parameters : mapping of parameter name to value or dispersion
        The plant's own parameters (plant != model; the controllers keep the nominal model):
        a number (absolute value) or ``("uniform", lo, hi)`` / ``("normal", mean, std)`` factors
        of the nominal value, sampled per run seed (:mod:`flatmpc.uncertainty`).
    measurement : MeasurementModel or None
        Sensor noise on the measured states and dbar, and a delay in samples (None: exact).
    initial_state : {"given", "flat_origin"}
        ``"given"``: start at ``x0``. ``"flat_origin"``: start at the state whose flat
        coordinates are zero for the disturbance at t = 0, ``x0 = from_flat(0, dbar(0))`` (for
        the quarter car: the wheel already rolling with the road, as a car that has been on the
        road before t = 0); ``x0`` must then be empty.
    input_hold : {"zoh", "inner_loop"}
        Default way the simulated plant receives the controller's output (see
        :class:`~flatmpc.simulation.SimulationOptions`); commands may override it.
    limits : mapping of name to (low, high)
        Physical limits by state, input or quantity name [their units], overriding the limits
        declared on the system's ``Signal``/``Quantity`` (:meth:`resolve_limits`); one side may
        be infinite. Inputs are hard constraints of every constrained controller (and the
        saturation of the others), states and quantities soft constraints with the exact
        penalty ``soft_penalty``.
    soft_penalty : (float, float)
        ``(l1, l2)`` of the soft-constraint penalty ``l1 * e + l2 * e^2`` per stage [cost units],
        with e the excess over the limit divided by the limit's width (hi - lo, or the finite
        side's magnitude); l1 makes the penalty exact (no violation when the hard problem is
        feasible and l1 exceeds its multiplier), l2 keeps the QP strictly convex.
    description : str
        One line about where the numbers come from.
    reference : Reference or None
        What the controllers track (:mod:`flatmpc.references`: a ``Setpoint`` or a planned
        ``FlatTrajectory``); None regulates the flat outputs to the origin. ``exp.run(name,
        reference=...)`` overrides it per run.
    estimator : {"ekf", "ukf"}, EstimatorOptions or None
        An estimator between the sensors and every controller (:mod:`flatmpc.estimation`); None:
        the controllers read the plant's state and road.
    sensors : SensorSet, sequence of sensor names, mapping of name to density (or None), or None
        The sensors the estimator reads: a set, or a choice among the model's declared ones
        (``{"chassis_acceleration": 2e-3}`` with another density); None: all the model declares.
    sensor_rate : float or None
        The sensors' sample rate [Hz] (None: the set's, else the control rate).
    """

    cost: CostWeights
    v_bounds: tuple[float, float] | Sequence[tuple[float, float]] = (-np.inf, np.inf)
    Ts: float = 0.005
    duration: float = 5.0
    Np: int = 5
    x0: Mapping[str, float] = field(default_factory=dict)
    road: str | Disturbance | None = None
    dfff_bandwidth: float = 20.0
    controller_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    plant_parameters: Mapping[str, Any] = field(default_factory=dict)
    measurement: MeasurementModel | None = None
    initial_state: InitialState = "given"
    input_hold: Literal["zoh", "inner_loop"] = "zoh"
    description: str = ""
    reference: Any = None
    limits: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    soft_penalty: tuple[float, float] = (1e4, 1e6)
    estimator: Any = None
    sensors: Any = None
    sensor_rate: float | None = None

    def __post_init__(self) -> None:
        from flatmpc.errors import UnknownOptionError
        from flatmpc.system import check_limit_pair

        if not isinstance(self.limits, Mapping):
            raise ConfigurationError(
                f"Scenario.limits: expected a mapping name -> (low, high), received {type(self.limits).__name__}. "
                "Give e.g. {'FA': (-1500.0, 1500.0)}."
            )
        lim = {}
        for k, v in self.limits.items():
            lim[str(k)] = check_limit_pair(v, f"Scenario.limits[{k!r}]")
        object.__setattr__(self, "limits", frozen_map(lim))
        try:
            l1, l2 = (float(v) for v in self.soft_penalty)
        except (TypeError, ValueError):
            raise ConfigurationError(
                f"Scenario.soft_penalty: expected a pair (l1, l2) of numbers, received {self.soft_penalty!r}."
            ) from None
        if not (np.isfinite(l1) and np.isfinite(l2) and l1 > 0 and l2 > 0):
            raise ConfigurationError(f"Scenario.soft_penalty: need finite l1, l2 > 0, received {self.soft_penalty!r}.")
        object.__setattr__(self, "soft_penalty", (l1, l2))

        if self.reference is not None and not callable(getattr(self.reference, "bind", None)):
            raise ConfigurationError(
                f"Scenario.reference: expected a reference (flatmpc.references.Setpoint or a FlatTrajectory) or "
                f"None, received {type(self.reference).__name__}. Wrap values as Setpoint({{'y': value}})."
            )

        if self.initial_state not in _INITIAL:
            raise UnknownOptionError("Scenario.initial_state", str(self.initial_state), _INITIAL)
        if self.input_hold not in _HOLDS:
            raise UnknownOptionError("Scenario.input_hold", str(self.input_hold), _HOLDS)
        if self.initial_state == "flat_origin" and self.x0:
            raise ConfigurationError(
                "Scenario: initial_state='flat_origin' computes x0 from the flat output; received x0 = "
                f"{dict(self.x0)} as well. Give one of the two."
            )
        for name, unit in (("Ts", "s"), ("duration", "s"), ("dfff_bandwidth", "rad/s")):
            if not _positive_number(getattr(self, name)):
                raise ConfigurationError(
                    f"Scenario.{name} must be a finite number > 0 [{unit}], received {getattr(self, name)!r}."
                )
        if not _positive_number(self.Np) or int(self.Np) != self.Np:
            raise ConfigurationError(f"Scenario.Np must be a positive integer, received {self.Np!r}.")
        object.__setattr__(self, "x0", frozen_map(self.x0))
        object.__setattr__(
            self, "controller_options", frozen_map({k: frozen_map(v) for k, v in self.controller_options.items()})
        )
        object.__setattr__(self, "plant_parameters", parse_plant_parameters(self.plant_parameters))
        if self.estimator is not None:
            from flatmpc.estimation.options import as_options

            as_options(self.estimator)  # an unknown kind or a wrong type fails here
        if self.sensors is not None and not isinstance(self.sensors, (str, bytes)):
            from flatmpc.sensors import SensorSet

            if not isinstance(self.sensors, (SensorSet, Mapping, Sequence)):
                raise ConfigurationError(
                    f"Scenario.sensors: expected a SensorSet, sensor names or a mapping name -> density, received "
                    f"{type(self.sensors).__name__}."
                )
            if isinstance(self.sensors, Mapping):
                object.__setattr__(self, "sensors", frozen_map(self.sensors))
            elif not isinstance(self.sensors, SensorSet):
                object.__setattr__(self, "sensors", tuple(str(n) for n in self.sensors))
        elif self.sensors is not None:
            object.__setattr__(self, "sensors", (str(self.sensors),))
        if self.sensor_rate is not None and not _positive_number(self.sensor_rate):
            raise ConfigurationError(f"Scenario.sensor_rate must be a finite rate > 0 [Hz], received "
                                     f"{self.sensor_rate!r}.")
        if self.measurement is not None and not isinstance(self.measurement, MeasurementModel):
            raise ConfigurationError(
                f"Scenario.measurement: expected a flatmpc.uncertainty.MeasurementModel or None, received "
                f"{type(self.measurement).__name__}."
            )

    def resolve_sensors(self, system: FlatSystem) -> Any:
        """The SensorSet the scenario's estimator reads on ``system`` (None without an estimator).

        Raises
        ------
        ConfigurationError
            An estimator but no sensors (none declared by the model, none given).
        UnknownOptionError
            A chosen sensor the model does not declare.
        """
        if self.estimator is None:
            return None
        from flatmpc.sensors import SensorSet, resolve_sensors

        if isinstance(self.sensors, SensorSet):
            sens = self.sensors
        else:
            sens = resolve_sensors(system, None, "Scenario.estimator")
            if self.sensors is not None:
                sens = sens.select(self.sensors)
        sens.expressions(system)  # names and expressions resolve on this system
        return sens.with_rate(self.sensor_rate) if self.sensor_rate is not None else sens

    def resolve_limits(
        self, system: FlatSystem, overrides: Mapping[str, tuple[float, float]] | None = None
    ) -> Limits:
        """The system's limits: the signals' and quantities' own, then ``limits``, then ``overrides``.

        Parameters
        ----------
        system : FlatSystem
            The system the names refer to.
        overrides : mapping of name to (low, high), optional
            Last word (e.g. the command line's ``--limit``).

        Raises
        ------
        UnknownOptionError
            A name is not a state, input or quantity of the system (the message lists them).
        ConfigurationError
            A pair is invalid (NaN, low >= high, not two numbers).
        """
        return Limits.resolve(system, self.limits, overrides, self.soft_penalty)

    def v_bounds_array(self, nu: int) -> tuple[np.ndarray, np.ndarray]:
        """``(v_min, v_max)`` as arrays of shape (nu,)."""
        b = np.asarray(self.v_bounds, dtype=float)
        if b.shape == (2,):
            b = np.tile(b, (nu, 1))
        if b.shape != (nu, 2):
            raise ConfigurationError(f"Scenario.v_bounds: expected (2,) or ({nu}, 2), received shape {b.shape}.")
        if np.any(b[:, 0] >= b[:, 1]):
            raise ConfigurationError(f"Scenario.v_bounds: need v_min < v_max, received {b.tolist()}.")
        return b[:, 0].copy(), b[:, 1].copy()

    def initial_state_vector(
        self,
        system: FlatSystem,
        maps: FlatnessMaps | None,
        disturbance: Disturbance | None,
        p: np.ndarray | None = None,
    ) -> np.ndarray:
        """The initial state x0, shape (nx,), resolved for ``initial_state``.

        Raises
        ------
        ConfigurationError
            ``initial_state="flat_origin"`` without flatness maps.
        """
        if self.initial_state == "given":
            return system.state_vector(self.x0)
        if maps is None:
            raise ConfigurationError(
                "Scenario.initial_state='flat_origin' needs the flatness maps; pass maps=derive_flatness(system)."
            )
        orders = maps.n_dbar_orders
        if system.nd and orders:
            if disturbance is None:
                d_orders = np.zeros((orders, system.nd))
            else:
                d_orders = np.asarray(disturbance.evaluate(np.array([0.0]), max(orders - 1, 0)))[0, :orders, :]
            dbar0 = d_orders.reshape(-1)
        else:
            dbar0 = np.zeros(maps.n_dbar)
        pv = system.p_default if p is None else np.asarray(p, dtype=float)
        return maps.evaluate_state(np.zeros(system.nx), dbar0, pv)  # FlatnessDomainError where no state has z = 0
