"""A sweep specification: a TOML file parsed with ``tomllib`` into frozen, validated dataclasses.

Format (every key optional unless marked)::

    model = "quarter_car"                 # required: bundled name or model file path
    scenario = "paper"                    # one of the model's named scenarios (default: its scenario())
    controllers = ["mpc-df", "dfff"]      # required: registry names
    seed = 0                              # sweep seed: run seeds and random/LHS draws derive from it
    duration = 14.0                       # scenario overrides [s]
    Ts = 0.005
    road = "paper"                        # the base road (a name of flatmpc.roads)
    input_hold = "inner_loop"

    [sampling]
    method = "grid"                       # "grid", "random" or "lhs" (Latin hypercube)
    n = 1                                 # samples: Monte Carlo replicates (grid) or draws

    [grid]                                # axes crossed with each other (cartesian product)
    "mpc-df.Np" = [5, 10]                 # <controller>.<option>[.<key>]: a registry override
    "road" = ["iso8608:C", "iso8608:D"]   # road names; "road.<option>": road options (speed, seed)
    "scenario.dfff_bandwidth" = [20.0]    # any Scenario field
    "plant.ms" = [200.0, 250.0]           # plant parameter values (absolute)
    "noise.delay" = [0, 1]                # "noise.std.<signal>", "noise.delay", "noise.bandwidth"

    [ranges]                              # random / lhs only: key = [lo, hi], same keys as [grid]
    "mpc-df-preview.quantities.tire_deflection" = [1e4, 1e7]
    "log:mpc-df-preview.quantities.chassis_acceleration" = [0.1, 10.0]   # log-uniform
    "mpc-df.Np" = [5, 20]                 # integer bounds: integer values

    [plant]                               # dispersions: number, ["uniform", lo, hi], ["normal", m, s]
    ms = ["uniform", 0.8, 1.2]            # (relative factors of the nominal value)

    [noise]                               # sensor noise (flatmpc.uncertainty.MeasurementModel)
    kind = "white"                        # or "band_limited" with bandwidth [Hz]
    delay = 1                             # [samples]
    [noise.std]
    zs = 1e-4                             # per measured state or dbar entry (zr, zr_d1, zr_d2)

    estimator = "ekf"                     # an estimator between the sensors and every controller
                                          # (flatmpc.estimation; "none" or absent: the plant's state)
    sensor_rate = 200.0                   # the sensors' sample rate [Hz] (default: the control rate)
    [estimator_options]                   # its tuning (flatmpc.estimation.EstimatorOptions): the
    bandwidth = 2.0                       # chains' bandwidth [Hz], their leak [rad/s], the preview
    preview = "hold"                      # ("hold", "chain") and the states' process_std
    [sensors]                             # which of the model's sensors the estimator reads, and the
    suspension_deflection = 1e-5          # noise density of each [unit/sqrt(Hz)] (default: all declared)
    [grid]
    estimator = ["none", "ekf"]           # an axis: the same plants with exact and with estimated states

    [reference]                           # setpoint of every flat output (flatmpc.references.Setpoint)
    y = 0.01                              # a constant value [output unit], or steps [[t [s], value], ...]
    theta = [[0.0, 0.0], [2.0, 0.5]]      # what every controller tracks (default: the scenario's reference)

Controller-option keys are not interpreted here: any field of a controller's options dataclass
works (the registry rejects unknown ones when the sweep validates against the model). A nested
key (``quantities.tire_deflection``) updates that one entry of the scenario's mapping.

Size: a spec expands to ``SweepSpec.n_runs`` runs (per controller, the product of its axes'
lengths times n); more than :data:`MAX_RUNS` is refused when the spec is parsed, before any
row is expanded.

Call contract
-------------
``load_spec(path_or_text) -> SweepSpec`` raises :class:`SpecError` (a ConfigurationError) with
one line saying which key is wrong, what was expected and what was received.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from flatmpc.errors import ConfigurationError, FlatMPCError
from flatmpc.references import Setpoint
from flatmpc.uncertainty import Dispersion, MeasurementModel, parse_plant_parameters

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["MAX_RUNS", "METHODS", "Axis", "RangeAxis", "SpecError", "SweepSpec", "load_spec", "parse_reference",
           "parse_spec"]

Method = Literal["grid", "random", "lhs"]
METHODS = ("grid", "random", "lhs")
_TOP = ("model", "scenario", "controllers", "seed", "duration", "Ts", "road", "input_hold", "sampling", "grid",
        "ranges", "plant", "noise", "reference", "estimator", "estimator_options", "sensors", "sensor_rate")
_EST_OPTIONS = ("bandwidth", "leak", "preview", "process_std")
ESTIMATORS = ("none", "ekf", "ukf")
"""Values of ``estimator`` (top level or a grid axis): ``"none"`` reads the plant's state."""
_SAMPLING = ("method", "n")
_NOISE = ("kind", "bandwidth", "delay", "std")
MAX_RUNS = 1_000_000
"""The most runs one sweep may expand to (its rows, records and tables are held in memory)."""
GLOBAL_PREFIXES = ("road", "scenario", "plant", "noise", "estimator")
"""Axis namespaces that apply to every controller; any other prefix names a controller."""


