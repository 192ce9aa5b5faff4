"""A model's scenario resolved into one closed-loop experiment.

Every command that runs a model (``simulate``, ``compare``, ``reproduce``, ``bench``) builds an
:class:`Experiment` once and then asks it for controllers and runs, so that they all share the
same road, initial state, sample time, plant options and flatness maps.

Example
-------
>>> from flatmpc.experiment import Experiment
>>> exp = Experiment.from_model("quarter_car", duration=1.0)      # doctest: +SKIP
>>> result = exp.run("mpc-df")                                      # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from flatmpc.controllers.base import Controller
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.model_loader import LoadedModel, load_model
from flatmpc.roads.base import Disturbance
from flatmpc.scenario import CostWeights, Limits, Scenario
from flatmpc.simulation import SimulationOptions, SimulationResult, simulate
from flatmpc.simulation.progress import ProgressCallback
from flatmpc.system import FlatSystem
from flatmpc.uncertainty import (
    Dispersion,
    MeasurementModel,
    PlantRealization,
    check_parameter_names,
    sample_plant_parameters,
)

__all__ = ["Experiment", "default_scenario"]


def _maps_if_flat(system: FlatSystem, scenario: Scenario) -> FlatnessMaps | None:
    """``derive_flatness(system)``, or None when the output is not flat and the scenario needs no
    maps (an initial state given explicitly): controllers that use no maps (passive, skyhook,
    LQR) then run with a zero-order hold; the flat ones derive the maps themselves and raise."""
    from flatmpc.errors import ConfigurationError, NotFlatError
    from flatmpc.flatness import derive_flatness

    try:
        return derive_flatness(system)
    except NotFlatError as exc:
        if scenario.initial_state == "flat_origin":
            raise ConfigurationError(
                f"Scenario.initial_state='flat_origin' computes x0 from the flat output, but {exc} To run the "
                "controllers that use no flatness maps (passive, skyhook, lqr) on this model, give the scenario "
                "initial_state='given' and x0."
            ) from exc
        return None


def _input_limits(scenario: Scenario, system: FlatSystem) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """(u_min, u_max) for the plant's inner loop, or None without input limits."""
    lim = scenario.resolve_limits(system)
    return (tuple(lim.u_lo), tuple(lim.u_hi)) if lim.has_input_limits else None


def _check_limit_overrides(system: FlatSystem, limits: Mapping[str, tuple[float, float]]) -> None:
    """Unknown names and bad pairs of ``limits=`` (the command line's ``--limit``), before any work."""
    from flatmpc.errors import UnknownOptionError
    from flatmpc.system import check_limit_pair

    valid = list(system.state_names + system.input_names + system.quantity_names)
    for k, v in limits.items():
        if k not in valid:
            hint = (f"{k!r} is a disturbance or parameter; only states, inputs and quantities take limits."
                    if k in system.disturbance_names or k in system.parameter_names else "")
            raise UnknownOptionError("state, input or quantity in the limits", str(k), valid, hint=hint)
        check_limit_pair(v, f"limits[{k!r}]")


def default_scenario(system: FlatSystem) -> Scenario:
    """Unit weights on every state and v, for model files that define no ``scenario()``."""
    return Scenario(cost=CostWeights(Q={n: 1.0 for n in system.state_names}, R=1.0))



def _axle_road(source: object, scenario_road: object, nd: int) -> Disturbance | None:
    """A road named for a two-axle model whose scenario drives an :class:`~flatmpc.roads.AxleRoad`: that profile
    under the front wheel and, delayed by the scenario's wheelbase, the rear (``--road iso8608:C`` on the half car);
    None otherwise."""
    from flatmpc.roads import AxleRoad, make_road

    if not (isinstance(source, str) and isinstance(scenario_road, AxleRoad) and nd == 2
            and source.strip().lower() != "zero"):
        return None
    front = make_road(source)
    if front.nd != 1:
        return None
    return AxleRoad(front, wheelbase=scenario_road.wheelbase,
                    speed=None if getattr(front, "speed", None) is not None else scenario_road.speed)


