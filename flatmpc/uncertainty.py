"""Plant != model: plant parameter values and dispersions, sensor noise, measurement delay.

The controllers are always built from the nominal model (``system.p_default``, exact maps);
what this module describes is how the *plant* and the *measurements* differ from it.

Call contract
-------------
* ``parse_plant_parameters(spec) -> dict[str, float | Dispersion]``: a plant-parameter spec
  validated. Values: a number (the plant's absolute value, in the parameter's unit), a
  :class:`Dispersion`, or a tuple ``("uniform", lo, hi)`` / ``("normal", mean, std)`` whose
  numbers are *relative factors* of the nominal value (``("uniform", 0.8, 1.2)``: +-20 %).
* ``sample_plant_parameters(system, spec, seed) -> (p, sampled)``: p of shape (n_p,), the
  nominal vector with the named entries replaced; ``sampled`` maps each named parameter to its
  plant value. Each parameter draws from its own stream ``SeedSequence(seed, spawn_key=(0,
  crc32(name)))``, so a parameter's sample does not depend on which others are dispersed.
* ``MeasurementModel(noise_std, kind, bandwidth, delay, seed)``: what the controller sees.
  ``noise_std`` maps a signal name to the std of its additive Gaussian noise (in the signal's
  unit): a state name (measured x) or a disturbance entry of dbar (``zr``, ``zr_d1`` for zr',
  ``zr_d2`` for zr'', as :attr:`FlatnessMaps.dbar_names`). ``realize(...)`` gives the noise
  samples; each signal draws from ``SeedSequence(seed, spawn_key=(1, crc32(name)))`` (common
  random numbers: two controllers run with one seed see the same noise).
* Band-limited noise is white noise through a first-order low-pass of cut-off ``bandwidth``
  [Hz], started stationary and scaled so that its std is ``noise_std`` exactly (in
  expectation): ``n_k = a n_(k-1) + s sqrt(1 - a^2) w_k``, ``a = exp(-2 pi bandwidth Ts)``.
* Delay: at step k the controller sees the measurement taken at step ``max(k - delay, 0)``
  (the state, dbar and the preview that follows it).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError

if TYPE_CHECKING:
    from flatmpc.system import FlatSystem

__all__ = [
    "Dispersion",
    "MeasurementModel",
    "NoiseKind",
    "PlantRealization",
    "check_parameter_names",
    "dbar_signal_names",
    "parse_plant_parameters",
    "plant_parameters_text",
    "sample_plant_parameters",
    "signal_stream",
]

NoiseKind = Literal["white", "band_limited"]
_KINDS = ("white", "band_limited")
_DISPERSIONS = ("uniform", "normal")
_PLANT_DOMAIN = 0
_NOISE_DOMAIN = 1


def signal_stream(seed: int, domain: int, name: str) -> np.random.Generator:
    """The random stream of one named signal or parameter for one run seed (module docstring)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(domain, zlib.crc32(name.encode()))))


def _number(val: object, where: str) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)) or not np.isfinite(val):
        raise ConfigurationError(f"{where}: expected a finite number, received {val!r}.")
    return float(val)


@dataclass(frozen=True)
class Dispersion:
    """A random plant parameter, as factors of its nominal value.

    Parameters
    ----------
    kind : {"uniform", "normal"}
        ``"uniform"``: factor uniform in [a, b]; ``"normal"``: factor normal with mean a, std b.
    a, b : float
        ``lo, hi`` (uniform, lo <= hi) or ``mean, std`` (normal, std >= 0); dimensionless.
    """

    kind: Literal["uniform", "normal"]
    a: float
    b: float

    def __post_init__(self) -> None:
        if self.kind not in _DISPERSIONS:
            raise UnknownOptionError("dispersion kind", str(self.kind), _DISPERSIONS)
        a = _number(self.a, f"Dispersion({self.kind!r}) first value")
        b = _number(self.b, f"Dispersion({self.kind!r}) second value")
        if self.kind == "uniform" and a > b:
            raise ConfigurationError(f"Dispersion('uniform', lo, hi): need lo <= hi, received {a} > {b}.")
        if self.kind == "normal" and b < 0:
            raise ConfigurationError(f"Dispersion('normal', mean, std): std must be >= 0, received {b}.")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)

    def factor(self, rng: np.random.Generator) -> float:
        """One factor drawn from ``rng``."""
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        return float(rng.normal(self.a, self.b))

    def factor_at(self, u: float) -> float:
        """The factor at the quantile u in (0, 1) (Latin hypercube / quasi-random sampling)."""
        if self.kind == "uniform":
            return self.a + (self.b - self.a) * float(u)
        from scipy.stats import norm

        return float(norm.ppf(u, loc=self.a, scale=self.b)) if self.b > 0 else self.a


def _as_value(name: str, val: Any) -> float | Dispersion:
    if isinstance(val, Dispersion):
        return val
    if isinstance(val, (Sequence, np.ndarray)) and not isinstance(val, str):
        items = list(val)
        if len(items) != 3 or not isinstance(items[0], str):
            raise ConfigurationError(
                f"plant parameter {name!r}: expected a number, ('uniform', lo, hi) or ('normal', mean, std) "
                f"(relative factors of the nominal value), received {val!r}."
            )
        return Dispersion(items[0], items[1], items[2])  # type: ignore[arg-type]
    return _number(val, f"plant parameter {name!r}")


