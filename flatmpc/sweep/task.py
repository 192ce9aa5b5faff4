"""One sweep row as one closed-loop run, with a per-process cache of experiments and controllers.

Call contract
-------------
``run_row(spec, row) -> dict`` never raises for a failing run: the record's ``outcome`` is
``"completed"``, ``"fell_back"`` (the run ended, but the controller did not choose the applied input
on many steps: more than 10 % of them fell back, or had their input replaced at a singular decoupling
or a non-finite u, :func:`~flatmpc.controllers.registry.fallback_warning` and
:func:`~flatmpc.controllers.registry.replaced_input_warning`, whose line is the ``message``; the
closed loop is not the controller's, as ``flatmpc simulate`` exits 1 on it), ``"diverged"`` (the
plant left the divergence limit or became non-finite: the run ends there, with the metrics of the
part before, ``steps`` the steps done, and the simulator's message) or ``"error"`` (with
``message``). ``fallback_steps`` and ``replaced_input_steps`` count those steps in every run. The
record holds the row's id, controller, sample, seed and axis values, the sampled plant parameters (``p_<name>``), peak
and RMS of every quantity (``<quantity>_peak``, ``<quantity>_rms``), the W_k comfort figure and
actuator energy (only where they apply: no such column for a model without a comfort quantity),
the closed-loop cost ``J`` (to the spec's reference; empty for a controller without v; with an
estimator, v is the one the applied input amounts to on the plant, ``flat_input(x, u, dbar)``, not
the controller's v of its estimate) and ``J_plant``, J with that v for every row (as
:func:`flatmpc.compare.compare` takes it: one scale for all controllers), per limited
input, state or quantity the samples beyond its limit and the largest excess
(``<name>_limit_violations``, ``<name>_limit_excess``), with an estimator (``estimator``: the
row's, ``"none"`` without) its estimation figures (``est_within_3sigma``, ``est_nees``,
``est_rms_<entry>``, ``estimator_step_median`` / ``_p99`` [s]), with a
``[reference]`` the peak and RMS tracking error of each flat output (``<output>_error_peak``,
``<output>_error_rms``, in its unit), the number of
samples outside the declared state and input ranges (``range_violations``), the step-time
median and p99 [s], and timing of the task itself (wall ``task_seconds``, CPU time of the worker
process ``task_cpu_seconds``, ``worker``). A value that is not finite is None (an empty CSV cell, a
Parquet null; :func:`~flatmpc.simulation.files.finite_json`), never NaN.

Caching: the module keeps, per process (so per Dask worker), the resolved
:class:`~flatmpc.experiment.Experiment` of each distinct experiment definition and the built
controller of each (model, scenario fields, controller, overrides; not the road, the plant
parameters or the noise, so one controller serves all of those): flatness derivation, QP setup and the
generation / compilation of C code happen once per worker, not per task (the compiled shared
objects also come from the on-disk cache, :mod:`flatmpc.compiled.codegen`). A controller is
``reset()`` by the simulator before every run, so reuse does not change results.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from flatmpc.errors import DivergenceError, reraise_interrupt
from flatmpc.simulation.files import finite_json
from flatmpc.sweep.sampling import Row
from flatmpc.sweep.spec import SpecError, SweepSpec, _plain

__all__ = ["APPLICABLE_METRICS", "CACHE_STATS", "build_controller", "build_experiment", "controller_overrides",
           "run_row"]

_MAX_CONTROLLERS = 64
_EXPERIMENTS: OrderedDict[str, Any] = OrderedDict()
_CONTROLLERS: OrderedDict[str, Any] = OrderedDict()
APPLICABLE_METRICS = ("comfort_wk_rms", "actuator_energy")
"""Metrics recorded only where they apply (finite): a non-suspension model has no W_k comfort column."""
CACHE_STATS = {"experiments_built": 0, "controllers_built": 0}
"""Builds made by this process (tests check that a worker builds each controller once)."""


def _experiment_def(spec: SweepSpec, values: Mapping[str, Any]) -> dict[str, Any]:
    road_opts = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("road.")}
    scen = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("scenario.")}
    plant = dict(spec.plant)
    plant.update({k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("plant.")})
    noise = spec.noise.describe() if spec.noise is not None else None
    noise_vals = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("noise.")}
    if noise_vals:
        noise = noise or {"noise_std": {}, "kind": "white", "bandwidth": None, "delay": 0, "seed": 0}
        for k, v in noise_vals.items():
            if k.startswith("std."):
                noise["noise_std"] = {**noise["noise_std"], k[4:]: v}
            elif k in ("delay", "bandwidth", "kind"):
                noise[k] = v
            else:
                raise SpecError(f"grid.noise.{k}: unknown noise key; valid: std.<signal>, delay, bandwidth, kind.")
    est = values.get("estimator", spec.estimator)
    est = None if est in (None, "none") else est
    return {"model": spec.model, "scenario_name": spec.scenario, "estimator": est,
            "estimator_options": dict(spec.estimator_options) if (spec.estimator_options and est) else None,
            "sensors": dict(spec.sensors) if (spec.sensors and est) else None,
            "sensor_rate": spec.sensor_rate if est else None,
            "duration": spec.duration, "Ts": spec.Ts, "input_hold": spec.input_hold,
            "road": values.get("road", spec.road), "road_options": road_opts, "scenario": scen, "plant": plant,
            "noise": noise, "reference": _plain(spec.reference) if spec.reference is not None else None}


def named_road(road: Any, model_name: str) -> str:
    """``road``, a scenario's road, as the name a sweep's ``road.<option>`` axes configure (without a ``road``
    axis or key); an object (or no road) has no options to set: SpecError."""
    from flatmpc.sweep.spec import SpecError

    if isinstance(road, str):
        return road
    what = "no road" if road is None else f"a {type(road).__name__} object"
    raise SpecError(f"road options apply to a named road (flatmpc.roads.make_road), and the scenario of {model_name!r} "
                    f"has {what}; name the road too (\"road\" = [\"bump\"] under [grid], or road = \"...\"), or "
                    "give the disturbance's options in the model file.")


def build_experiment(definition: Mapping[str, Any]) -> Any:
    """The Experiment of one experiment definition (see :func:`_experiment_def`), uncached."""
    from flatmpc.experiment import Experiment
    from flatmpc.roads import make_road
    from flatmpc.uncertainty import MeasurementModel

    d = definition
    road = d["road"]
    if d["road_options"]:
        if road is None:  # the scenario's own road
            from flatmpc.experiment import default_scenario
            from flatmpc.model_loader import load_model

            lm = load_model(d["model"])
            road = named_road((lm.select_scenario(d["scenario_name"]) or default_scenario(lm.system)).road,
                              lm.name)
        road = make_road(road, **d["road_options"])
    meas = None
    if d["noise"] is not None:
        n = dict(d["noise"])
        n.pop("seed", None)
        meas = MeasurementModel(n["noise_std"], kind=n["kind"], bandwidth=n["bandwidth"], delay=n["delay"])
    est = d.get("estimator")
    if est is not None and d.get("estimator_options"):
        from flatmpc.model_loader import load_model
        from flatmpc.sweep.spec import estimator_options_from

        est = estimator_options_from(d["estimator_options"], est, load_model(d["model"]).system.disturbance_names)
    exp = Experiment.from_model(
        d["model"], scenario=d["scenario_name"], road=road, duration=d["duration"], Ts=d["Ts"],
        input_hold=d["input_hold"], plant_parameters=d["plant"], measurement=meas,
        estimator=est, sensors=d.get("sensors"), sensor_rate=d.get("sensor_rate"),
    )
    changes = dict(d["scenario"])
    if d["scenario"]:
        import dataclasses

        valid = [f.name for f in dataclasses.fields(exp.scenario)]
        for k in d["scenario"]:
            if k not in valid:
                from flatmpc.errors import UnknownOptionError

                raise UnknownOptionError("Scenario field in a sweep axis", k, valid)
    if d.get("reference") is not None:  # the spec's [reference]: what every controller tracks
        from flatmpc.references import Setpoint

        changes["reference"] = Setpoint({k: [tuple(p) for p in v] for k, v in d["reference"].items()})
    if changes:
        sc = replace(exp.scenario, **changes)
        opts = replace(exp.options, input_hold=sc.input_hold)
        exp = replace(exp, scenario=sc, options=opts,
                      x0=sc.initial_state_vector(exp.system, exp.maps, exp.disturbance))
    return exp


def controller_overrides(exp: Any, controller: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """The registry overrides of ``controller`` from a row's ``<controller>.<option>[.<key>...]`` values.

    A nested key updates one entry of the option's mapping, starting from the scenario's
    ``controller_options[controller][option]`` (so the other entries keep their values).
    """
    out: dict[str, Any] = {}
    base = exp.scenario.controller_options.get(controller, {})
    for k, v in values.items():
        pre, _, rest = k.partition(".")
        if pre != controller:
            continue
        opt, _, sub = rest.partition(".")
        if not sub:
            out[opt] = v
            continue
        cur = out.get(opt)
        if cur is None:
            cur = dict(base.get(opt) or {})
        node = cur
        parts = sub.split(".")
        for part in parts[:-1]:
            node[part] = dict(node.get(part) or {})
            node = node[part]
        node[parts[-1]] = v
        out[opt] = cur
    return out


def _cached(cache: OrderedDict[str, Any], key: str, build: Any, stat: str, limit: int) -> Any:
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    obj = build()
    CACHE_STATS[stat] += 1
    cache[key] = obj
    while len(cache) > limit:
        cache.popitem(last=False)
    return obj


def _experiment(spec: SweepSpec, values: Mapping[str, Any]) -> tuple[str, Any]:
    d = _experiment_def(spec, values)
    key = json.dumps(_plain(d), sort_keys=True, default=repr)
    return key, _cached(_EXPERIMENTS, key, lambda: build_experiment(d), "experiments_built", 16)


def build_controller(spec: SweepSpec, row: Row) -> tuple[Any, Any]:
    """The (cached) Experiment and controller of a row."""
    values = row.value_map
    _, exp = _experiment(spec, values)
    ov = controller_overrides(exp, row.controller, values)
    # what a controller is built from: the model, the scenario's controller-facing fields and the
    # overrides; not the road, plant parameters or noise (one controller serves all of those)
    d = _experiment_def(spec, values)
    ident = {k: d[k] for k in ("model", "scenario_name", "duration", "Ts", "input_hold", "scenario", "reference")}
    ckey = json.dumps([_plain(ident), row.controller, _plain(ov)], sort_keys=True, default=repr)
    ctrl = _cached(_CONTROLLERS, ckey, lambda: exp.make_controller(row.controller, **ov), "controllers_built",
                   _MAX_CONTROLLERS)
    return exp, ctrl


def _scalar(v: Any) -> Any:
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    return json.dumps(_plain(v), default=repr)


def run_row(spec: SweepSpec, row: Row) -> dict[str, Any]:
    """Run one row and return its record (module docstring)."""
    t0, c0 = time.perf_counter(), time.process_time()
    rec: dict[str, Any] = {"row_id": row.row_id, "controller": row.controller, "sample": row.sample, "seed": row.seed}
    rec.update({k: _scalar(v) for k, v in row.values})
    rec.setdefault("estimator", spec.estimator or "none")
    try:
        exp, ctrl = build_controller(spec, row)
        realization = exp.realize(row.seed, dict(row.quantiles) or None)
        rec.update({f"p_{k}": v for k, v in realization.sampled.items()})
        try:
            res = exp.run(ctrl, realization=realization)
            rec["outcome"], rec["message"] = "completed", ""
            why = _not_its_own(row.controller, res)
            if why:
                rec["outcome"], rec["message"] = "fell_back", why
        except DivergenceError as e:  # the run ends where the plant leaves the divergence limit
            reraise_interrupt(e)
            res = e.result
            rec["outcome"], rec["message"] = "diverged", " ".join(str(e).split())
        rec.update(_metrics(exp, res))
    except Exception as e:  # a failing run is a row, not a failed sweep
        reraise_interrupt(e)
        rec["outcome"] = "error"
        rec["message"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
    rec["worker"] = f"{os.uname().nodename}:{os.getpid()}"
    rec["task_seconds"] = time.perf_counter() - t0
    rec["task_cpu_seconds"] = time.process_time() - c0
    return finite_json(rec)  # a non-finite value is an empty cell (CSV) / null (Parquet), never NaN text


def _not_its_own(name: str, res: Any) -> str:
    """The line saying the controller did not choose the applied input on many of the run's steps, or ""."""
    from flatmpc.controllers.registry import fallback_warning, replaced_input_warning

    return fallback_warning(name, res.events, res.n_steps) or replaced_input_warning(name, res.events,
                                                                                     res.n_steps) or ""