class SpecError(ConfigurationError):
    """A sweep specification is invalid (the message names the key)."""


def _fail(where: str, msg: str) -> SpecError:
    return SpecError(f"{where}: {msg}")


def _check_keys(table: Mapping[str, Any], valid: tuple[str, ...], where: str) -> None:
    for k in table:
        if k not in valid:
            raise _fail(where, f"unknown key {k!r}; valid: {', '.join(valid)}.")


@dataclass(frozen=True)
class Axis:
    """One grid axis: a key (module docstring) and its values (at least one)."""

    key: str
    values: tuple[Any, ...]

    @property
    def prefix(self) -> str:
        """The namespace: road, scenario, plant, noise or a controller name."""
        return self.key.split(".", 1)[0]


@dataclass(frozen=True)
class RangeAxis:
    """One continuous axis of a random / Latin hypercube sweep: uniform (or log-uniform) in [lo, hi].

    ``integer`` (both bounds integers in the spec, e.g. a horizon ``[5, 20]``): the value is
    rounded to the nearest integer.
    """

    key: str
    lo: float
    hi: float
    log: bool = False
    integer: bool = False

    @property
    def prefix(self) -> str:
        """The namespace, as :attr:`Axis.prefix`."""
        return self.key.split(".", 1)[0]

    def at(self, u: float) -> float:
        """The value at the quantile u in [0, 1]."""
        if self.log:
            v = math.exp(math.log(self.lo) + (math.log(self.hi) - math.log(self.lo)) * u)
        else:
            v = self.lo + (self.hi - self.lo) * u
        return round(v) if self.integer else v


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep (module docstring); ``key`` hashes everything that changes the results."""

    model: str
    controllers: tuple[str, ...]
    scenario: str | None = None
    seed: int = 0
    method: Method = "grid"
    n: int = 1
    duration: float | None = None
    Ts: float | None = None
    road: str | None = None
    input_hold: str | None = None
    grid: tuple[Axis, ...] = ()
    ranges: tuple[RangeAxis, ...] = ()
    plant: Mapping[str, float | Dispersion] = field(default_factory=dict)
    noise: MeasurementModel | None = None
    reference: Setpoint | None = None
    source: str = ""
    estimator: str | None = None
    sensors: Mapping[str, float] | None = None
    sensor_rate: float | None = None
    estimator_options: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "plant", parse_plant_parameters(self.plant))
        if self.estimator is not None and self.estimator not in ESTIMATORS:
            raise _fail("estimator", f"expected one of {', '.join(ESTIMATORS)}, received {self.estimator!r}.")
        for a in self.grid:
            if a.key == "estimator" and any(v not in ESTIMATORS for v in a.values):
                raise _fail("grid.estimator", f"expected values among {', '.join(ESTIMATORS)}, received "
                            f"{list(a.values)}.")
        uses_est = (self.estimator not in (None, "none")) or any(
            a.key == "estimator" and any(v != "none" for v in a.values) for a in self.grid)
        if (self.sensors is not None or self.sensor_rate is not None) and not uses_est:
            raise _fail("sensors", "the sensors are read by an estimator; give estimator = 'ekf' (or a grid axis "
                        "estimator = ['none', 'ekf']) too.")
        if self.noise is not None and uses_est:
            raise _fail("noise", "an estimator reads the sensors, whose noise is their declared density ([sensors]); "
                        "[noise] puts noise on the state the controller reads directly. Give one of the two.")
        if self.reference is not None and not isinstance(self.reference, Setpoint):
            raise _fail("reference", f"expected a flatmpc.references.Setpoint or None, received "
                        f"{type(self.reference).__name__}.")
        if not self.controllers:
            raise _fail("controllers", "expected at least one controller name, received none.")
        if self.method not in METHODS:
            raise _fail("sampling.method", f"expected one of {', '.join(METHODS)}, received {self.method!r}.")
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 1:
            raise _fail("sampling.n", f"expected an integer >= 1, received {self.n!r}.")
        if self.method == "grid" and self.ranges:
            raise _fail("ranges", "continuous ranges need sampling.method = 'random' or 'lhs'; use [grid] values "
                        "for a grid.")
        keys = [a.key for a in self.grid] + [r.key for r in self.ranges]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise _fail("grid/ranges", f"key(s) {', '.join(dup)} given twice; give each axis once.")
        for k in keys:
            pre = k.split(".", 1)[0]
            if pre not in GLOBAL_PREFIXES and pre not in self.controllers:
                raise _fail(f"grid.{k}", f"unknown axis prefix {pre!r}; valid: {', '.join(GLOBAL_PREFIXES)} or one "
                            f"of the sweep's controllers ({', '.join(self.controllers)}).")
            if pre == "estimator" and k != "estimator":
                raise _fail(f"grid.{k}", "expected the key 'estimator' with values among "
                            f"{', '.join(ESTIMATORS)}.")
            if pre in self.controllers and "." not in k:
                raise _fail(f"grid.{k}", "expected <controller>.<option>, e.g. 'mpc-df.Np'.")
            if pre == "plant" and k.count(".") != 1:
                raise _fail(f"grid.{k}", "expected plant.<parameter>, e.g. 'plant.ms'.")
        if self.n_runs > MAX_RUNS:
            per = ", ".join(f"{c}: {self._points(c)} grid point(s)" for c in self.controllers)
            raise _fail("spec", f"it expands to {self.n_runs:.4g} runs ({per}, x n = {self.n} samples), "
                        f"expected at most {MAX_RUNS:,}; nothing was expanded or run. Lower sampling.n or the number "
                        "of axis values, or split the sweep into several specs (e.g. by seed).")

    def _points(self, controller: str) -> int:
        return math.prod(len(a.values) for a in self.axes_for(controller)[0])

    @property
    def n_runs(self) -> int:
        """The number of runs (rows) the spec expands to (module docstring)."""
        return self.n * sum(self._points(c) for c in self.controllers)

    @property
    def key(self) -> str:
        """SHA-256 (16 hex digits) of the canonical spec: equal specs give equal keys."""
        return hashlib.sha256(canonical_json(self).encode()).hexdigest()[:16]

    def axes_for(self, controller: str) -> tuple[list[Axis], list[RangeAxis]]:
        """The grid and range axes that apply to ``controller`` (global ones and its own)."""
        mine = (controller, *GLOBAL_PREFIXES)
        return [a for a in self.grid if a.prefix in mine], [r for r in self.ranges if r.prefix in mine]


def _plain(v: Any) -> Any:
    if isinstance(v, Dispersion):
        return [v.kind, v.a, v.b]
    if isinstance(v, MeasurementModel):
        return v.describe()
    if isinstance(v, Setpoint):
        return {str(k): [[t, y] for t, y in steps] for k, steps in sorted(v.steps.items())}
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in sorted(v.items())}
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, (Axis, RangeAxis)):
        return {k: _plain(getattr(v, k)) for k in v.__dataclass_fields__}
    return v


def canonical_json(spec: SweepSpec) -> str:
    """The spec as sorted JSON without its source text (the identity of a sweep)."""
    data = {k: _plain(getattr(spec, k)) for k in spec.__dataclass_fields__ if k != "source"}
    return json.dumps(data, sort_keys=True, default=repr)


def _values(where: str, v: Any) -> tuple[Any, ...]:
    vals = tuple(v) if isinstance(v, list) else (v,)
    if not vals:
        raise _fail(where, "empty list of values: an axis needs at least one value (an empty grid has no runs).")
    return vals


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _fail(where, f"expected a finite number, received {v!r}.")
    return float(v)


def parse_spec(data: Mapping[str, Any], source: str = "") -> SweepSpec:
    """A :class:`SweepSpec` from parsed TOML data (module docstring); raises SpecError."""
    _check_keys(data, _TOP, "spec")
    if "model" not in data or not isinstance(data["model"], str):
        raise _fail("model", f"required: a bundled model name or a model file path, received {data.get('model')!r}.")
    ctrls = data.get("controllers")
    if isinstance(ctrls, str):
        ctrls = [ctrls]
    if not isinstance(ctrls, list) or not all(isinstance(c, str) for c in ctrls):
        raise _fail("controllers", f"required: a list of controller names, received {ctrls!r}.")
    if len(set(ctrls)) != len(ctrls):
        raise _fail("controllers", f"a controller is listed twice: {ctrls}.")
    samp = data.get("sampling", {})
    if not isinstance(samp, Mapping):
        raise _fail("sampling", f"expected a table, received {samp!r}.")
    _check_keys(samp, _SAMPLING, "sampling")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _fail("seed", f"expected an integer >= 0, received {seed!r}.")
    grid_t = data.get("grid", {})
    ranges_t = data.get("ranges", {})
    for name, t in (("grid", grid_t), ("ranges", ranges_t), ("plant", data.get("plant", {})),
                    ("noise", data.get("noise", {}))):
        if not isinstance(t, Mapping):
            raise _fail(name, f"expected a table, received {t!r}.")
    grid = tuple(Axis(str(k), _values(f"grid.{k}", v)) for k, v in grid_t.items())
    ranges = []
    for k, v in ranges_t.items():
        log = k.startswith("log:")
        key = k[4:] if log else k
        if not (isinstance(v, list) and len(v) == 2):
            raise _fail(f"ranges.{k}", f"expected [lo, hi], received {v!r}.")
        lo, hi = _number(f"ranges.{k}", v[0]), _number(f"ranges.{k}", v[1])
        if not lo < hi or (log and lo <= 0):
            raise _fail(f"ranges.{k}", f"expected lo < hi{' and lo > 0 (log)' if log else ''}, received {v!r}.")
        integer = all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        ranges.append(RangeAxis(key, lo, hi, log, integer))
    noise = None
    nt = data.get("noise", {})
    if nt:
        _check_keys(nt, _NOISE, "noise")
        std = nt.get("std", {})
        if not isinstance(std, Mapping):
            raise _fail("noise.std", f"expected a table of signal = std, received {std!r}.")
        try:
            noise = MeasurementModel(dict(std), kind=nt.get("kind", "white"), bandwidth=nt.get("bandwidth"),
                                     delay=nt.get("delay", 0))
        except FlatMPCError as e:
            raise _fail("noise", str(e)) from None
    opt: dict[str, Any] = {}
    if "reference" in data:
        opt["reference"] = parse_reference(data["reference"])
    for k in ("duration", "Ts"):
        if k in data:
            opt[k] = _number(k, data[k])
            if opt[k] <= 0:
                raise _fail(k, f"expected a value > 0 [s], received {data[k]!r}.")
    if "estimator" in data:
        if not isinstance(data["estimator"], str):
            raise _fail("estimator", f"expected one of {', '.join(ESTIMATORS)}, received {data['estimator']!r}.")
        opt["estimator"] = data["estimator"]
    if "estimator_options" in data:
        eo = data["estimator_options"]
        if not isinstance(eo, Mapping):
            raise _fail("estimator_options", f"expected a table, received {eo!r}.")
        _check_keys(eo, _EST_OPTIONS, "estimator_options")
        try:
            estimator_options_from({k: v for k, v in eo.items()}, "ekf", ())
        except FlatMPCError as e:
            raise _fail("estimator_options", " ".join(str(e).split())) from None
        opt["estimator_options"] = dict(eo)
    if "sensors" in data:
        st = data["sensors"]
        if not isinstance(st, Mapping) or not st:
            raise _fail("sensors", f"expected a table of sensor name = noise density [unit/sqrt(Hz)], received {st!r}.")
        opt["sensors"] = {str(k): _number(f"sensors.{k}", v) for k, v in st.items()}
        if any(v < 0 for v in opt["sensors"].values()):
            raise _fail("sensors", f"a noise density must be >= 0, received {dict(st)}.")
    if "sensor_rate" in data:
        opt["sensor_rate"] = _number("sensor_rate", data["sensor_rate"])
        if opt["sensor_rate"] <= 0:
            raise _fail("sensor_rate", f"expected a rate > 0 [Hz], received {data['sensor_rate']!r}.")
    for k in ("road", "input_hold", "scenario"):
        if k in data:
            if not isinstance(data[k], str):
                raise _fail(k, f"expected a string, received {data[k]!r}.")
            opt[k] = data[k]
    try:
        plant = parse_plant_parameters(data.get("plant", {}))
        return SweepSpec(
            model=data["model"], controllers=tuple(ctrls), seed=seed, method=samp.get("method", "grid"),
            n=samp.get("n", 1), grid=grid, ranges=tuple(ranges), plant=plant, noise=noise, source=source, **opt,
        )
    except SpecError:
        raise
    except FlatMPCError as e:
        raise SpecError(str(e)) from None


def estimator_options_from(table: Mapping[str, Any], kind: str, disturbances: Any) -> Any:
    """EstimatorOptions of ``kind`` from a spec's ``[estimator_options]`` (the chains' bandwidth and leak apply
    to each of ``disturbances``)."""
    from flatmpc.estimation import DisturbanceModel, EstimatorOptions

    chain = {k: table[k] for k in ("bandwidth", "leak") if k in table}
    dist = {n: DisturbanceModel(**chain) for n in disturbances} if chain else {}
    extra = {k: table[k] for k in ("preview", "process_std") if k in table}
    return EstimatorOptions(kind=kind, disturbances=dist, **extra)  # type: ignore[arg-type]


def parse_reference(table: Any) -> Setpoint:
    """The ``[reference]`` table (flat output name -> value or [[t, value], ...]) as a Setpoint.

    The names are checked against the model's flat outputs when the sweep validates.
    """
    if not isinstance(table, Mapping) or not table:
        raise _fail("reference", f"expected a table of flat output = value or [[t, value], ...], received {table!r}. "
                    "Give e.g. [reference] with y = 0.01.")
    for k, v in table.items():
        ok = (_is_num(v) or (isinstance(v, list) and v
                             and all(isinstance(p, list) and len(p) == 2 and all(_is_num(x) for x in p) for p in v)))
        if not ok:
            raise _fail(f"reference.{k}", f"expected a number or a list of [time [s], value] pairs, received {v!r}.")
    try:
        return Setpoint({str(k): v if _is_num(v) else [tuple(p) for p in v] for k, v in table.items()})
    except FlatMPCError as e:
        raise _fail("reference", " ".join(str(e).split())) from None


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def load_spec(spec: str | Path) -> SweepSpec:
    """Read and validate a spec file (a path) or TOML text (a string containing a newline)."""
    if isinstance(spec, str) and "\n" in spec:
        text, where = spec, "spec"
    else:
        path = Path(spec)
        if not path.is_file():
            raise SpecError(f"spec file {str(path)!r} does not exist; give the path of a TOML sweep spec.")
        text, where = path.read_text(encoding="utf-8"), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{where}: not valid TOML: {e}.") from None
    return parse_spec(data, source=text)


def frozen(d: Mapping[str, Any]) -> Mapping[str, Any]:
    """A read-only copy."""
    return MappingProxyType(dict(d))