def parse_plant_parameters(spec: Mapping[str, Any] | None) -> Mapping[str, float | Dispersion]:
    """Validate a plant-parameter spec (module docstring); names are checked against a system later."""
    if spec is None:
        return MappingProxyType({})
    if not isinstance(spec, Mapping):
        raise ConfigurationError(f"plant_parameters: expected a mapping of parameter name to value, received {spec!r}.")
    return MappingProxyType({str(k): _as_value(str(k), v) for k, v in spec.items()})


def plant_parameters_text(system: FlatSystem, plant_parameters: Mapping[str, Any] | None) -> str | None:
    """One line naming every plant parameter beside the model's value with its unit (a dispersion as given), e.g.
    ``plant != model: ms = 260 kg (model 216.75); the controllers use the model's values``; None without any."""
    if not plant_parameters:
        return None
    nominal = dict(zip(system.parameter_names, system.p_default, strict=True))
    units = {q.name: q.unit for q in system.parameters}

    def one(k: str, v: object) -> str:
        value = f"{k} = {v:g} {units.get(k, '')}".rstrip() if isinstance(v, (int, float)) else f"{k} ~ {v}"
        return value + (f" (model {float(nominal[k]):g})" if k in nominal else "")

    return ("plant != model: " + ", ".join(one(k, v) for k, v in plant_parameters.items())
            + "; the controllers use the model's values")


def check_parameter_names(system: FlatSystem, names: Sequence[str]) -> None:
    """Raise UnknownOptionError for a name that is not a parameter of ``system``."""
    for k in names:
        if k not in system.parameter_names:
            raise UnknownOptionError(f"parameter of {system.name!r}", k, system.parameter_names)


def sample_plant_parameters(
    system: FlatSystem, spec: Mapping[str, Any], seed: int, quantiles: Mapping[str, float] | None = None
) -> tuple[np.ndarray, dict[str, float]]:
    """The plant's parameter vector for one run.

    Parameters
    ----------
    system : FlatSystem
        The nominal model (its ``p_default``).
    spec : mapping
        As :func:`parse_plant_parameters` accepts.
    seed : int
        Run seed; each dispersed parameter draws from its own stream (module docstring).
    quantiles : mapping of name to float in (0, 1), optional
        Use these quantiles instead of random draws (Latin hypercube sampling).

    Returns
    -------
    p : numpy.ndarray, shape (n_p,)
    sampled : dict of str to float
        The plant value of every named parameter [its unit].

    Raises
    ------
    UnknownOptionError
        A name is not a parameter of the system (the message lists them).
    ConfigurationError
        A plant value (given or sampled) that :meth:`flatmpc.system.Parameter.check` refuses (not
        finite, or outside what the model declares admissible), or a dispersion of a parameter
        without a declaration whose factor flips the nominal's sign (a normal dispersion too
        wide): widen less or use a uniform one.
    """
    parsed = parse_plant_parameters(spec)
    check_parameter_names(system, list(parsed))
    p = np.array(system.p_default, dtype=float).reshape(-1)
    names = list(system.parameter_names)
    sampled: dict[str, float] = {}
    for k, val in parsed.items():
        i = names.index(k)
        par = system.parameters[i]
        if isinstance(val, Dispersion):
            if quantiles is not None and k in quantiles:
                f = val.factor_at(quantiles[k])
            else:
                f = val.factor(signal_stream(seed, _PLANT_DOMAIN, k))
            value = f * p[i]
            par.check(value, f"plant (dispersion {val}, factor {f:.4g}, seed {seed}):")
            declared = par.positive or par.range is not None
            if not declared and (value > 0) != (p[i] > 0):  # a relative factor keeps the nominal's sign
                raise ConfigurationError(
                    f"plant parameter {k!r}: the dispersion {val} gave factor {f:.4g} (value {value:.4g}) for seed "
                    f"{seed}, which flips its sign; use a narrower or a uniform dispersion."
                )
        else:
            value = par.check(val, "plant")
        p[i] = value
        sampled[k] = float(value)
    return p, sampled


def dbar_signal_names(disturbance_names: Sequence[str], n_orders: int) -> tuple[str, ...]:
    """Names of dbar's entries for ``n_orders`` orders, derivative-major: ``zr, zr_d1, zr_d2``."""
    return tuple(n if j == 0 else f"{n}_d{j}" for j in range(n_orders) for n in disturbance_names)