def _check_start(system: FlatSystem, x: np.ndarray, given: Mapping[str, float]) -> None:
    """Refuse a given start beyond a state's range by more than the range's width: a run from there has left the
    operating region before its first step (the rule ``simulate`` fails a run on, ``registry.region_exit``); note
    one outside the range (the box the maps are verified on) but within that."""
    from flatmpc.controllers.registry import region_exit
    from flatmpc.errors import ConfigurationError

    out = region_exit(system, np.asarray(x, dtype=float)[None, :])
    if out is not None and out[0] in given:
        name, value, lo, hi, unit = out
        raise ConfigurationError(
            f"x0: {name} = {value:g} {unit} lies beyond its range [{lo:g}, {hi:g}] {unit} by more than the range's "
            "width, where a run counts as having left its operating region; start inside it, or widen the state's "
            "Signal.range (the box the flatness maps are verified on)."
        )
    outside = [(s.name, float(v), s.range, s.unit) for s, v in zip(system.states, np.asarray(x, dtype=float),
                                                                    strict=True)
               if s.name in given and not s.range[0] <= v <= s.range[1]]
    if outside:
        from flatmpc.notes import note

        said = "; ".join(f"{n} = {v:g} {u} outside [{r[0]:g}, {r[1]:g}] {u}" for n, v, r, u in outside)
        note(f"x0: {said}, the box the flatness maps are verified on: the run starts where the maps were not "
             "checked (widen the state's Signal.range to verify them there)")

