"""Options of the closed-loop simulator.

Call contract
-------------
``SimulationOptions(...)`` is a frozen dataclass validated in its constructor; the simulator
resolves the state-dependent parts (the divergence limit per state) against the system with
:meth:`SimulationOptions.state_limits`.

=========================  ==================================================================
option                     meaning
=========================  ==================================================================
substeps                   RK4 substeps per control step (``integrator="rk4"``)
integrator                 ``"rk4"``: the shared fixed-step RK4 (:mod:`.integrator`), d at the
                           exact stage times; ``"cvodes"``: CasADi's adaptive CVODES with d
                           inside the step given by a Hermite polynomial through d, d', d''
                           at both ends of the step (exact for polynomials of degree 5)
input_hold                 ``"zoh"``: u from the controller held over [t_k, t_k + Ts), as a
                           digital controller does; ``"inner_loop"``: v from the controller
                           held and ``u = input_map(x(t), v_k, dbar(t))`` evaluated at every
                           integration stage (a continuous linearizing inner loop, as a
                           Simulink block would do); needs ``maps`` and a flat controller
                           (``flat_input_hold``). Measured on the paper's quarter car
                           (``flatmpc reproduce``): the published DF-FF/MPC-DF numbers fit
                           ``"inner_loop"`` (wheel acceleration 1.387/0.792 m/s^2 against the
                           paper's 1.387/0.790); with ``"zoh"`` MPC-DF's chassis peak is 0.13 m
maps                       flatness maps used by ``"inner_loop"``
divergence_limit           bound on |x_i| beyond which the loop is declared divergent
keep_going_on_divergence   record divergence as an event instead of raising
rtol, atol                 CVODES relative / absolute tolerances
fast_mode                  evaluation path of the compiled plant step (see FastFunction)
disturbance_derivatives    what the controller sees as d', d'', ...: ``"analytic"`` (the
                           profile's exact derivatives) or ``"backward_difference"`` (Euler
                           differences of the sampled d, as the paper's zrd and zr2d, eqs.
                           12 and 15); the plant always feels the true d
measurement                sensor noise and delay between plant and controller
                           (:class:`~flatmpc.uncertainty.MeasurementModel`); None: the
                           controller sees the plant's exact state and d
estimator                  ``"ekf"``, ``"ukf"`` or :class:`~flatmpc.estimation.EstimatorOptions`:
                           the controller receives the estimate of x, dbar and the preview
                           from the sensors' measurements instead of the plant's (None: no
                           estimator, the default)
sensors                    the :class:`~flatmpc.sensors.SensorSet` the estimator reads (None:
                           the system's declared sensors)
=========================  ==================================================================
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np

from flatmpc.compiled.fast import FastMode
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.estimation.options import ESTIMATOR_KINDS, EstimatorOptions
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.sensors import SensorSet
from flatmpc.system import FlatSystem
from flatmpc.uncertainty import MeasurementModel

__all__ = ["DEFAULT_LIMIT_FACTOR", "DerivativeSource", "InputHold", "IntegratorName", "SimulationOptions"]

IntegratorName = Literal["rk4", "cvodes"]
DerivativeSource = Literal["analytic", "backward_difference"]
_DERIVATIVES = ("analytic", "backward_difference")
InputHold = Literal["zoh", "inner_loop"]
_INTEGRATORS = ("rk4", "cvodes")
_HOLDS = ("zoh", "inner_loop")
_FAST_MODES = ("auto", "buffer", "compiled")

DEFAULT_LIMIT_FACTOR = 10.0
"""Default divergence limit: this many times the largest magnitude of each state's declared
``Signal.range`` (1.5 m and 10 m/s for the quarter car's chassis): ten times the box in which the
maps are verified is far outside any operating region, and a run that gets there has run away."""


@dataclass(frozen=True, eq=False)
class SimulationOptions:
    """How :func:`~flatmpc.simulation.simulate` integrates the plant and applies the input.

    Parameters
    ----------
    substeps : int
        RK4 substeps per control step (h = Ts / substeps). Default 4 (1.25 ms at Ts = 5 ms,
        |lambda| h ~ 0.1 for the quarter car's 80 rad/s wheel mode).
    integrator : {"rk4", "cvodes"}
        Fixed-step RK4 compiled into one CasADi Function, or adaptive CVODES (see the module
        docstring for how the disturbance enters inside the step).
    input_hold : {"zoh", "inner_loop"}
        Zero-order hold of u, or an inner linearizing loop with v held (module docstring).
    maps : FlatnessMaps or None
        Flatness maps of the simulated system; required by ``input_hold="inner_loop"``.
    divergence_limit : float, sequence of float, mapping of state name to float, or None
        Bound on |x_i| (in the state's unit). A scalar applies to every state, a sequence gives
        one bound per state, a mapping bounds the named states only (others unbounded). None:
        ``DEFAULT_LIMIT_FACTOR`` times the largest magnitude of each state's declared range.
        Non-finite states or inputs always count as divergence.
    keep_going_on_divergence : bool
        False (default): raise :class:`~flatmpc.errors.DivergenceError`. True: a state beyond
        the limit is recorded once as a ``"divergence"`` event and the run continues; a
        non-finite input or state ends the run early and the truncated result is returned
        (``metadata["diverged"] = True``) instead of raising.
    rtol, atol : float
        CVODES tolerances (``integrator="cvodes"`` only).
    fast_mode : {"auto", "buffer", "compiled"}
        Evaluation path of the plant step (:class:`~flatmpc.compiled.fast.FastFunction`).
    input_limits : (sequence of float, sequence of float), optional
        ``(u_min, u_max)`` per input [unit(u)]: the inner loop (``input_hold="inner_loop"``)
        saturates the input it applies inside the step at them, as the actuator would (a NaN
        stays NaN and counts as divergence). None: no saturation.
    disturbance_derivatives : {"analytic", "backward_difference"}
        Derivatives of d handed to the controller in dbar and preview: exact, or backward
        differences of the samples, d'(k) = (d(k) - d(k-1))/Ts and
        d''(k) = (d(k) - 2 d(k-1) + d(k-2))/Ts^2 (higher orders likewise), with the profile
        evaluated before t = 0 for the first samples. The log (``SimulationResult.d``) and the
        plant keep the true values.
    measurement : MeasurementModel or None
        Noise on the measured states and on dbar (and its preview), and a delay in samples:
        what ``controller.step`` receives; the plant, the log's ``x`` and ``d`` stay the truth
        and the measured state goes to ``metadata["x_measured"]``. None: exact measurements.
    estimator : {"ekf", "ukf"}, EstimatorOptions or None
        An estimator between the sensors and the controller (:mod:`flatmpc.estimation`): the
        controller's x, dbar and preview are then the estimate from ``sensors``' noisy
        measurements, the result keeps the estimate and its covariance (``result.estimate``) and
        the estimator's own time per step. None (default): no estimator. Not combined with
        ``measurement`` (the sensors carry the noise).
    sensors : SensorSet or None
        What the estimator reads (None: the system's declared ``sensors``); refused without an
        estimator (nothing would read it).

    Raises
    ------
    ConfigurationError
        A value is out of range or ``inner_loop`` is asked for without maps.
    UnknownOptionError
        ``integrator``, ``input_hold`` or ``fast_mode`` is not a valid choice.
    """

    substeps: int = 4
    integrator: IntegratorName = "rk4"
    input_hold: InputHold = "zoh"
    maps: FlatnessMaps | None = None
    divergence_limit: float | Sequence[float] | Mapping[str, float] | None = None
    keep_going_on_divergence: bool = False
    rtol: float = 1e-8
    atol: float = 1e-10
    fast_mode: FastMode = "auto"
    input_limits: tuple[Sequence[float], Sequence[float]] | None = None
    disturbance_derivatives: DerivativeSource = "analytic"
    measurement: MeasurementModel | None = None
    estimator: str | EstimatorOptions | None = None
    sensors: SensorSet | None = None

    def __post_init__(self) -> None:
        if self.estimator is not None:
            if isinstance(self.estimator, str):
                if self.estimator not in ESTIMATOR_KINDS:
                    raise UnknownOptionError("estimator", self.estimator, ESTIMATOR_KINDS)
            elif not (isinstance(self.estimator, EstimatorOptions) or callable(getattr(self.estimator, "step", None))):
                raise ConfigurationError(
                    f"SimulationOptions.estimator: expected {', '.join(map(repr, ESTIMATOR_KINDS))}, EstimatorOptions, "
                    "a "
                    f"built estimator or None, received {type(self.estimator).__name__}."
                )
            if self.measurement is not None:
                raise ConfigurationError(
                    "SimulationOptions: an estimator reads the sensors (their noise is declared on them); measurement= "
                    "puts noise on the plant's state the controller reads directly. Give one of the two."
                )
        if self.sensors is not None:
            if not isinstance(self.sensors, SensorSet):
                raise ConfigurationError(f"SimulationOptions.sensors: expected a flatmpc.sensors.SensorSet or None, "
                                         f"received {type(self.sensors).__name__}.")
            if self.estimator is None:
                raise ConfigurationError(
                    "SimulationOptions.sensors: the sensors are read by an estimator, but estimator=None (the "
                    "controller "
                    "reads the plant's state). Give estimator='ekf' (or 'ukf') too, or leave sensors out."
                )
        if self.input_limits is not None:
            try:
                lo, hi = (tuple(float(v) for v in np.atleast_1d(b)) for b in self.input_limits)
            except (TypeError, ValueError):
                raise ConfigurationError(
                    "SimulationOptions.input_limits: expected (u_min, u_max) sequences, received "
                    f"{self.input_limits!r}."
                ) from None
            if len(lo) != len(hi) or np.any(np.isnan(lo + hi)) or np.any(np.array(lo) >= np.array(hi)):
                raise ConfigurationError(
                    f"SimulationOptions.input_limits: need u_min < u_max per input, received {lo} and {hi}."
                )
            object.__setattr__(self, "input_limits", (lo, hi))
        if self.measurement is not None and not isinstance(self.measurement, MeasurementModel):
            raise ConfigurationError(
                f"SimulationOptions.measurement: expected a flatmpc.uncertainty.MeasurementModel or None, received "
                f"{type(self.measurement).__name__}."
            )
        if isinstance(self.substeps, bool) or int(self.substeps) != self.substeps or self.substeps < 1:
            raise ConfigurationError(
                f"SimulationOptions.substeps: expected a positive integer, received {self.substeps!r}. "
                "Give e.g. substeps=4."
            )
        object.__setattr__(self, "substeps", int(self.substeps))
        if self.integrator not in _INTEGRATORS:
            raise UnknownOptionError("integrator", str(self.integrator), _INTEGRATORS)
        if self.input_hold not in _HOLDS:
            raise UnknownOptionError("input hold", str(self.input_hold), _HOLDS)
        if self.fast_mode not in _FAST_MODES:
            raise UnknownOptionError("FastFunction mode", str(self.fast_mode), _FAST_MODES)
        if self.disturbance_derivatives not in _DERIVATIVES:
            raise UnknownOptionError("disturbance derivative source", str(self.disturbance_derivatives), _DERIVATIVES)
        if self.integrator == "cvodes" and self.fast_mode == "compiled":
            raise ConfigurationError(
                "SimulationOptions: CasADi's CVODES integrator cannot be generated to C, so fast_mode='compiled' "
                "is not possible with integrator='cvodes'; use fast_mode='auto' or 'buffer'."
            )
        if self.maps is not None and not isinstance(self.maps, FlatnessMaps):
            raise ConfigurationError(
                f"SimulationOptions.maps: expected FlatnessMaps or None, received {type(self.maps).__name__}. "
                "Pass the result of flatmpc.flatness.derive_flatness(system)."
            )
        if self.input_hold == "inner_loop" and self.maps is None:
            raise ConfigurationError(
                "SimulationOptions: input_hold='inner_loop' evaluates the flatness input map inside the "
                "step and needs maps; received maps=None. Pass maps=derive_flatness(system)."
            )
        if not isinstance(self.keep_going_on_divergence, bool):
            raise ConfigurationError(
                "SimulationOptions.keep_going_on_divergence: expected a bool, received "
                f"{self.keep_going_on_divergence!r}."
            )
        for name in ("rtol", "atol"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and np.isfinite(val) and val > 0):
                raise ConfigurationError(f"SimulationOptions.{name}: expected a finite value > 0, received {val!r}.")
        lim = self.divergence_limit
        if lim is None:
            return
        if isinstance(lim, Mapping):
            items = dict(lim)
            for k, val in items.items():
                _check_limit(val, f"divergence_limit[{k!r}]")
            object.__setattr__(self, "divergence_limit", MappingProxyType(items))
        elif np.ndim(lim) == 0:
            _check_limit(lim, "divergence_limit")
            object.__setattr__(self, "divergence_limit", float(lim))  # type: ignore[arg-type]
        else:
            vals = tuple(float(v) for v in np.asarray(lim, dtype=float).reshape(-1))
            for i, val in enumerate(vals):
                _check_limit(val, f"divergence_limit[{i}]")
            object.__setattr__(self, "divergence_limit", vals)

    def state_limits(self, system: FlatSystem) -> np.ndarray:
        """The divergence bound on |x_i| for each state of ``system``, shape (nx,) (inf: none).

        Raises
        ------
        UnknownOptionError
            A mapping names a state the system does not have.
        DimensionError
            A sequence does not have one bound per state.
        """
        lim = self.divergence_limit
        if lim is None:
            return np.array([DEFAULT_LIMIT_FACTOR * max(abs(s.range[0]), abs(s.range[1])) for s in system.states])
        if isinstance(lim, Mapping):
            out = np.full(system.nx, np.inf)
            for k, val in lim.items():
                if k not in system.state_names:
                    raise UnknownOptionError("state in divergence_limit", k, system.state_names)
                out[system.state_names.index(k)] = float(val)
            return out
        if isinstance(lim, float):
            return np.full(system.nx, lim)
        arr = np.asarray(lim, dtype=float)
        if arr.shape != (system.nx,):
            raise DimensionError(
                f"SimulationOptions.divergence_limit: expected one bound per state ({system.nx}: "
                f"{', '.join(system.state_names)}), received {arr.size}. Give a scalar or a mapping by name."
            )
        return arr


def _check_limit(val: object, where: str) -> None:
    try:
        f = float(val)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigurationError(f"SimulationOptions.{where}: expected a number > 0, received {val!r}.") from None
    if not f > 0:
        raise ConfigurationError(
            f"SimulationOptions.{where}: expected a bound > 0 (np.inf for none), received {val!r}."
        )