@dataclass(frozen=True)
class MeasurementModel:
    """Sensor noise and delay between the plant and the controller (module docstring).

    Parameters
    ----------
    noise_std : mapping of signal name to float
        Std of the additive noise per signal, >= 0 [the signal's unit]: state names and dbar
        entries (``zr``, ``zr_d1``, ...). Signals not named are exact. A dbar entry of an order
        a controller does not use (e.g. ``zr_d2`` for a controller that sees zr only) does not
        reach it.
    kind : {"white", "band_limited"}
        White samples, or first-order low-pass filtered noise of cut-off ``bandwidth``.
    bandwidth : float or None
        Cut-off frequency [Hz] of band-limited noise (required for it, refused for white).
    delay : int
        Measurement delay [samples], >= 0.
    seed : int
        Seed of the noise streams.
    """

    noise_std: Mapping[str, float] = field(default_factory=dict)
    kind: NoiseKind = "white"
    bandwidth: float | None = None
    delay: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.noise_std, Mapping):
            raise ConfigurationError(
                f"MeasurementModel.noise_std: expected a mapping of signal name to std, received {self.noise_std!r}."
            )
        stds = {}
        for k, v in self.noise_std.items():
            s = _number(v, f"MeasurementModel.noise_std[{k!r}]")
            if s < 0:
                raise ConfigurationError(
                    f"MeasurementModel.noise_std[{k!r}]: a standard deviation must be >= 0, received {s}."
                )
            stds[str(k)] = s
        object.__setattr__(self, "noise_std", MappingProxyType(stds))
        if self.kind not in _KINDS:
            raise UnknownOptionError("noise kind", str(self.kind), _KINDS)
        if self.kind == "band_limited":
            if self.bandwidth is None or not (_number(self.bandwidth, "MeasurementModel.bandwidth") > 0):
                raise ConfigurationError(
                    f"MeasurementModel: band-limited noise needs bandwidth > 0 [Hz], received {self.bandwidth!r}."
                )
            object.__setattr__(self, "bandwidth", float(self.bandwidth))  # type: ignore[arg-type]
        elif self.bandwidth is not None:
            raise ConfigurationError(
                f"MeasurementModel: bandwidth={self.bandwidth!r} is given but kind='white'; use kind='band_limited'."
            )
        if isinstance(self.delay, bool) or int(self.delay) != self.delay or self.delay < 0:
            raise ConfigurationError(
                f"MeasurementModel.delay: expected an integer >= 0 [samples], received {self.delay!r}."
            )
        object.__setattr__(self, "delay", int(self.delay))
        if isinstance(self.seed, bool) or int(self.seed) != self.seed:
            raise ConfigurationError(f"MeasurementModel.seed: expected an integer, received {self.seed!r}.")
        object.__setattr__(self, "seed", int(self.seed))

    def with_seed(self, seed: int) -> MeasurementModel:
        """The same model with another noise seed."""
        return replace(self, seed=int(seed))

    def check_names(self, state_names: Sequence[str], disturbance_names: Sequence[str], n_orders: int) -> None:
        """Raise UnknownOptionError for a noise signal that is neither a state nor a dbar entry."""
        valid = list(state_names) + list(dbar_signal_names(disturbance_names, max(n_orders, 1)))
        for k in self.noise_std:
            if k not in valid:
                raise UnknownOptionError("measured signal in noise_std", k, valid)

    def noise(self, name: str, n: int, Ts: float) -> np.ndarray:
        """The noise samples of one signal, shape (n,) [its unit]; zeros when it is not named."""
        std = self.noise_std.get(name, 0.0)
        if std == 0.0:
            return np.zeros(n)
        w = signal_stream(self.seed, _NOISE_DOMAIN, name).standard_normal(n)
        if self.kind == "white":
            return std * w
        from scipy.signal import lfilter

        a = float(np.exp(-2.0 * np.pi * float(self.bandwidth) * Ts))  # type: ignore[arg-type]
        out = np.empty(n)
        out[0] = std * w[0]
        if n > 1:
            out[1:] = lfilter([1.0], [1.0, -a], std * np.sqrt(1.0 - a * a) * w[1:], zi=[a * out[0]])[0]
        return out

    def realize(
        self, state_names: Sequence[str], dbar_names: Sequence[str], n_x: int, n_dbar: int, Ts: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noise on x, shape (n_x, nx), and on dbar, shape (n_dbar, len(dbar_names))."""
        nx = np.column_stack([self.noise(n, n_x, Ts) for n in state_names]) if state_names else np.zeros((n_x, 0))
        nd = np.column_stack([self.noise(n, n_dbar, Ts) for n in dbar_names]) if dbar_names else np.zeros((n_dbar, 0))
        return nx, nd

    def describe(self) -> dict[str, Any]:
        """The model as plain data (for a result's metadata)."""
        return {"noise_std": dict(self.noise_std), "kind": self.kind, "bandwidth": self.bandwidth,
                "delay": self.delay, "seed": self.seed}


@dataclass(frozen=True, eq=False)
class PlantRealization:
    """One run's plant and sensors: what a seed drew from a scenario's uncertainty.

    Attributes
    ----------
    seed : int
        The run seed.
    p : numpy.ndarray
        The plant's parameter vector, shape (n_p,).
    sampled : mapping of str to float
        The plant value of every parameter the scenario names [its unit].
    measurement : MeasurementModel or None
        The scenario's measurement model with this seed (None: exact measurements).
    """

    seed: int
    p: np.ndarray
    sampled: Mapping[str, float]
    measurement: MeasurementModel | None