@dataclass(frozen=True, eq=False)
class Experiment:
    """Everything a closed-loop run of one model needs, resolved once.

    Attributes
    ----------
    model : LoadedModel
        The loaded model file.
    scenario : Scenario
        The scenario after command-line overrides (duration, Ts, input hold).
    maps : FlatnessMaps or None
        The derived flatness maps (derived once here); None when the output is not flat and the
        scenario gives x0 (then only controllers that use no maps run: passive, skyhook, lqr).
    disturbance : Disturbance
        The road (or a zero disturbance).
    road_name : str
        Name the road was asked for by.
    x0 : numpy.ndarray
        Initial state, shape (nx,), resolved from ``scenario.initial_state``.
    options : SimulationOptions
        Plant options (input hold from the scenario unless overridden).
    """

    model: LoadedModel
    scenario: Scenario
    maps: FlatnessMaps | None
    disturbance: Disturbance
    road_name: str
    x0: np.ndarray
    options: SimulationOptions

    @classmethod
    def from_model(
        cls,
        model: str | Path | LoadedModel,
        *,
        road: str | Disturbance | None = None,
        duration: float | None = None,
        Ts: float | None = None,
        input_hold: Literal["zoh", "inner_loop"] | None = None,
        disturbance_derivatives: Literal["analytic", "backward_difference"] = "analytic",
        integrator: Literal["rk4", "cvodes"] = "rk4",
        substeps: int = 4,
        keep_going_on_divergence: bool = False,
        plant_parameters: Mapping[str, Any] | None = None,
        measurement: MeasurementModel | None = None,
        scenario: str | Scenario | None = None,
        command: str | None = None,
        limits: Mapping[str, tuple[float, float]] | None = None,
        estimator: Any = None,
        sensors: Any = None,
        sensor_rate: float | None = None,
        x0: Mapping[str, float] | None = None,
    ) -> Experiment:
        """Resolve a model's scenario, with optional overrides.

        Parameters
        ----------
        model : str, pathlib.Path or LoadedModel
            Bundled name, model file path, or an already loaded model.
        road : str or Disturbance, optional
            Road name for :func:`flatmpc.roads.resolve_road` or a Disturbance object (None: the
            scenario's road, else zero).
        duration, Ts : float, optional
            Simulated time and sample time [s] (None: the scenario's).
        input_hold : {"zoh", "inner_loop"}, optional
            None: the scenario's default.
        disturbance_derivatives, integrator, substeps, keep_going_on_divergence
            Passed to :class:`~flatmpc.simulation.SimulationOptions`.
        plant_parameters, measurement : optional
            Replace the scenario's plant parameters / dispersions and measurement model
            (:mod:`flatmpc.uncertainty`; None: the scenario's).
        scenario : str or Scenario, optional
            A named scenario of the model file (``scenarios()``), or a Scenario (None: the
            ``command``'s default from the model's ``COMMAND_SCENARIOS``, else ``scenario()``).
        command : str, optional
            The command asking (``"compare"``, ``"bench"``, ...), for its default scenario.
        limits : mapping of name to (low, high), optional
            Limits overriding the scenario's (``--limit``); checked against the system here.
        estimator, sensors, sensor_rate : optional
            Replace the scenario's estimator (``"ekf"``, ``"ukf"``, EstimatorOptions), its sensors
            (a SensorSet, names or ``{name: density}`` among the model's) and their rate [Hz]
            (``--estimator``, ``--sensors``, ``--sensor-rate``); checked against the system here.
        x0 : mapping of state name to value, optional
            Start there (``--x0``): the named states take these values, the others the scenario's
            (0 where it names none; a scenario that starts at the flat origin starts at 0 then).

        Raises
        ------
        ModelNotFoundError, UnknownOptionError
            Unknown model or road (the message lists the valid names).
        """
        from flatmpc.roads import resolve_road

        loaded = model if isinstance(model, LoadedModel) else load_model(model)
        system = loaded.system
        asked = f"scenario {scenario!r}" if isinstance(scenario, str) else "the scenario"
        chosen = scenario if isinstance(scenario, Scenario) else loaded.select_scenario(scenario, command)
        scenario = chosen or default_scenario(system)
        changes: dict[str, Any] = {}
        if limits:
            _check_limit_overrides(system, limits)
            changes["limits"] = {**scenario.limits, **dict(limits)}
        scenario.resolve_limits(system, limits)  # unknown names / bad pairs fail before any work
        if duration is not None:
            changes["duration"] = float(duration)
        if Ts is not None:
            changes["Ts"] = float(Ts)
        if input_hold is not None:
            changes["input_hold"] = input_hold
        if plant_parameters is not None:
            changes["plant_parameters"] = plant_parameters
        if measurement is not None:
            changes["measurement"] = measurement
        if estimator is not None:
            changes["estimator"] = estimator
        if sensors is not None:
            changes["sensors"] = sensors
        if sensor_rate is not None:
            changes["sensor_rate"] = float(sensor_rate)
        if scenario.initial_state == "given" and scenario.x0:  # the model file's own names, named as its
            for k in scenario.x0:                                 # (not as a --x0's)
                if k not in system.state_names:
                    from flatmpc.errors import UnknownOptionError

                    raise UnknownOptionError(
                        f"state in the x0 of {asked} of {loaded.path}", str(k), system.state_names,
                        "Fix the name in the model file's scenario (its x0), or start elsewhere with --x0 NAME=VALUE.")
        if x0 is not None:
            base = dict(scenario.x0) if scenario.initial_state == "given" else {}
            changes["x0"] = {**base, **{str(k): float(v) for k, v in x0.items()}}
            changes["initial_state"] = "given"
            _check_start(system, system.state_vector(changes["x0"]), x0)  # unknown names, a lost start: no work
        if changes:
            scenario = replace(scenario, **changes)
        if scenario.plant_parameters:  # names and the given values checked before any work (draws: per run)
            check_parameter_names(system, list(scenario.plant_parameters))
            sample_plant_parameters(system, {k: v for k, v in scenario.plant_parameters.items()
                                             if not isinstance(v, Dispersion)}, 0)
        source = road if road is not None else (scenario.road or "zero")
        disturbance = _axle_road(source, scenario.road, system.nd) or resolve_road(source, system.nd)
        road_name = source if isinstance(source, str) else str(getattr(source, "name", type(source).__name__))
        if scenario.estimator is None and (scenario.sensors is not None or scenario.sensor_rate is not None):
            from flatmpc.errors import ConfigurationError

            err = ConfigurationError(
                "sensors (--sensors / --sensor-rate) are read by an estimator, but none is chosen; give "
                "estimator='ekf' (--estimator ekf) too."
            )
            err.usage_error = True  # type: ignore[attr-defined]  # a command line missing a flag: exit 2
            raise err
        sensor_set = scenario.resolve_sensors(system)  # names checked before any work
        maps = _maps_if_flat(system, scenario)
        options = SimulationOptions(
            substeps=substeps,
            integrator=integrator,
            input_hold=scenario.input_hold if maps is not None else "zoh",
            maps=maps,
            disturbance_derivatives=disturbance_derivatives,
            keep_going_on_divergence=keep_going_on_divergence,
            input_limits=_input_limits(scenario, system),
            estimator=scenario.estimator,
            sensors=sensor_set,
        )
        x0 = scenario.initial_state_vector(system, maps, disturbance)
        return cls(loaded, scenario, maps, disturbance, road_name, x0, options)

    @property
    def system(self) -> FlatSystem:
        """The model's system."""
        return self.model.system

    @property
    def limits(self) -> Limits:
        """The resolved limits of this experiment (system, scenario and overrides)."""
        return self.scenario.resolve_limits(self.system)

    def make_controller(self, name: str, **overrides: Any) -> Controller:
        """The registry's controller ``name`` built from this experiment's scenario and maps.

        NMPC predicts with the plant's RK4 substeps (``substeps=`` of :meth:`from_model`, ``--substeps``) unless
        its options give their own: the prediction is then the simulated plant's, also where a stiff plant needs
        more than the default 4."""
        from flatmpc.controllers.registry import make_controller

        if (name.startswith("nmpc") and "substeps" not in overrides and self.options.integrator == "rk4"
                and "substeps" not in self.scenario.controller_options.get(name, {})):
            overrides = {**overrides, "substeps": self.options.substeps}
        return make_controller(name, self.system, self.maps, self.scenario, **overrides)

    def options_for(self, controller: Controller) -> SimulationOptions:
        """The plant options for one controller.

        The scenario's ``input_hold="inner_loop"`` applies to flat controllers (those whose u is
        the input map of their v, ``controller.flat_input_hold``); every other controller drives
        the plant through a zero-order hold of u. The hold used is in the result's metadata.
        """
        if self.options.input_hold == "inner_loop" and not getattr(controller, "flat_input_hold", False):
            return replace(self.options, input_hold="zoh")
        return self.options

    def realize(self, seed: int = 0, quantiles: Mapping[str, float] | None = None) -> PlantRealization:
        """The plant and sensors of one run: the scenario's dispersions and noise drawn with ``seed``.

        ``quantiles`` (name -> u in (0, 1)) replaces the random draw of those parameters (Latin
        hypercube sampling). Unknown parameter names raise UnknownOptionError.
        """
        sc = self.scenario
        p, sampled = sample_plant_parameters(self.system, sc.plant_parameters, seed, quantiles)
        meas = sc.measurement.with_seed(seed) if sc.measurement is not None else None
        return PlantRealization(int(seed), p, MappingProxyType(sampled), meas)

    @property
    def estimator(self) -> Any:
        """The estimator every run puts between the sensors and the controller (None: none)."""
        return self.options.estimator

    def run(
        self, controller: Controller | str, *, realization: PlantRealization | None = None,
        progress: ProgressCallback | None = None, **overrides: Any
    ) -> SimulationResult:
        """Simulate a controller (or the registry's controller of that name) over the scenario.

        With plant parameters or a measurement model in the scenario (or a ``realization``), the
        plant gets the realization's parameters (default: ``self.realize(0)``), the controller
        the noisy, delayed measurements, and the controller (and the inner loop's input map)
        keeps the nominal model; ``metadata`` records ``seed`` and ``plant_parameters``.

        ``overrides`` are the named controller's option fields; ``reference=`` (a
        :class:`~flatmpc.references.Setpoint`, a planned trajectory, or None for the flat origin)
        replaces the scenario's reference for this run.

        ``progress`` is :func:`~flatmpc.simulation.simulate`'s: called with a
        :class:`~flatmpc.simulation.progress.LoopProgress` every few seconds of a long run.

        A reference whose x_ref / u_ref leaves the limits (:func:`flatmpc.references.
        reference_limit_warnings`) is logged as a ``"reference_limits"`` event at step 0 of the
        result (the CLI prints it as a warning): the loop saturates instead of holding it.
        """
        if overrides and not isinstance(controller, str):
            from flatmpc.errors import ConfigurationError

            raise ConfigurationError(
                f"Experiment.run: option overrides ({', '.join(overrides)}) apply to a controller built by name; "
                f"received a built {type(controller).__name__}. Pass its name, or build it with those options."
            )
        if overrides.get("reference") is not None and self.maps is not None:
            from flatmpc.references import check_reference_in_box

            check_reference_in_box(overrides["reference"], self.maps)  # as the command line does, before any work
        if "reference" not in overrides and self.scenario.reference is not None and self.maps is not None:
            from flatmpc.references import check_reference_in_box

            # the scenario's own setpoint: refused where the maps have no value (a singular point), before any work
            check_reference_in_box(self.scenario.reference, self.maps, defined_only=True)
        ctrl = self.make_controller(controller, **overrides) if isinstance(controller, str) else controller
        sc = self.scenario
        reference = getattr(getattr(ctrl, "options", None), "reference", overrides.get("reference", sc.reference))
        if realization is None and not sc.plant_parameters and sc.measurement is None:
            res = simulate(
                self.system, ctrl, self.disturbance, sc.duration, sc.Ts, x0=self.x0, options=self.options_for(ctrl),
                progress=progress,
            )
            return self._warn_reference(res, reference, ctrl)
        r = realization if realization is not None else self.realize(0)
        x0 = self.x0 if not r.sampled else sc.initial_state_vector(self.system, self.maps, self.disturbance, p=r.p)
        opts = replace(self.options_for(ctrl), measurement=r.measurement)
        if opts.sensors is not None:  # the run's seed draws the sensors' noise (common random numbers)
            opts = replace(opts, sensors=opts.sensors.with_seed(r.seed))
        res = simulate(
            self.system, ctrl, self.disturbance, sc.duration, sc.Ts, x0=x0, p=r.p,
            options=opts, model_p=self.system.p_default, progress=progress,
        )
        res = replace(res, metadata={**res.metadata, "seed": r.seed, "plant_parameters": dict(r.sampled)})
        return self._warn_reference(res, reference, ctrl)

    def _warn_reference(self, result: SimulationResult, reference: Any, ctrl: Any = None) -> SimulationResult:
        """``result`` with a ``"reference_limits"`` event per limit the reference cannot be held within, and a
        ``"reference_unweighted"`` event when the controller's cost weighs no state (its Q is zero: a cost on
        quantities alone, which stay absolute), so that the reference enters it nowhere."""
        from flatmpc.controllers.base import ControllerEvent
        from flatmpc.references import reference_limit_warnings

        msgs = reference_limit_warnings(reference, self.maps, self.limits, t_end=self.scenario.duration)
        events = [ControllerEvent(0, 0.0, "reference_limits", m) for m in msgs]
        Q = getattr(ctrl, "Q", None)
        if reference is not None and isinstance(Q, np.ndarray) and Q.size and not np.any(Q):
            name = getattr(ctrl, "name", "the controller")
            events.append(ControllerEvent(0, 0.0, "reference_unweighted", (
                f"{name}'s cost weighs no state (Q = 0: the cost is on quantities and v, which stay absolute), so "
                f"the reference {reference!r} enters it nowhere and the loop does not follow it; weigh the states "
                "the flat outputs set (CostWeights(Q={...})), or follow it with dfff.")))
        if not events:
            return result
        return replace(result, events=tuple(events) + tuple(result.events))

    def describe(self) -> str:
        """One line: model, road, duration, Ts, input hold, initial state."""
        s = self.scenario
        x0 = ", ".join(f"{n}={v:.4g}" for n, v in zip(self.system.state_names, self.x0, strict=True))
        return (
            f"{self.model.name}: road {getattr(self.disturbance, 'name', self.road_name)!r}, {s.duration:g} s at "
            f"Ts = {s.Ts:g} s, input hold {s.input_hold}, initial state {s.initial_state} ({x0})"
        )
