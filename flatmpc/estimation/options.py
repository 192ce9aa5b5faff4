"""Options of the estimators: the augmented disturbance model and the tuning.

Call contract
-------------
``EstimatorOptions(kind="ekf", disturbances={...}, process_std=..., initial_std=...)`` is a
frozen dataclass validated in its constructor; names (disturbances, states) are checked against
the system where the estimator is built (:func:`flatmpc.estimation.make_estimator`).

Disturbance model, per disturbance channel d_i of the system (:class:`DisturbanceModel`):

``"chain"``
    d_i and its derivatives ``c = [d, d', ..., d^(q-1)]`` are states, ``c_j' = c_(j+1)``, and the
    top one is driven by white noise of intensity ``intensity`` (``d^(q) = w``), optionally with
    its q poles moved from 0 to ``-leak`` [rad/s] (``c_(q-1)' = -sum_j a_j c_j + w`` with
    ``(s + leak)^q = s^q + a_(q-1) s^(q-1) + ... + a_0``, a stationary process; the lower
    entries stay exact derivatives of d). What MPC-DF needs of the road (zr, zr', zr'') is read
    from it. Default q: the controller's ``n_dbar_orders`` (3 for the quarter car).
``"constant"``
    A constant of unknown value (a random walk of intensity ``intensity``, d' = w); its derivatives
    in dbar are zero. The offset-free disturbance (:func:`flatmpc.system.with_disturbances`).

Tuning from the declared noise: the measurement covariance R is ``diag(sigma^2)`` of the sensor
set (:meth:`flatmpc.sensors.SensorSet.noise_std`, floored at ``noise_floor`` times the sensor's
scale); the chain's default intensity follows from the disturbance's declared range r and the
``bandwidth`` f [Hz] of the signals it must follow: the top entry's increments over 1/omega
(omega = 2 pi f) have the std ``r omega^(q-1)``, so ``intensity = r^2 omega^(2q-1)``
[unit^2/s^(2q-1)]; a constant's default ``intensity`` is ``(r/10)^2 / 1 s``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError

__all__ = [
    "DEFAULT_BANDWIDTH",
    "RATE_BANDWIDTH_SHARE",
    "DisturbanceKind",
    "DisturbanceModel",
    "EstimatorKind",
    "EstimatorOptions",
    "default_bandwidth",
]

EstimatorKind = Literal["ekf", "ukf"]
ESTIMATOR_KINDS: tuple[str, ...] = ("ekf", "ukf")
DisturbanceKind = Literal["chain", "constant"]
_DIST_KINDS = ("chain", "constant")
DEFAULT_BANDWIDTH = 10.0
"""Default bandwidth [Hz] of a disturbance chain (module docstring): a consistent filter on the quarter car's roads
(a 3 m bump at 25 m/s lasts 0.12 s: every entry within 3 sigma on >= 99 % of the samples). Measured on highway_bump
over dispersed plants (2, 5, 10 Hz with MPC-DF, NMPC and DF-FF), 2 Hz gives the lower closed-loop cost (a smoother
zr'' in the input map, a lag in the bump) but is not consistent there (zr', zr'' outside 3 sigma on ~10 % of the
samples): the filter that is right about its error and the one that controls best differ; choose per use."""
RATE_BANDWIDTH_SHARE = 0.1
"""The default bandwidth is at most this share of the sensors' sample rate (a fifth of their Nyquist frequency):
a chain faster than the measurements lets the disturbance move with their noise. Measured on a heated reactor
sampled every 2 s (a new user's, Arrhenius rate, heater limit binding): with 10 Hz the UKF's feed-flow estimate
left its declared range at step 1 and was NaN from step 11 (MPC-DF fell back on 148 of 150 steps), the EKF
ended 0.024 mol/L off; with 0.05 Hz (this rule) 0.0036 and 0.0002 mol/L, no event."""


def default_bandwidth(rate: float) -> float:
    """The bandwidth [Hz] of a chain without one given: :data:`DEFAULT_BANDWIDTH`, at most
    :data:`RATE_BANDWIDTH_SHARE` of the sensors' sample rate ``rate`` [Hz]."""
    return min(DEFAULT_BANDWIDTH, RATE_BANDWIDTH_SHARE * float(rate))


def _opt_positive(value: object, where: str, allow_zero: bool = False) -> float | None:
    if value is None:
        return None
    rel = ">=" if allow_zero else ">"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigurationError(f"{where}: expected a finite number {rel} 0, received {value!r}.")
    v = float(value)
    if not (math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
        raise ConfigurationError(f"{where}: expected a finite number {rel} 0, received {value!r}.")
    return v


@dataclass(frozen=True)
class DisturbanceModel:
    """How the estimator models one disturbance channel (module docstring).

    Parameters
    ----------
    kind : {"chain", "constant"}
        An integrator chain of the disturbance and its derivatives driven by white noise, or a
        constant of unknown value (random walk).
    orders : int or None
        Chain length q (d .. d^(q-1) are states), >= 1; None: the controller's n_dbar_orders
        (at least 1). A constant always has q = 1.
    intensity : float or None
        Intensity of the white noise at the top [unit^2 / s^(2q-1)]; None: from ``bandwidth``
        and the declared range (module docstring).
    bandwidth : float or None
        Bandwidth [Hz] of the default intensity of a chain; None: :func:`default_bandwidth` of the
        sensors' sample rate (10 Hz, at most a tenth of the rate).
    leak : float
        Poles of a chain at -leak [rad/s] (0: pure integrators).
    initial_std : float or None
        Std of the initial estimate of d (and, scaled by omega^j, of its j-th derivative)
        [unit]; None: the declared range's half width.
    """

    kind: DisturbanceKind = "chain"
    orders: int | None = None
    intensity: float | None = None
    bandwidth: float | None = None
    leak: float = 0.0
    initial_std: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in _DIST_KINDS:
            raise UnknownOptionError("disturbance model kind", str(self.kind), _DIST_KINDS)
        if self.orders is not None:
            if isinstance(self.orders, bool) or int(self.orders) != self.orders or self.orders < 1:
                raise ConfigurationError(f"DisturbanceModel.orders: expected an integer >= 1 or None, received "
                                         f"{self.orders!r}.")
            if self.kind == "constant" and int(self.orders) != 1:
                raise ConfigurationError("DisturbanceModel: a 'constant' has one state (orders=1 or None), received "
                                         f"orders={self.orders}; use kind='chain' for derivatives.")
            object.__setattr__(self, "orders", int(self.orders))
        object.__setattr__(self, "intensity", _opt_positive(self.intensity, "DisturbanceModel.intensity"))
        object.__setattr__(self, "bandwidth", _opt_positive(self.bandwidth, "DisturbanceModel.bandwidth"))
        object.__setattr__(self, "leak", _opt_positive(self.leak, "DisturbanceModel.leak", allow_zero=True))
        if self.kind == "constant" and self.leak:
            raise ConfigurationError("DisturbanceModel: leak applies to a 'chain'; a 'constant' has none.")
        object.__setattr__(self, "initial_std", _opt_positive(self.initial_std, "DisturbanceModel.initial_std"))


def _per_name(value: object, where: str) -> float | Mapping[str, float] | None:
    if value is None:
        return None
    if isinstance(value, Mapping):
        return MappingProxyType({str(k): _opt_positive(v, f"{where}[{k!r}]", allow_zero=True)
                                 for k, v in value.items()})
    return _opt_positive(value, where, allow_zero=True)


@dataclass(frozen=True)
class EstimatorOptions:
    """Which estimator and how it is tuned.

    Parameters
    ----------
    kind : {"ekf", "ukf"}
        Extended Kalman filter (CasADi Jacobians of the discretized model) or unscented Kalman
        filter (2n + 1 sigma points through the same discretization).
    disturbances : mapping of disturbance name to DisturbanceModel or kind
        Per disturbance channel; a string is a kind. A channel not named here: ``DisturbanceModel("constant")``
        for a disturbance declared constant (``Signal(constant=True)``, every channel of
        :func:`~flatmpc.system.with_disturbances`), else ``DisturbanceModel("chain")``.
    process_std : float, mapping of state name to float, or None
        Std of the white process noise on each state's derivative [state unit / sqrt(s)] (the
        model's error not captured by the disturbances): Q_x = diag(std^2) Ts. None: 1e-3 of each
        state's declared range half width per sqrt(s).
    initial_std : float, mapping of state name to float, or None
        Std of the initial estimate of each state [state unit]; None: 1e-3 of the declared range's
        half width (the initial state is known to the estimator to about that).
    noise_floor : float
        Smallest measurement std the filter assumes, relative to the sensor's declared range
        scale (1e-9: an exact sensor still gets an invertible R).
    alpha, beta, kappa : float
        UKF sigma-point spread, prior and secondary scaling (``kind="ukf"``).
    fast_mode : {"auto", "buffer", "compiled"}
        Evaluation path of the per-step call (:class:`~flatmpc.compiled.fast.FastFunction`).
    preview : {"chain", "hold"}
        What a previewing controller receives as the future dbar: the chains' noise-free
        prediction (``"chain"``: a polynomial extrapolation for pure integrators, decaying with a
        ``leak``) or the current estimate of d held over the horizon (``"hold"``): each previewed
        sample is d's estimate with its derivatives zero, the samples of a signal that stays put
        (holding the estimated derivatives too would preview a d that does not move while its rate
        is not zero, which a model integrating d between the samples reads as a move within each).
    """

    kind: EstimatorKind = "ekf"
    disturbances: Mapping[str, DisturbanceModel | str] = field(default_factory=dict)
    process_std: float | Mapping[str, float] | None = None
    initial_std: float | Mapping[str, float] | None = None
    noise_floor: float = 1e-9
    alpha: float = 1e-1
    beta: float = 2.0
    kappa: float = 0.0
    fast_mode: str = "auto"
    preview: str = "hold"

    def __post_init__(self) -> None:
        if self.preview not in ("chain", "hold"):
            raise UnknownOptionError("estimator preview", str(self.preview), ("chain", "hold"))
        if self.kind not in ESTIMATOR_KINDS:
            raise UnknownOptionError("estimator", str(self.kind), ESTIMATOR_KINDS)
        if not isinstance(self.disturbances, Mapping):
            raise ConfigurationError(
                "EstimatorOptions.disturbances: expected a mapping of disturbance name to DisturbanceModel, received "
                f"{type(self.disturbances).__name__}."
            )
        dm = {}
        for k, v in self.disturbances.items():
            if isinstance(v, str):
                v = DisturbanceModel(v)  # type: ignore[arg-type]
            if not isinstance(v, DisturbanceModel):
                raise ConfigurationError(f"EstimatorOptions.disturbances[{k!r}]: expected a DisturbanceModel or a kind "
                                         f"('chain', 'constant'), received {type(v).__name__}.")
            dm[str(k)] = v
        object.__setattr__(self, "disturbances", MappingProxyType(dm))
        object.__setattr__(self, "process_std", _per_name(self.process_std, "EstimatorOptions.process_std"))
        object.__setattr__(self, "initial_std", _per_name(self.initial_std, "EstimatorOptions.initial_std"))
        object.__setattr__(self, "noise_floor", _opt_positive(self.noise_floor, "EstimatorOptions.noise_floor"))
        object.__setattr__(self, "alpha", _opt_positive(self.alpha, "EstimatorOptions.alpha"))
        object.__setattr__(self, "beta", _opt_positive(self.beta, "EstimatorOptions.beta", allow_zero=True))
        k = self.kappa
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not math.isfinite(k):
            raise ConfigurationError(f"EstimatorOptions.kappa: expected a finite number, received {k!r}.")
        if self.fast_mode not in ("auto", "buffer", "compiled"):
            raise UnknownOptionError("FastFunction mode", str(self.fast_mode), ("auto", "buffer", "compiled"))

    def describe(self) -> dict[str, Any]:
        """The options as plain data (for a result's metadata)."""
        return {
            "kind": self.kind,
            "preview": self.preview,
            "disturbances": {k: {"kind": v.kind, "orders": v.orders, "intensity": v.intensity, "bandwidth": v.bandwidth,
                                 "leak": v.leak} for k, v in self.disturbances.items()},  # type: ignore[union-attr]
            "process_std": dict(self.process_std) if isinstance(self.process_std, Mapping) else self.process_std,
            "initial_std": dict(self.initial_std) if isinstance(self.initial_std, Mapping) else self.initial_std,
        }


def as_options(spec: object) -> EstimatorOptions:
    """``spec`` as EstimatorOptions: a kind name (``"ekf"``) or EstimatorOptions.

    Raises
    ------
    UnknownOptionError
        An unknown kind name.
    ConfigurationError
        Neither a name nor EstimatorOptions.
    """
    if isinstance(spec, EstimatorOptions):
        return spec
    if isinstance(spec, str):
        return EstimatorOptions(kind=spec.strip().lower())  # type: ignore[arg-type]
    raise ConfigurationError(
        f"estimator: expected a name ({', '.join(ESTIMATOR_KINDS)}), EstimatorOptions or a built estimator, received "
        f"{type(spec).__name__}."
    )
