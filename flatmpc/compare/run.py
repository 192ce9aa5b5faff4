""":func:`compare`: several controllers on one scenario, each simulated and measured (package docstring)."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from flatmpc.compare.build import build_controller, check_run_fits
from flatmpc.compare.result import ComparisonResult, ControllerRun, RefusedController, StepTiming
from flatmpc.controllers.base import StepStatus
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.metrics import closed_loop_cost, compute_metrics
from flatmpc.simulation import SimulationOptions, SimulationResult
from flatmpc.uncertainty import plant_parameters_text

__all__ = ["DEFAULT_CONTROLLERS", "DEFAULT_INPUT_HOLD", "compare", "flat_input_along", "road_length"]

DEFAULT_CONTROLLERS: tuple[str, ...] = ("mpc-df", "nmpc-ipopt", "nmpc-sqp", "dfff", "passive")
"""The controllers ``flatmpc compare`` runs when none are named."""

DEFAULT_INPUT_HOLD: Literal["zoh", "inner_loop"] = "zoh"
"""The plant's input hold of ``flatmpc compare`` and ``flatmpc bench`` when none is named (one default,
so the two tables time the same thing)."""


def flat_input_along(maps: Any, result: SimulationResult) -> np.ndarray:
    """v_k = flat_input(x_k, u_k, dbar_k) along a logged run, shape (N, nu)."""
    N = result.n_steps
    n_orders = maps.n_dbar_orders
    if maps.n_dbar:
        if n_orders > result.d.shape[1]:
            raise ConfigurationError(
                f"the flatness maps need {n_orders} derivative orders of d, the log holds {result.d.shape[1]}."
            )
        dbar = result.d[:N, :n_orders, :].reshape(N, -1)  # derivative-major, as the maps want
    else:
        dbar = np.zeros((N, 0))
    fmap = maps.flat_input.map(N)
    p = np.tile(result.p.reshape(-1, 1), (1, N))
    v = fmap(result.x[:N].T, result.u.T, dbar.T, p)
    return np.asarray(v, dtype=float).reshape(-1, N).T


def compare(
    model: str | Path,
    controllers: Sequence[str] = DEFAULT_CONTROLLERS,
    road: str | None = None,
    *,
    duration: float | None = None,
    budget: float | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    options: SimulationOptions | None = None,
    progress: Any = None,
    input_hold: Literal["zoh", "inner_loop"] = DEFAULT_INPUT_HOLD,
    scenario: str | None = None,
    limits: Mapping[str, tuple[float, float]] | None = None,
    reference: Any = None,
    estimator: Any = None,
    sensors: Any = None,
    sensor_rate: float | None = None,
    plant_parameters: Mapping[str, Any] | None = None,
    x0: Mapping[str, float] | None = None,
    integrator: Literal["rk4", "cvodes"] = "rk4",
    substeps: int = 4,
) -> ComparisonResult:
    """Simulate each controller on the model's scenario and collect the comparison.

    Parameters
    ----------
    model : str or pathlib.Path
        Bundled model name (``"quarter_car"``) or a model file path.
    controllers : sequence of str
        Registry names (:func:`flatmpc.controllers.registry.controller_names`), all distinct.
    road : str or None
        Road name for :func:`flatmpc.roads.resolve_road` (None: the scenario's road, else zero).
    duration : float or None
        Simulated time [s] (None: the scenario's; with a ``road`` other than the scenario's, the
        road's natural length, :func:`flatmpc.roads.length.natural_duration`, said in the header).
    budget : float or None
        Real-time budget per step [s] for the over-budget share (None: the sample time).
    overrides : mapping of controller name to mapping, optional
        Extra factory keyword arguments per controller (e.g. ``{"nmpc-sqp": {"max_sqp_iter": 3}}``).
    options : SimulationOptions, optional
        Plant options (default: RK4 with 4 substeps, the scenario's input hold; divergence is
        recorded, not raised).
    progress : callable, optional
        Called with one line of text before each controller's build and run (``[i/n] name: building, then
        N steps ...``, so that a slow one is never silent), every few seconds of a long run (its step, the
        time so far and left at its pace, its slowest step: :class:`~flatmpc.simulation.progress.LoopProgress`)
        and one after it (its build and run times, step median and J); the CLI prints them. No time is guessed
        before a controller runs (controllers differ by 100x and more per step, MPC-DF against NMPC); a long run's
        own lines say the time left at its pace.
    input_hold : {"zoh", "inner_loop"}
        ``"zoh"`` (default): every controller drives the plant through a zero-order hold of u,
        the digital implementation for which NMPC solves the exact problem. ``"inner_loop"``:
        flat controllers (MPC-DF, DF-FF) hold v and their input map runs continuously; the
        others still hold u (the hold used is in each result's metadata).
    estimator, sensors, sensor_rate : optional
        An estimator between the sensors and every controller, its sensors and their rate
        (:meth:`flatmpc.experiment.Experiment.from_model`; None: the scenario's).
    plant_parameters : mapping of parameter name to value or dispersion, optional
        The plant's parameters (:mod:`flatmpc.uncertainty`; the controllers keep the model's;
        None: the scenario's).
    x0 : mapping of state name to value, optional
        The initial state's overrides (:meth:`flatmpc.experiment.Experiment.from_model`).
    integrator, substeps : optional
        The plant's integrator and RK4's substeps per Ts (default RK4 with 4; NMPC predicts with the same
        substeps): more where the run warns that RK4 is unstable on the box.

    Returns
    -------
    ComparisonResult
        A controller that refuses the configuration when it is built (a ConfigurationError, e.g.
        MPC-DF and a soft limit on a quantity nonlinear in the state) is not run: it is in
        ``refused`` with the error's message (``progress`` gets its line), and the others run.

    Raises
    ------
    UnknownOptionError
        A controller name is not registered (the message lists the valid ones), or an override
        names a controller not being compared, or an unknown option.
    OptionValueError
        A controller refuses an option value of ``overrides`` (it builds without them;
        :func:`flatmpc.compare.build.build_controller`).
    ConfigurationError
        No controllers, a repeated name, or an invalid duration/budget.
    """
    from flatmpc.controllers.registry import controller_names

    t_start = time.perf_counter()
    names = list(controllers)
    if not names:
        raise ConfigurationError("compare: no controllers given. Name at least one, e.g. 'mpc-df,passive'.")
    for n in names:
        if n not in controller_names():
            raise UnknownOptionError("controller", n, controller_names())
    if len(set(names)) != len(names):
        raise ConfigurationError(f"compare: each controller once, received {names}. Remove the repeats.")
    overrides = dict(overrides or {})
    for n in overrides:
        if n not in names:
            raise UnknownOptionError("controller with overrides", n, names, hint="Override only compared controllers.")
    if budget is not None and not (budget > 0 and math.isfinite(budget)):
        raise ConfigurationError(f"compare: budget must be a finite time > 0 [s], received {budget!r}.")

    from flatmpc.experiment import Experiment

    asked = scenario
    exp = Experiment.from_model(
        model, road=road, duration=duration, input_hold=input_hold, keep_going_on_divergence=True,
        scenario=scenario, command="compare", limits=limits, estimator=estimator, sensors=sensors,
        sensor_rate=sensor_rate, plant_parameters=plant_parameters, x0=x0, integrator=integrator, substeps=substeps,
    )
    length_note = None
    if road is not None and duration is None:
        exp, length_note = road_length(exp)
    if options is not None:
        exp = replace(exp, options=options)
    if reference is not None:  # every controller tracks it (their reference defaults to the scenario's)
        from flatmpc.references import check_reference_in_box

        check_reference_in_box(reference, exp.maps)  # unknown/missing outputs, outside the box: before any run
        exp = replace(exp, scenario=replace(exp.scenario, reference=reference))
    elif exp.scenario.reference is not None and exp.maps is not None:  # the scenario's own, as Experiment.run
        from flatmpc.references import check_reference_in_box

        check_reference_in_box(exp.scenario.reference, exp.maps, defined_only=True)
    loaded, system, scenario, maps, disturbance = exp.model, exp.system, exp.scenario, exp.maps, exp.disturbance
    road_name = exp.road_name
    Q = scenario.cost.Q_matrix(system.state_names) + 0.0
    R = scenario.cost.R_matrix(system.nu)
    W = dict(scenario.cost.quantities)
    scenario.cost.quantity_vector(system.quantity_names)  # unknown quantity names fail before any run
    tb = scenario.Ts if budget is None else float(budget)
    lim = exp.limits
    header = _header(exp, asked, overrides) + (() if length_note is None else (length_note,))
    if reference is not None:  # the scenario's description above speaks of its own reference, if any
        header += (f"reference {reference!r} (given: it replaces the scenario's)",)
    units = {n: s.unit for n, s in zip(system.state_names + system.input_names,
                                        (*system.states, *system.inputs), strict=True)}
    units.update({q.name: q.unit for q in system.quantities})
    units.update({s.name: s.unit for s in system.disturbances})

    runs = []
    refused: list[RefusedController] = []
    for i, n in enumerate(names):
        t0 = time.perf_counter()
        if progress is not None:
            steps = round(scenario.duration / scenario.Ts)
            progress(f"  [{i + 1}/{len(names)}] {n}: building, then {steps} steps ...")
        given = dict(overrides.get(n, {}))
        try:
            ctrl = build_controller(exp, n, given, given=given)
        except ConfigurationError as exc:  # this controller cannot do the configuration: the others still run
            if getattr(exc, "usage_error", False):
                raise
            refused.append(RefusedController(n, type(exc).__name__, " ".join(str(exc).split()), i))
            if progress is not None:
                progress(f"  [{i + 1}/{len(names)}] {refused[-1].line()}")
            continue
        t1 = time.perf_counter()
        if not runs:  # every run has the same steps: one that cannot fit is refused before the first
            check_run_fits(exp, ctrl)
        tag = f"  [{i + 1}/{len(names)}] {n}"
        result = exp.run(ctrl, progress=None if progress is None else (
            lambda r, tag=tag: progress(r.line(tag))))
        t2 = time.perf_counter()
        diverged = bool(result.metadata.get("diverged", False)) or any(e.kind == "divergence" for e in result.events)
        metrics = compute_metrics(result)
        cost = (closed_loop_cost(result, Q, R, v=flat_input_along(maps, result), quantity_weights=W,
                                 reference=scenario.reference, maps=maps)
                if result.n_steps else math.nan)
        counts = {s.name: int(np.sum(result.status == int(s))) for s in StepStatus}
        viol = lim.violations(result.x, result.u, result.q)
        estm = None
        if result.estimate is not None and result.n_steps:
            from flatmpc.estimation import estimation_metrics

            estm = estimation_metrics(result)
        run = ControllerRun(n, result, metrics, float(cost), StepTiming.of(result.step_time, tb), t1 - t0, t2 - t1,
                            diverged, counts, viol, estm)
        runs.append(run)
        if progress is not None:
            progress(f"  [{i + 1}/{len(names)}] {n}: built in {t1 - t0:.2f} s, ran {result.n_steps} steps in "
                     f"{t2 - t1:.2f} s, step median {1e3 * run.timing.median:.3f} ms, J = {cost:.6g}"
                     + (" (diverged)" if diverged else ""))
    tracking: tuple[tuple[str, Any], ...] = ()
    if scenario.reference is not None:
        from flatmpc.metrics import tracking_metrics

        tracking = tuple((r.name, tracking_metrics(r.result, scenario.reference, maps))
                         for r in runs if r.result.n_steps)
    return ComparisonResult(loaded.name, getattr(disturbance, "name", road_name), float(scenario.Ts),
                            float(scenario.duration), tuple(runs), time.perf_counter() - t_start, header, units,
                            scenario.reference, tracking, dict(lim.names), maps, tuple(refused))


def road_length(exp: Any) -> tuple[Any, str | None]:
    """A ``--road`` other than the scenario's without a duration: run the road's natural length
    (:func:`flatmpc.roads.length.natural_duration`), and the header line that says so."""
    from flatmpc.roads.length import SETTLE_S, natural_duration

    sc = exp.scenario
    own = sc.road if isinstance(sc.road, str) or sc.road is None else getattr(sc.road, "name", None)
    name = getattr(exp.disturbance, "name", exp.road_name)
    if exp.road_name == own or name == own:
        return exp, None
    nat = natural_duration(exp.disturbance)
    if nat is None:
        return exp, (f"duration {sc.duration:g} s: the scenario's (road {name!r} has no natural length; "
                     "--duration to change it)")
    end = nat - SETTLE_S
    nat = max(1, math.ceil(nat / sc.Ts - 1e-9)) * sc.Ts
    if abs(nat - sc.duration) <= 1e-9 * max(1.0, nat):
        return exp, None
    exp = replace(exp, scenario=replace(sc, duration=nat))
    return exp, (f"duration {nat:g} s: the natural length of road {name!r} (its events end at "
                 f"{end:.4g} s, plus {SETTLE_S:g} s to settle) instead of the scenario's "
                 f"{sc.duration:g} s; --duration to change it")


def _header(exp: Any, asked: str | None, overrides: Mapping[str, Mapping[str, Any]]) -> tuple[str, ...]:
    """Lines printed above the table: scenario, cost (with the horizons the overrides give), input hold, limits."""
    sc = exp.scenario
    own = [f"{n}: {o['Np']}" for n, o in overrides.items() if "Np" in o and o["Np"] != sc.Np]
    name = asked or next((k for k, v in exp.model.scenarios.items() if v is sc), None)
    name = name or exp.model.command_scenarios.get("compare") or "default"
    cost = sc.cost
    terms = [f"{k} {w:.4g}" for k, w in cost.Q.items() if w] + [f"{k} {w:.4g}" for k, w in cost.quantities.items()]
    r = np.atleast_1d(np.asarray(cost.R, dtype=float))
    est = ()
    if exp.options.estimator is not None:
        kind = getattr(exp.options.estimator, "kind", exp.options.estimator)
        sens = exp.options.sensors
        est = (f"estimator {kind} on the sensors {', '.join(sens.names)} at {sens.sample_rate(sc.Ts):g} Hz: the "
               "controllers read its estimate, not the plant's state and road",)
    line = plant_parameters_text(exp.system, sc.plant_parameters)  # the plant is not the model: said above every number
    plant = () if line is None else (line,)
    return (
        f"scenario {name!r}: {sc.description or 'no description'}",
        f"cost: sum over steps of {' + '.join(terms) or '0'} (weights on squared states/quantities) + "
        f"R {', '.join(f'{v:.4g}' for v in r)} on v^2; Np = {sc.Np}"
        + (f" ({', '.join(own)} by the overrides)" if own else ""),
        f"input hold {exp.options.input_hold} (u held over Ts unless a flat controller runs the inner loop); "
        f"limits: {exp.limits.describe()}",
        *plant,
        *est,
    )
