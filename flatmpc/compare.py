"""Run several controllers on one scenario and compare them: metrics, closed-loop cost, step time.

Call contract
-------------
::

    res = compare("quarter_car", ["mpc-df", "nmpc-ipopt", "nmpc-sqp", "dfff", "passive"], road="paper")
    print(res.table())
    res.write("results/")          # <stem>.json, <stem>.csv, <stem>_trajectories.png

Every controller is built from the model's ``scenario()`` through the registry
(:func:`flatmpc.controllers.registry.make_controller`), so all of them share Ts, Np, the cost
(Q, R) and the v bounds, and is simulated on the same road, duration and initial state with the
same plant (:func:`flatmpc.simulation.simulate`, RK4 with 4 substeps, zero-order hold).

Per controller the comparison records

* the metrics of :func:`flatmpc.metrics.compute_metrics` (peak and RMS of every performance
  quantity of the model, for the quarter car the paper's four plus actuator force, power and
  wheel acceleration; the ISO 2631-1 W_k-weighted RMS of the chassis acceleration; actuator
  energy);
* the closed-loop cost ``J = sum_k x_k' Q x_k + v_k' R v_k + q_k' W q_k`` (with a reference,
  ``compare(reference=...)`` or the scenario's, the errors x_k - x_ref,k and v_k - v_ref,k are
  weighed, and each run's tracking metrics are kept in ``ComparisonResult.tracking``)
  (:func:`flatmpc.metrics.closed_loop_cost`) with the scenario's Q, R and quantity weights W
  (``CostWeights.quantities``, on the quantities logged at (x_k, u_k, d_k)), where
  v_k = ``flat_input(x_k, u_k, dbar_k)`` is computed from the logged state, input and road for
  **every** controller (for MPC-DF and NMPC this equals their own v at the sample; for passive
  or DF-FF it is the v their input amounts to), so J puts all on one scale;
* the controller time per step measured by the simulator: median, 99th percentile, maximum and
  the share of steps over the real-time budget (default Ts);
* the wall time of building the controller and of the run, and the step statuses and events;
* with an estimator (``compare(estimator="ekf")``, the scenario's), the estimation metrics of
  :func:`flatmpc.estimation.estimation_metrics` (RMS error per estimated entry, the share within
  3 sigma, NEES) and the estimator's own step time, reported apart from the controller's.

A run that diverges is kept up to the divergence (``keep_going_on_divergence``) and marked.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from flatmpc.controllers.base import StepStatus
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.metrics import Metrics, closed_loop_cost, compute_metrics
from flatmpc.simulation import SimulationOptions, SimulationResult
from flatmpc.simulation.files import atomic_write_text, finite_json

__all__ = ["DEFAULT_CONTROLLERS", "ComparisonResult", "ControllerRun", "StepTiming", "compare", "road_length"]

DEFAULT_CONTROLLERS: tuple[str, ...] = ("mpc-df", "nmpc-ipopt", "nmpc-sqp", "dfff", "passive")
"""The controllers ``flatmpc compare`` runs when none are named."""

DEFAULT_INPUT_HOLD: Literal["zoh", "inner_loop"] = "zoh"
"""The plant's input hold of ``flatmpc compare`` and ``flatmpc bench`` when none is named (one default,
so the two tables time the same thing)."""


@dataclass(frozen=True)
class StepTiming:
    """Per-step controller time of one run [s] (as measured by the simulator around ``step``).

    Attributes
    ----------
    median, p99, max : float
        Median, 99th percentile and maximum step time [s].
    over_budget : float
        Share of steps (0..1) that took longer than ``budget``.
    budget : float
        The real-time budget [s] (the sample time unless told otherwise).
    """

    median: float
    p99: float
    max: float
    over_budget: float
    budget: float

    @classmethod
    def of(cls, step_time: np.ndarray, budget: float) -> StepTiming:
        """Statistics of an array of step times [s]."""
        st = np.asarray(step_time, dtype=float)
        if st.size == 0:
            return cls(math.nan, math.nan, math.nan, math.nan, budget)
        return cls(float(np.median(st)), float(np.percentile(st, 99)), float(np.max(st)),
                   float(np.mean(st > budget)), float(budget))


@dataclass(frozen=True, eq=False)
class ControllerRun:
    """One controller's run in a comparison.

    Attributes
    ----------
    name : str
        Registry name of the controller (``"nmpc-ipopt"``).
    result : SimulationResult
        The closed-loop log (truncated before a divergence).
    metrics : Metrics
        :func:`flatmpc.metrics.compute_metrics` of the log.
    cost : float
        Closed-loop cost J with the scenario's Q and R (module docstring).
    timing : StepTiming
        Per-step controller time.
    build_seconds, run_seconds : float
        Wall time of constructing the controller and of the simulation [s].
    diverged : bool
        The run left the plant's divergence limit (the log stops there).
    status_counts : mapping of str to int
        Number of steps per :class:`~flatmpc.controllers.base.StepStatus` name.
    violations : mapping of str to (int, float)
        Per limited input, state or quantity: the number of logged samples beyond its limit and
        the largest excess [its unit] (:meth:`flatmpc.scenario.Limits.violations`).
    estimation : EstimationMetrics or None
        With an estimator: its errors and step time (:func:`flatmpc.estimation.estimation_metrics`).
    """

    name: str
    result: SimulationResult
    metrics: Metrics
    cost: float
    timing: StepTiming
    build_seconds: float
    run_seconds: float
    diverged: bool
    status_counts: Mapping[str, int] = field(default_factory=dict)
    violations: Mapping[str, tuple[int, float]] = field(default_factory=dict)
    estimation: Any = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (no time series)."""
        tm = self.timing
        extra = {} if self.estimation is None else {"estimation": self.estimation.as_dict()}
        return {**extra,
            "controller": self.name,
            "metrics": self.metrics.as_dict(),
            "closed_loop_cost": float(self.cost),
            "step_time_s": {"median": tm.median, "p99": tm.p99, "max": tm.max, "budget": tm.budget},
            "share_over_budget": tm.over_budget,
            "build_s": self.build_seconds,
            "run_s": self.run_seconds,
            "diverged": self.diverged,
            "n_steps": int(self.result.n_steps),
            "status_counts": dict(self.status_counts),
            "limit_violations": {k: {"count": c, "largest_excess": e} for k, (c, e) in self.violations.items()},
            "events": [{"step": e.step, "time": e.time, "kind": e.kind, "message": e.message}
                       for e in self.result.events[:50]],
            "n_events": len(self.result.events),
        }


