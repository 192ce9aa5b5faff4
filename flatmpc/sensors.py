"""What a system's sensors measure: named measured quantities, their noise densities and the sample rate.

Call contract
-------------
A model declares its sensors on the :class:`~flatmpc.system.FlatSystem` (``sensors=``); a
scenario (``Scenario.sensors``) or the command line (``--sensors NAME[=DENSITY],...``,
``--sensor-rate HZ``) may choose a subset, other densities or another rate. What an estimator
(:mod:`flatmpc.estimation`) is given is a :class:`SensorSet` resolved against the system:

=========  ===========  ====================================================================
symbol     shape        meaning
=========  ===========  ====================================================================
y          (ny,)        the measurements, one per sensor, in declaration order [their units]
h          function     ``h(x, u, d, p) -> y``: the noise-free measurement (``measurement_function``)
sigma      (ny,)        noise std per sample [unit]: ``noise_density * sqrt(rate / 2)``
=========  ===========  ====================================================================

* A :class:`Sensor` measures a state, an input, a disturbance or a quantity of the system by
  its name, or an explicit expression of the system's x, u, d, p under a new name.
* Noise: additive, white, Gaussian, of one-sided power spectral density ``noise_density**2``
  [unit^2/Hz] up to the Nyquist frequency of the sensor's sample rate (the anti-aliasing filter
  a sampled sensor has), so each sample's std is ``noise_density * sqrt(rate / 2)`` (a 100
  ug/sqrt(Hz) accelerometer sampled at 200 Hz: 1e-2 m/s^2). ``SensorSet.noise(n)`` draws the
  samples; each sensor draws from ``SeedSequence(seed, spawn_key=(2, crc32(name)))``
  (:func:`flatmpc.uncertainty.signal_stream`; common random numbers across controllers).
* Rate: every sensor of one set is sampled at ``rate`` [Hz]; None is the control rate. The rate
  must be the control rate divided by a whole number m (the measurement then arrives on every
  m-th control step, :meth:`SensorSet.period_steps`).
* Timing: a sample taken at t_k sees the plant's x(t_k), d(t_k) and the input acting just before
  t_k (the one held over the previous step; zero before the first step), so a measured
  acceleration has the feed-through of the previous input, as a real sensor sampled before the new
  input is applied.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, NameClashError, UnknownOptionError

if TYPE_CHECKING:
    from flatmpc.system import FlatSystem

__all__ = ["SENSOR_DOMAIN", "Sensor", "SensorSet", "parse_sensor_spec", "resolve_sensors"]

SENSOR_DOMAIN = 2
"""Domain of the sensors' noise streams (:func:`flatmpc.uncertainty.signal_stream`; 0 plant, 1 measurement)."""

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _nonneg(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigurationError(f"{where}: expected a finite number >= 0, received {value!r}.")
    v = float(value)
    if not (math.isfinite(v) and v >= 0):
        raise ConfigurationError(f"{where}: expected a finite number >= 0, received {value!r}.")
    return v


@dataclass(frozen=True)
class Sensor:
    """One measured signal.

    Parameters
    ----------
    name : str
        A state, input, disturbance or quantity of the system (measured as declared), or a new
        identifier when ``expression`` is given.
    noise_density : float
        Noise density [unit/sqrt(Hz)], >= 0 (0: exact; the estimator then still assumes a tiny
        floor, see :mod:`flatmpc.estimation`).
    expression : casadi.SX, optional
        Scalar expression of the system's x, u, d, p (None: the named signal or quantity).
    unit : str
        Unit of the measurement (default: the named signal's or quantity's).
    description : str
        What the sensor is (e.g. ``"accelerometer on the chassis"``).
    """

    name: str
    noise_density: float
    expression: ca.SX | None = None
    unit: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise ConfigurationError(f"Sensor: name must be an identifier, received {self.name!r}.")
        object.__setattr__(self, "noise_density", _nonneg(self.noise_density, f"Sensor {self.name!r}: noise_density"))
        if self.expression is not None:
            e = self.expression
            if isinstance(e, (int, float)):
                e = ca.SX(float(e))
            if not isinstance(e, ca.SX) or e.numel() != 1:
                raise ConfigurationError(
                    f"Sensor {self.name!r}: expression must be one scalar casadi.SX expression of the system's x, u, "
                    "d, "
                    f"p, received {type(self.expression).__name__}."
                )
            object.__setattr__(self, "expression", e)

    def std(self, rate: float) -> float:
        """Noise std per sample at ``rate`` [Hz]: ``noise_density * sqrt(rate / 2)`` [unit]."""
        return self.noise_density * math.sqrt(float(rate) / 2.0)


@dataclass(frozen=True)
class SensorSet:
    """The sensors an estimator reads, their sample rate and the seed of their noise.

    Parameters
    ----------
    sensors : sequence of Sensor
        At least one; names unique.
    rate : float or None
        Sample rate [Hz] of every sensor; None: the control rate 1/Ts.
    seed : int
        Seed of the noise streams (a run's seed, :meth:`with_seed`).
    """

    sensors: Sequence[Sensor]
    rate: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        items = tuple(self.sensors)
        if not items:
            raise ConfigurationError("SensorSet: expected at least one Sensor, received none.")
        seen: set[str] = set()
        for s in items:
            if not isinstance(s, Sensor):
                raise ConfigurationError(
                    f"SensorSet: expected flatmpc.sensors.Sensor items, received {type(s).__name__}.")
            if s.name in seen:
                raise NameClashError(f"SensorSet: sensor {s.name!r} is declared twice; give each sensor once.")
            seen.add(s.name)
        object.__setattr__(self, "sensors", items)
        if self.rate is not None:
            r = _nonneg(self.rate, "SensorSet.rate")
            if not r > 0:
                raise ConfigurationError(f"SensorSet.rate: expected a sample rate > 0 [Hz], received {self.rate!r}.")
            object.__setattr__(self, "rate", r)
        if isinstance(self.seed, bool) or int(self.seed) != self.seed:
            raise ConfigurationError(f"SensorSet.seed: expected an integer, received {self.seed!r}.")
        object.__setattr__(self, "seed", int(self.seed))

    # ------------------------------------------------------------------ variants
    @property
    def names(self) -> tuple[str, ...]:
        """Sensor names, in order."""
        return tuple(s.name for s in self.sensors)

    @property
    def ny(self) -> int:
        """Number of measurements."""
        return len(self.sensors)

    def with_seed(self, seed: int) -> SensorSet:
        """The same sensors with another noise seed."""
        return replace(self, seed=int(seed))

    def with_rate(self, rate: float | None) -> SensorSet:
        """The same sensors sampled at another rate [Hz] (None: the control rate)."""
        return replace(self, rate=rate)

    def select(self, spec: Mapping[str, float | None] | Sequence[str]) -> SensorSet:
        """A subset by name, in the order given, with optional new densities (``{name: density or None}``).

        Raises
        ------
        UnknownOptionError
            A name that is not one of these sensors (the message lists them).
        """
        items = dict(spec) if isinstance(spec, Mapping) else {str(n): None for n in spec}
        out = []
        for name, dens in items.items():
            if name not in self.names:
                raise UnknownOptionError("sensor", name, self.names)
            s = self.sensors[self.names.index(name)]
            out.append(s if dens is None else replace(s, noise_density=dens))
        return replace(self, sensors=tuple(out))

    # ------------------------------------------------------------------ resolution against a system
    def sample_rate(self, Ts: float) -> float:
        """The rate [Hz] at control sample time Ts [s]."""
        return 1.0 / float(Ts) if self.rate is None else float(self.rate)

    def period_steps(self, Ts: float) -> int:
        """m: a measurement every m control steps (the rate is 1 / (m Ts)).

        Raises
        ------
        ConfigurationError
            The rate is faster than the control rate, or 1/(rate Ts) is not a whole number.
        """
        if self.rate is None:
            return 1
        m = 1.0 / (self.rate * float(Ts))
        mi = round(m)
        if mi < 1 or abs(m - mi) > 1e-9 * max(1.0, m):
            raise ConfigurationError(
                f"SensorSet.rate = {self.rate:g} Hz: expected the control rate {1.0 / Ts:g} Hz divided by a whole "
                "number "
                f"(a measurement every m control steps), received {m:.6g} steps per measurement. Give e.g. rate = "
                f"{1.0 / (max(mi, 1) * Ts):g} Hz."
            )
        return int(mi)

    def noise_std(self, Ts: float) -> np.ndarray:
        """Noise std per sample of each sensor, shape (ny,) [their units] (module docstring)."""
        rate = self.sample_rate(Ts)
        return np.array([s.std(rate) for s in self.sensors])

    def noise(self, n: int, Ts: float) -> np.ndarray:
        """White Gaussian noise samples, shape (n, ny) [units]; one stream per sensor (module docstring)."""
        from flatmpc.uncertainty import signal_stream

        std = self.noise_std(Ts)
        out = np.zeros((int(n), self.ny))
        for i, s in enumerate(self.sensors):
            if std[i] > 0:
                out[:, i] = std[i] * signal_stream(self.seed, SENSOR_DOMAIN, s.name).standard_normal(int(n))
        return out

    def expressions(self, system: FlatSystem) -> tuple[ca.SX, tuple[str, ...]]:
        """The measurement vector as an SX expression of (system.x, u, d, p), shape (ny, 1), and the units.

        Raises
        ------
        UnknownOptionError
            A sensor without an expression names no state, input, disturbance or quantity.
        NameClashError
            A sensor with an expression reuses the name of a signal or quantity.
        ConfigurationError
            An expression uses a symbol the system does not declare.
        """
        by_name: dict[str, tuple[ca.SX, str]] = {}
        for sig in (*system.states, *system.inputs, *system.disturbances):
            by_name[sig.name] = (sig.symbol, sig.unit)
        for q in system.quantities:
            by_name[q.name] = (q.expression, q.unit)
        exprs, units = [], []
        allowed = ca.vertcat(system.x, system.u, system.d, system.p)
        allowed_ids = {s.__hash__() for s in ca.symvar(allowed)}
        for s in self.sensors:
            if s.expression is None:
                if s.name not in by_name:
                    raise UnknownOptionError(f"measured signal of {system.name!r} (sensor name)", s.name, list(by_name),
                                             hint="Or give the sensor an expression= of the system's x, u, d, p.")
                e, unit = by_name[s.name]
            else:
                if s.name in by_name or s.name in system.parameter_names:
                    raise NameClashError(
                        f"sensor {s.name!r} has its own expression but its name is a signal or quantity of "
                        f"{system.name!r}; leave out the expression to measure it, or rename the sensor."
                    )
                e, unit = s.expression, s.unit
                unknown = [str(v) for v in ca.symvar(e) if v.__hash__() not in allowed_ids]
                if unknown:
                    raise ConfigurationError(
                        f"sensor {s.name!r}: its expression depends on undeclared symbols {unknown}; use the system's "
                        "states, inputs, disturbances and parameters."
                    )
            exprs.append(e)
            units.append(s.unit or unit)
        return ca.vertcat(*exprs), tuple(units)

    def measurement_function(self, system: FlatSystem) -> ca.Function:
        """``h(x, u, d, p) -> y`` of these sensors on ``system`` (named inputs and output)."""
        y, _ = self.expressions(system)
        return ca.Function(f"{system.name}_sensors", [system.x, system.u, system.d, system.p], [y],
                           ["x", "u", "d", "p"], ["y"])

    def describe(self, Ts: float | None = None) -> dict[str, Any]:
        """The set as plain data (for a result's metadata): names, densities, rate, seed (and std at Ts)."""
        out: dict[str, Any] = {"sensors": {s.name: s.noise_density for s in self.sensors}, "rate": self.rate,
                               "seed": self.seed}
        if Ts is not None:
            out["noise_std"] = dict(zip(self.names, self.noise_std(Ts).tolist(), strict=True))
        return out

    def summary(self, system: FlatSystem, Ts: float) -> str:
        """One line per sensor: name, unit, density and std per sample at the set's rate."""
        _, units = self.expressions(system)
        std = self.noise_std(Ts)
        rate = self.sample_rate(Ts)
        lines = [f"sensors at {rate:g} Hz (seed {self.seed}):"]
        for s, u, sd in zip(self.sensors, units, std, strict=True):
            lines.append(f"  {s.name} [{u}]: noise density {s.noise_density:.3g} {u}/sqrt(Hz), std {sd:.3g} {u}")
        return "\n".join(lines)


def parse_sensor_spec(text: str) -> dict[str, float | None]:
    """``NAME[=DENSITY],...`` (the command line's ``--sensors``) as ``{name: density or None}``.

    Raises
    ------
    ConfigurationError
        An empty list, a bad name or a density that is not a number >= 0.
    """
    out: dict[str, float | None] = {}
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        name, sep, val = part.partition("=")
        name = name.strip()
        if not _NAME_RE.match(name):
            raise ConfigurationError(f"--sensors: expected NAME[=DENSITY],..., received {part!r} in {text!r}.")
        if name in out:
            raise ConfigurationError(f"--sensors: {name!r} given twice in {text!r}; give each sensor once.")
        dens: float | None = None
        if sep:
            try:
                dens = float(val)
            except ValueError:
                dens = -1.0
            if not (math.isfinite(dens) and dens >= 0):
                raise ConfigurationError(
                    f"--sensors {part!r}: the noise density must be a number >= 0 [unit/sqrt(Hz)], received {val!r}."
                )
        out[name] = dens
    if not out:
        raise ConfigurationError(f"--sensors: expected at least one sensor name, received {text!r}.")
    return out


def resolve_sensors(system: FlatSystem, sensors: SensorSet | None, where: str = "estimator") -> SensorSet:
    """``sensors``, else the system's declared ones.

    Raises
    ------
    ConfigurationError
        Neither is given.
    """
    if sensors is not None:
        if not isinstance(sensors, SensorSet):
            raise ConfigurationError(f"{where}: sensors must be a flatmpc.sensors.SensorSet, received "
                                     f"{type(sensors).__name__}.")
        return sensors
    if system.sensors is None:
        raise ConfigurationError(
            f"{where}: {system.name!r} declares no sensors and none were given. Declare them on the model "
            "(FlatSystem(..., sensors=[Sensor('name', noise_density), ...])) or pass "
            "SimulationOptions(sensors=SensorSet(...))."
        )
    return system.sensors  # type: ignore[return-value]