def _step_counts(res: Any) -> dict[str, int]:
    """Steps that fell back, and steps whose input was replaced (the registry's event kinds)."""
    from flatmpc.controllers.registry import REPLACED_KINDS, steps_with

    return {"fallback_steps": len(steps_with(res.events, ("fallback",))),
            "replaced_input_steps": len(steps_with(res.events, REPLACED_KINDS))}


def _metrics(exp: Any, res: Any) -> dict[str, Any]:
    from flatmpc.metrics import closed_loop_cost, compute_metrics

    out: dict[str, Any] = {"steps": res.n_steps, **_step_counts(res)}
    if res.n_steps == 0:
        return out
    m = compute_metrics(res)
    for s in m.quantities:
        out[f"{s.name}_peak"] = s.peak
        out[f"{s.name}_rms"] = s.rms
    for k in APPLICABLE_METRICS:  # NaN (W_k comfort of a non-suspension model): the metric does not apply
        val = getattr(m, k)
        if val is not None and math.isfinite(val):
            out[k] = val
    cost = exp.scenario.cost
    ref = exp.scenario.reference
    v_plant = None
    if exp.maps is not None:
        from flatmpc.compare import flat_input_along

        try:
            v_plant = flat_input_along(exp.maps, res)
            out["J_plant"] = closed_loop_cost(res, dict(cost.Q), cost.R, v=v_plant,
                                              quantity_weights=dict(cost.quantities), reference=ref,
                                              maps=exp.maps if ref is not None else None)
        except Exception as e:  # maps that cannot be evaluated along the log: no J_plant
            reraise_interrupt(e)
    try:
        v = v_plant if res.estimate is not None else None  # the controller's v is of its estimate, not the plant
        out["J"] = closed_loop_cost(res, dict(cost.Q), cost.R, v=v, quantity_weights=dict(cost.quantities),
                                    reference=ref, maps=exp.maps if ref is not None else None)
    except Exception as e:  # no v (a baseline): J is not defined for it (an empty cell)
        reraise_interrupt(e)
        out["J"] = None
    if ref is not None and exp.maps is not None:
        from flatmpc.metrics.tracking import tracking_errors

        y, yr = tracking_errors(res, ref, exp.maps)
        e = y - yr
        for i, name in enumerate(exp.system.output_names):
            out[f"{name}_error_peak"] = float(np.max(np.abs(e[:, i])))
            out[f"{name}_error_rms"] = float(np.sqrt(np.mean(e[:, i] ** 2)))
    for name, (count, excess) in exp.limits.violations(res.x, res.u, res.q).items():
        out[f"{name}_limit_violations"] = count
        out[f"{name}_limit_excess"] = excess
    if res.estimate is not None:
        from flatmpc.estimation import estimation_metrics

        em = estimation_metrics(res)
        out["est_within_3sigma"] = em.within_3sigma_all
        out["est_nees"] = em.nees
        out.update({f"est_rms_{k}": v for k, v in em.rms.items()})
        out["estimator_step_median"] = em.step_median
        out["estimator_step_p99"] = em.step_p99
    sysm = exp.system
    lo = np.array([s.range[0] for s in sysm.states])
    hi = np.array([s.range[1] for s in sysm.states])
    ulo = np.array([s.range[0] for s in sysm.inputs])
    uhi = np.array([s.range[1] for s in sysm.inputs])
    xv = np.any((res.x[:-1] < lo) | (res.x[:-1] > hi), axis=1)
    uv = np.any((res.u < ulo) | (res.u > uhi), axis=1)
    out["range_violations"] = int(np.count_nonzero(xv | uv))
    out["step_time_median"] = float(np.median(res.step_time))
    out["step_time_p99"] = float(np.percentile(res.step_time, 99))
    out["run_seconds"] = res.metadata.get("wall_time")
    return out