@dataclass(frozen=True, eq=False)
class ComparisonResult:
    """All runs of one comparison (see the module docstring).

    Attributes
    ----------
    model : str
        Model name.
    road : str
        Road name.
    Ts, duration : float
        Sample time and simulated time [s].
    runs : tuple of ControllerRun
        In the order the controllers were given.
    wall_seconds : float
        Wall time of the whole comparison [s] (derivation, builds and runs).
    """

    model: str
    road: str
    Ts: float
    duration: float
    runs: tuple[ControllerRun, ...]
    wall_seconds: float
    header: tuple[str, ...] = ()
    limit_units: Mapping[str, str] = field(default_factory=dict)
    reference: Any = None
    tracking: tuple[tuple[str, Any], ...] = ()
    limits: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    maps: Any = None

    def run(self, name: str) -> ControllerRun:
        """The run of one controller by name."""
        for r in self.runs:
            if r.name == name:
                return r
        raise UnknownOptionError("controller in this comparison", name, [r.name for r in self.runs])

    def rows(self) -> list[tuple[str, str, list[float | None]]]:
        """``(metric, unit, value per run)`` in display order: metrics, cost, timing."""
        names: list[tuple[str, str]] = []
        values: dict[tuple[str, str], list[float | None]] = {}
        skip = _duplicate_input_rows(self.runs[0].result) if self.runs else set()
        for i, r in enumerate(self.runs):
            for metric, unit, val in r.metrics.rows():
                if metric in skip:
                    continue
                key = (metric, unit)
                if key not in values:
                    names.append(key)
                    values[key] = [None] * len(self.runs)
                values[key][i] = val
        out = [(m, u, values[(m, u)]) for m, u in names]
        limited = list(self.runs[0].violations) if self.runs else []
        for k in limited:
            out.append((f"limit violations {k}", "steps",
                        [float(r.violations[k][0]) if k in r.violations else None for r in self.runs]))
            out.append((f"largest excess {k}", self.limit_units.get(k, ""),
                        [r.violations[k][1] if k in r.violations else None for r in self.runs]))
        out.append(("closed-loop cost J", "-", [r.cost for r in self.runs]))
        out.append(("step time median", "ms", [1e3 * r.timing.median for r in self.runs]))
        out.append(("step time p99", "ms", [1e3 * r.timing.p99 for r in self.runs]))
        out.append(("step time max", "ms", [1e3 * r.timing.max for r in self.runs]))
        budget_ms = 1e3 * (self.runs[0].timing.budget if self.runs else self.Ts)
        out.append((f"steps over {budget_ms:g} ms budget", "%", [100.0 * r.timing.over_budget for r in self.runs]))
        out.append(("fallback steps", "-", [float(r.status_counts.get("FALLBACK", 0)) for r in self.runs]))
        if any(r.estimation is not None for r in self.runs):
            ests = [r.estimation for r in self.runs]
            names = next(e for e in ests if e is not None).rms
            units = dict(self.limit_units)
            for k in names:
                out.append((f"estimation error rms {k}", units.get(k, ""),
                            [None if e is None else e.rms.get(k) for e in ests]))
            out.append(("estimate within 3 sigma", "%", [None if e is None else 100.0 * e.within_3sigma_all
                                                          for e in ests]))
            out.append(("estimator step median", "ms", [None if e is None else 1e3 * e.step_median for e in ests]))
            out.append(("estimator step p99", "ms", [None if e is None else 1e3 * e.step_p99 for e in ests]))
        return out

    def table(self) -> str:
        """One aligned text table: a row per metric, a column per controller."""
        head = ["metric", "unit", *[r.name + (" (diverged)" if r.diverged else "") for r in self.runs]]
        body = [[m, u, *[_fmt(v) for v in vals]] for m, u, vals in self.rows()]
        widths = [max(len(row[j]) for row in [head, *body]) for j in range(len(head))]

        def line(row: list[str]) -> str:
            cells = enumerate(zip(row, widths, strict=True))
            return "  ".join(c.ljust(w) if j < 2 else c.rjust(w) for j, (c, w) in cells)

        title = (f"{self.model}: road {self.road!r}, {self.duration:g} s at Ts = {1e3 * self.Ts:g} ms; "
                 f"comparison wall time {self.wall_seconds:.1f} s")
        return "\n".join([title, *self.header, line(head), line(["-" * w for w in widths]), *[line(b) for b in body]])

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary of the comparison."""
        return {"model": self.model, "road": self.road, "Ts": self.Ts, "duration": self.duration,
                "wall_s": self.wall_seconds, "header": list(self.header),
                "controllers": [r.as_dict() for r in self.runs]}

    def write(self, out_dir: str | Path, *, plots: bool = True) -> list[Path]:
        """Write ``<stem>.json``, ``<stem>.csv`` and (``plots``) ``<stem>_trajectories.png`` into out_dir.

        ``<stem>`` is ``compare_<model>_<road>``. Returns the written paths.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        stem = f"compare_{_slug(self.model)}_{_slug(self.road)}"
        paths = [out / f"{stem}.json", out / f"{stem}.csv"]
        text = json.dumps(finite_json(self.as_dict()), indent=2, default=_json_default, allow_nan=False) + "\n"
        buf = io.StringIO(newline="")
        w = csv.writer(buf)
        w.writerow(["metric", "unit", *[r.name for r in self.runs]])
        for m, u, vals in self.rows():  # no value (or a non-finite one): an empty cell
            w.writerow([m, u, *["" if v is None or not math.isfinite(float(v)) else repr(float(v)) for v in vals]])
        atomic_write_text(paths[0], text)  # whole files or none (a full disk keeps the old ones)
        atomic_write_text(paths[1], buf.getvalue())
        if plots:
            paths.append(self.plot(out / f"{stem}_trajectories.png"))
        return paths

    def plot(self, path: str | Path) -> Path:
        """Every controller's trajectories overlaid, saved as PNG (:func:`flatmpc.plotting.plot_runs`): the
        flat outputs and their setpoint / plan when there is a reference, every quantity and input once,
        the limits, the disturbance as the model names it."""
        from flatmpc.plotting import plot_runs

        if not self.runs:
            raise ConfigurationError("ComparisonResult.plot: no runs to plot. Compare at least one controller.")
        return plot_runs([(r.name, r.result) for r in self.runs], path, maps=self.maps, reference=self.reference,
                         limits=self.limits, profile=self.road)


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if not math.isfinite(v):
        return str(v)
    a = abs(v)
    return f"{v:.4g}" if (a == 0 or 1e-3 <= a < 1e5) else f"{v:.3e}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "x"


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def _flat_v(maps: Any, result: SimulationResult) -> np.ndarray:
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
        Called with one line of text after each controller's run, ``[i/n]`` and the time left
        (the CLI prints it).
    input_hold : {"zoh", "inner_loop"}
        ``"zoh"`` (default): every controller drives the plant through a zero-order hold of u,
        the digital implementation for which NMPC solves the exact problem. ``"inner_loop"``:
        flat controllers (MPC-DF, DF-FF) hold v and their input map runs continuously; the
        others still hold u (the hold used is in each result's metadata).
    estimator, sensors, sensor_rate : optional
        An estimator between the sensors and every controller, its sensors and their rate
        (:meth:`flatmpc.experiment.Experiment.from_model`; None: the scenario's).

    Returns
    -------
    ComparisonResult

    Raises
    ------
    UnknownOptionError
        A controller name is not registered (the message lists the valid ones), or an override
        names a controller not being compared.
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
        sensor_rate=sensor_rate,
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
    loaded, system, scenario, maps, disturbance = exp.model, exp.system, exp.scenario, exp.maps, exp.disturbance
    road_name = exp.road_name
    Q = scenario.cost.Q_matrix(system.state_names) + 0.0
    R = scenario.cost.R_matrix(system.nu)
    W = dict(scenario.cost.quantities)
    scenario.cost.quantity_vector(system.quantity_names)  # unknown quantity names fail before any run
    tb = scenario.Ts if budget is None else float(budget)
    lim = exp.limits
    header = _header(exp, asked) + (() if length_note is None else (length_note,))
    units = {n: s.unit for n, s in zip(system.state_names + system.input_names,
                                        (*system.states, *system.inputs), strict=True)}
    units.update({q.name: q.unit for q in system.quantities})
    units.update({s.name: s.unit for s in system.disturbances})

    runs = []
    t_runs = time.perf_counter()
    for i, n in enumerate(names):
        t0 = time.perf_counter()
        ctrl = exp.make_controller(n, **dict(overrides.get(n, {})))
        t1 = time.perf_counter()
        result = exp.run(ctrl)
        t2 = time.perf_counter()
        diverged = bool(result.metadata.get("diverged", False)) or any(e.kind == "divergence" for e in result.events)
        metrics = compute_metrics(result)
        cost = (closed_loop_cost(result, Q, R, v=_flat_v(maps, result), quantity_weights=W,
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
            done, left = time.perf_counter() - t_runs, len(names) - i - 1
            progress(f"  [{i + 1}/{len(names)}] {n}: built in {t1 - t0:.2f} s, ran {result.n_steps} steps in "
                     f"{t2 - t1:.2f} s, step median {1e3 * run.timing.median:.3f} ms, J = {cost:.6g}"
                     + (" (diverged)" if diverged else "")
                     + (f"; about {max(1.0, done / (i + 1) * left):.0f} s left" if left else ""))
    tracking: tuple[tuple[str, Any], ...] = ()
    if scenario.reference is not None:
        from flatmpc.metrics import tracking_metrics

        tracking = tuple((r.name, tracking_metrics(r.result, scenario.reference, maps))
                         for r in runs if r.result.n_steps)
    return ComparisonResult(loaded.name, getattr(disturbance, "name", road_name), float(scenario.Ts),
                            float(scenario.duration), tuple(runs), time.perf_counter() - t_start, header, units,
                            scenario.reference, tracking, dict(lim.names), maps)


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


def _header(exp: Any, asked: str | None) -> tuple[str, ...]:
    """Lines printed above the table: scenario, cost, input hold, limits."""
    sc = exp.scenario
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
    return (
        f"scenario {name!r}: {sc.description or 'no description'}",
        f"cost: sum over steps of {' + '.join(terms) or '0'} (weights on squared states/quantities) + "
        f"R {', '.join(f'{v:.4g}' for v in r)} on v^2; Np = {sc.Np}",
        f"input hold {exp.options.input_hold} (u held over Ts unless a flat controller runs the inner loop); "
        f"limits: {exp.limits.describe()}",
        *est,
    )


def _duplicate_input_rows(result: SimulationResult) -> set[str]:
    """Metric rows of inputs whose log equals a quantity's (e.g. FA and actuator_force): listed once."""
    out: set[str] = set()
    for i, name in enumerate(result.input_names):
        for j in range(result.q.shape[1]):
            if result.q.shape[0] and np.array_equal(result.u[:, i], result.q[:, j]):
                out.update({f"peak {name}", f"rms {name}"})
                break
    return out
