"""Running a bench: every row built, run 0 instrumented, the timed runs interleaved.

Call contract
-------------
::

    report = run_bench(["mpc-df", "mpc-df@solver=daqp", "nmpc-ipopt"], repeat=3)
    print(report.table())            # per configuration: median/p90/p99/max/mean, share over the
    report.write_json("out.json")    # deadline, speed-up vs NMPC-IPOPT, breakdown, check, machine
    report.passed                    # every configuration passed its correctness check

Protocol
--------
1. One :class:`~flatmpc.experiment.Experiment` per (scenario, hold) of the rows (the bench's
   scenario: ``BenchOptions.scenario``, else the model's bench default; a row's ``scenario=``
   wins; ``steps``
   shortens it to ``steps * Ts``); divergence is recorded, not raised. ``box=binding`` rows get
   their v limits (:func:`flatmpc.bench.qp_cases.binding_bounds`) before any timing.
2. Every controller is built first (an unknown name or option fails before any run).
3. Run 0 of each case is *instrumented*: a thin wrapper reads the controller's own per-step
   figures after each step (MPC-DF ``timing``: map, g update, solve, input map [s], built for
   this run with ``profile=True`` when MPC-DF has that option; NMPC ``last_solver_time`` [s]
   and ``last_iterations``). Its closed-loop metrics are the case's first-repeat metrics. Its
   whole-step times are kept apart (``instrumented``), because the wrapper and the profiling
   clock reads add to each step.
4. Runs 1..``repeat`` are the timed ones, bare controllers, right after the row's run 0 (rows one
   after another, so that an interrupt keeps every finished row; a row whose run 0 goes over
   :attr:`BenchOptions.row_budget` is stopped there and skipped with its step time, and a row
   gets only as many timed runs, at least one, as fit in the budget beside its run 0).
   Whole-step time per step is the simulator's ``step_time`` (``perf_counter_ns`` around
   ``controller.step``: measurement in, u out); the first ``warmup`` steps of every run are
   dropped (default none: whole runs) and the rest pooled.
5. Under ``hold=inner_loop`` the plant, not the controller, evaluates the input map
   ``u = input_map(x, v, dbar)`` at every RK4 stage (``4 * substeps + 1`` evaluations per step,
   inside the plant's own CasADi step function, where they cannot be timed apart). After each
   timed run the bench replays them: per step, that many evaluations of the maps' input map
   through a :class:`~flatmpc.compiled.fast.FastFunction` in the row's FastFunction mode at the
   logged (x_k, v_k, dbar_k), timed together with ``perf_counter_ns``; this time is added to
   the step time of the same step, and ``inner_loop_input_map`` holds it alone. The row's
   ``step`` statistics are then the controller's cost under that hold.
6. Statistics per case (:class:`~flatmpc.bench.report.StepStats`): median, p90, p99, max,
   mean [s], share of steps above the deadline (default Ts); the speed-up against NMPC-IPOPT is
   the ratio of the pooled medians of an ``"nmpc-ipopt"`` row (no implementation overrides) of the
   same configuration and the case, both measured in this run (its spread over the repeats is the
   range of the per-repeat ratios): the same scenario and road (a row ``mpc-df@scenario=default``
   against ``nmpc-ipopt@scenario=default``) and the same problem (:data:`~flatmpc.bench.specs.
   PROBLEM_KEYS`: ``mpc-df@Np=20`` against ``nmpc-ipopt@Np=20``; Np and Ts compared as run, so a
   row that overrides them with the scenario's values meets the plain row); '-' without one.
   The row's closed-loop cost J is run 0's, the number ``flatmpc compare`` prints
   (:func:`flatmpc.bench.cost.run_cost`).

The correctness check is in :mod:`flatmpc.bench.checks`.
"""

from __future__ import annotations

import datetime as _dt
import gc
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.bench.checks import FALLBACK_FAIL_SHARE, check_case, closed_loop_figures, compare_figures, load_reference
from flatmpc.bench.cost import run_cost
from flatmpc.bench.instrument import BREAKDOWN_NAMES, Instrumented, OverBudgetError, backend_of, fast_mode_of
from flatmpc.bench.report import BenchReport, CaseResult, StepStats
from flatmpc.bench.rows import BoxCounter, CStepBoxCounter, InnerLoopTimer, RowExperiments, stdout_to_devnull
from flatmpc.bench.specs import PROBLEM_KEYS, BenchOptions, CaseSpec, expand_specs, reference_spec
from flatmpc.bench.specs import option_fields as _option_fields
from flatmpc.bench.targets import Target, evaluate_targets, target_specs
from flatmpc.controllers.base import Controller, StepStatus
from flatmpc.controllers.registry import REPLACED_KINDS, steps_with
from flatmpc.errors import ConfigurationError, FlatMPCError, UnknownOptionError, is_interrupt
from flatmpc.simulation.loop import WARNING_EVENTS

__all__ = ["BREAKDOWN_NAMES", "bench_scenario_name", "run_bench"]

# ---------------------------------------------------------------------------- running
def _engine_of(ctrl: Any) -> str | None:
    """Where a controller's step runs (``"c"``, ``"python"``), for controllers that say (MPC-DF's ``engine``)."""
    e = getattr(ctrl, "engine", None)
    return e if isinstance(e, str) else None


def _int_or_none(v: Any) -> int | None:
    return int(v) if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else None


@dataclass
class _Case:
    spec: CaseSpec
    exp: Any
    ctrl: Controller
    instr_ctrl: Controller
    build_s: float
    timed: bool
    hold: str
    run_s: float = 0.0
    figures: dict[str, float] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    fallbacks: int = 0
    cost: float = math.nan
    diverged: bool = False
    status_counts: dict[str, int] = field(default_factory=dict)
    replaced: int = 0
    instr: Instrumented | None = None
    instr_times: np.ndarray | None = None
    times: list[np.ndarray] = field(default_factory=list)
    inner_times: list[np.ndarray] = field(default_factory=list)
    est_times: list[np.ndarray] = field(default_factory=list)
    repeat_diffs: list[float] = field(default_factory=list)
    repeat_msgs: list[str] = field(default_factory=list)
    box_share: float | None = None
    inner: InnerLoopTimer | None = None
    warnings: tuple[str, ...] = ()


def _record_run(case: _Case, result: Any) -> tuple[dict[str, float], dict[str, str]]:
    diverged = bool(result.metadata.get("diverged", False)) or any(e.kind == "divergence" for e in result.events)
    case.diverged = case.diverged or diverged
    return closed_loop_figures(result) if result.n_steps else ({}, {})


def _run_row(c: _Case, run: Callable[[_Case, Any], Any], opts: BenchOptions,
             say: Callable[[str], None], optional: bool = False) -> str | None:
    """Run 0 of a row (instrumented, stopped at the row budget) and its timed runs; the reason it was
    dropped (over the budget; a row of a set whose closed loop diverged on this scenario), or None."""
    counter: BoxCounter | CStepBoxCounter | None = None
    if c.spec.row.get("box") == "binding" and getattr(c.instr_ctrl, "engine", None) == "c":
        counter = CStepBoxCounter(c.instr_ctrl)
        c.instr_ctrl.step = counter  # type: ignore[method-assign]
    elif c.spec.row.get("box") == "binding" and hasattr(getattr(c.instr_ctrl, "qp", None), "current_problem"):
        counter = BoxCounter(c.instr_ctrl.qp)  # type: ignore[attr-defined]
        c.instr_ctrl.qp = counter  # type: ignore[attr-defined]
    n_row = round(c.exp.scenario.duration / c.exp.scenario.Ts)  # a named scenario may have its own Ts
    wrapped = Instrumented(c.instr_ctrl, n_row, opts.row_budget)
    try:
        res = run(c, wrapped)
    except OverBudgetError as over:
        per = over.seconds / max(over.steps, 1)
        say(f"  run 0 {c.spec.label}: stopped after {over.steps} of {n_row} steps ({over.seconds:.1f} s, "
            f"{1e3 * per:.3g} ms per step), over the row budget")
        return (f"one run would take about {per * n_row:.0f} s ({1e3 * per:.3g} ms per step over {n_row} steps), "
                f"over the {opts.row_budget:g} s row budget; name it alone with --steps, or raise --row-budget")
    finally:
        if isinstance(counter, CStepBoxCounter):
            c.instr_ctrl.step = counter._step  # type: ignore[method-assign]
        elif counter is not None:
            c.instr_ctrl.qp = counter._inner  # type: ignore[attr-defined]
    if counter is not None:
        c.box_share = counter.active / max(res.n_steps, 1)
    c.figures, c.units = _record_run(c, res)
    c.cost = run_cost(c.exp, res)
    c.fallbacks = int(np.sum(res.status == int(StepStatus.FALLBACK)))
    c.status_counts = {st.name: int(np.sum(res.status == int(st))) for st in StepStatus}
    c.replaced = len(steps_with(res.events, REPLACED_KINDS))
    c.warnings = tuple(e.message for e in res.events if e.kind in WARNING_EVENTS)
    if c.timed:
        c.instr = wrapped
        c.instr_times = np.asarray(res.step_time, dtype=float).copy()
    say(f"  run 0 {'(instrumented)' if c.timed else '(reference, untimed)'} {c.spec.label}: "
        f"{res.n_steps} steps in {c.run_s:.2f} s, median {1e6 * StepStats.of(res.step_time, 1.0).median:.2f} us"
        + ("" if c.box_share is None else f", box active on {100 * c.box_share:.0f} % of the steps"))
    if not c.timed:
        return None
    if optional and c.diverged:  # e.g. passive on a plant that needs control: no step time to report
        return (f"its closed loop diverged on this scenario after {res.n_steps} of {n_row} steps; a row of the "
                "set that cannot run here (name it to run it and see its check)")
    if optional and c.fallbacks > FALLBACK_FAIL_SHARE * max(res.n_steps, 1):  # a backend that does not solve these QPs
        return (f"it fell back on {c.fallbacks} of {res.n_steps} steps: its solver does not solve this scenario's "
                "problems (QPs or NLPs) within its settings, so there is no solve to time (name it to run it and see "
                "its check)")
    n_rep = opts.repeat
    if opts.row_budget is not None and c.run_s > 0:  # the timed runs too stay within the row budget (at least one)
        n_rep = max(1, min(opts.repeat, int((opts.row_budget - c.run_s) / c.run_s)))
        if n_rep < opts.repeat:
            say(f"  {c.spec.label}: {n_rep} of {opts.repeat} timed run(s), the row budget of {opts.row_budget:g} s "
                f"holding {c.run_s:.1f} s runs")
    for rep in range(1, n_rep + 1):
        res = run(c, c.ctrl)
        st = np.asarray(res.step_time, dtype=float).copy()
        if c.inner is not None:
            extra = c.inner.times(res)
            c.inner_times.append(extra[opts.warmup:])
            st = st + extra
        if res.estimate is not None:  # the estimator's own time, apart from the controller's
            c.est_times.append(np.asarray(res.estimate.step_time, dtype=float)[opts.warmup:])
        c.times.append(st[opts.warmup:])
        fig, _ = _record_run(c, res)
        cmp_ = compare_figures(fig, c.figures, c.units, opts.repeat_rtol, opts.floor_fraction)
        c.repeat_diffs.append(cmp_.max_diff)
        if not cmp_.passed:
            c.repeat_msgs.append(f"run {rep} differs from run 0: {cmp_.message}")
    return None


def bench_scenario_name(loaded: Any, name: str | None) -> str | None:
    """The name of the scenario a bench runs: ``name``, else the model's ``COMMAND_SCENARIOS["bench"]``,
    else ``"default"`` (its ``scenario()``); None for a model without named scenarios."""
    if name is None:
        name = loaded.command_scenarios.get("bench")
    if name is None and "default" in loaded.scenarios:
        name = "default"
    return name


def _ipopt_key(c: _Case, scenario: str | None) -> tuple[Any, ...]:
    """What a row's NMPC-IPOPT comparison must share with it: the scenario, the road and the problem.

    The problem is :data:`~flatmpc.bench.specs.PROBLEM_KEYS`: Np and Ts as the row runs them (its
    override, else its scenario's, so ``mpc-df@Np=10`` meets ``nmpc-ipopt`` where the scenario's Np
    is 10), the other keys as overridden (None: the scenario's)."""
    spec, sc = c.spec, c.exp.scenario
    kw = spec.kwargs
    problem = tuple((k, repr(kw.get(k, getattr(sc, k, None) if k in ("Np", "Ts") else None))) for k in PROBLEM_KEYS)
    return spec.row.get("scenario", scenario), spec.row.get("road"), problem


def _bench(exp: Any, specs: Sequence[CaseSpec], opts: BenchOptions, machine: Any,
           external: Mapping[str, Mapping[str, float]], skipped: Sequence[tuple[str, str]],
           progress: Callable[[str], None] | None, targets: Sequence[Target],
           scenario: str | None = None, optional: frozenset[str] = frozenset()) -> BenchReport:
    t_start = time.perf_counter()
    date = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    sc = exp.scenario
    steps = round(sc.duration / sc.Ts)
    if opts.warmup >= steps:
        raise ConfigurationError(f"bench: warmup ({opts.warmup}) must be below the {steps} steps of the run.")
    deadline = float(sc.Ts if opts.deadline is None else opts.deadline)
    say = progress or (lambda _s: None)
    exps = RowExperiments(exp, opts, say)

    # 1. build every controller (cases, then references that are not cases)
    cases: dict[str, _Case] = {}
    refs: dict[str, tuple[CaseSpec, str]] = {}
    order: list[CaseSpec] = list(specs)
    for s in specs:
        refs[s.label] = reference_spec(s)
    for ref, _ in list(refs.values()):
        if ref.label not in {s.label for s in order}:
            order.append(ref)
    timed_labels = {s.label for s in specs}
    skipped = list(skipped)
    unbound: set[str] = set()
    say(f"  building {len(order)} configuration(s) (the first build of a model compiles its C; later ones load it)")
    t_build = time.perf_counter()
    def only_for_set_rows(label: str) -> bool:  # a reference whose every user is a row of a set
        users = [x.label for x in specs if refs[x.label][0].label == label]
        return label not in timed_labels and all(u in optional for u in users)

    for s in order:
        try:
            e = exps.get(s)
            kw = exps.factory_kwargs(s)
            short = exps.binding_shortfall(s)
            if short is not None and s.label in optional:  # a set's row that cannot apply here: skipped, not failed
                skipped.append((s.label, short))
                unbound.add(s.label)
                continue
            t0 = time.perf_counter()
            ctrl = e.make_controller(s.controller, **kw)
        except FlatMPCError as exc:  # a set's row this model or scenario cannot build: skipped with the reason
            if isinstance(exc, UnknownOptionError) or not (s.label in optional or only_for_set_rows(s.label)):
                raise
            if s.label in timed_labels:
                skipped.append((s.label, "cannot be built here: " + " ".join(str(exc).split())))
            unbound.add(s.label)
            continue
        build = time.perf_counter() - t0
        timed = s.label in timed_labels
        instr = ctrl
        if timed and "profile" in _option_fields(s.controller) and "profile" not in kw:
            instr = e.make_controller(s.controller, **kw, profile=True)
        c = _Case(s, e, ctrl, instr, build, timed, str(e.options_for(ctrl).input_hold))
        if timed and c.hold == "inner_loop":
            c.inner = InnerLoopTimer(e, fast_mode_of(ctrl))
        cases[s.label] = c

    def run(case: _Case, ctrl: Any) -> Any:
        gc.collect()
        t0 = time.perf_counter()
        with stdout_to_devnull(opts.silence_backends) as quiet:  # a long run says where it stands (10 s, every 15 s)
            res = case.exp.run(ctrl, progress=lambda r, lab=case.spec.label: quiet.say(say, f"    {r.line(lab)}"))
        case.run_s += time.perf_counter() - t0
        return res

    for lab in [lab for lab in cases if refs.get(lab, (cases[lab].spec, ""))[0].label not in cases]:
        skipped.append((lab, f"its reference {refs[lab][0].label} was skipped"))  # nothing to check it against
        unbound.add(lab)
        del cases[lab]
    say(f"  built {len(cases)} configuration(s) in {time.perf_counter() - t_build:.1f} s")

    # 2.-3. row by row: run 0 instrumented (cases) or plain (reference-only), then the timed runs
    specs = [s for s in specs if s.label not in unbound]
    timed_labels -= unbound
    dropped: dict[str, str] = {}
    interrupted = False
    todo = [c for c in cases.values() if not c.timed] + [c for c in cases.values() if c.timed]
    t_rows = time.perf_counter()
    for i, c in enumerate(todo):
        try:
            why = _run_row(c, run, opts, say, c.spec.label in optional)
        except BaseException as exc:
            if not is_interrupt(exc):
                raise
            interrupted = True
            say(f"  interrupted during {c.spec.label}: keeping the {i - len(dropped)} row(s) finished before it")
            for rest in todo[i:]:
                dropped.setdefault(rest.spec.label, "interrupted (Ctrl-C) before it finished")
            break
        if why is not None:
            dropped[c.spec.label] = why
        done = time.perf_counter() - t_rows
        left = len(todo) - i - 1
        say(f"  [{i + 1}/{len(todo)}] {c.spec.label} done; {done:.0f} s so far"
            + (f", about {done / (i + 1) * left:.0f} s left at the pace of the rows so far" if left else ""))
    for c in cases.values():  # a row whose reference did not finish cannot be checked
        ref = refs.get(c.spec.label, (c.spec, ""))[0].label
        if c.spec.label not in dropped and (ref in dropped or ref not in cases):
            dropped[c.spec.label] = (f"its reference {ref} did not finish: {dropped[ref]}" if ref in dropped
                                     else f"its reference {ref} was skipped")
    skipped += [(lab, why) for lab, why in dropped.items() if lab in timed_labels]
    specs = [s for s in specs if s.label not in dropped]

    # 4. statistics, checks, speed-ups
    ipopts: dict[tuple[Any, ...], _Case] = {}  # nmpc-ipopt as configured by default, per scenario/road/problem
    for lab, c in cases.items():
        if (lab in timed_labels and c.spec.controller == "nmpc-ipopt" and set(c.spec.kwargs) <= set(PROBLEM_KEYS)
                and set(c.spec.row) <= {"scenario", "road"}):
            ipopts.setdefault(_ipopt_key(c, scenario), c)
    rows: list[CaseResult] = []
    for s in specs:
        c = cases[s.label]
        pooled = np.concatenate(c.times) if c.times else np.zeros(0)
        step = StepStats.of(pooled, deadline)
        medians = tuple(float(np.median(t)) if t.size else math.nan for t in c.times)
        instr, it = c.instr, c.instr_times
        if instr is None or it is None:  # pragma: no cover - run 0 of every timed case is instrumented
            raise ConfigurationError(f"bench: configuration {s.label!r} has no instrumented run 0.")
        w = opts.warmup
        breakdown = solver = iterations = None
        n0 = it.size  # run 0's steps (fewer than steps when it diverged)
        if instr.breakdown is not None:
            parts = instr.breakdown[w:n0]
            breakdown = {n: StepStats.of(parts[:, i], deadline) for i, n in enumerate(instr.part_names)}
            breakdown["other"] = StepStats.of(it[w:] - parts.sum(axis=1), deadline)
            if "solve" in instr.part_names:
                solver = breakdown["solve"]
        if instr.has_solver_time:
            solver = StepStats.of(instr.solver_time[w:n0], deadline)
            its = instr.iterations[w:n0]
            its = its[its >= 0]
            iterations = {"median": float(np.median(its)), "max": float(its.max())} if its.size else None
        speed = speed_rng = None
        ipopt = ipopts.get(_ipopt_key(c, scenario))
        if ipopt is not None and ipopt.times and c.times:
            ip = np.concatenate(ipopt.times)
            speed = float(np.median(ip) / step.median) if step.median > 0 else None
            # run by run over the runs both have: the row budget may give NMPC-IPOPT fewer timed runs
            ratios = [float(np.median(a) / np.median(b)) for a, b in zip(ipopt.times, c.times, strict=False)
                      if a.size and b.size and np.median(b) > 0]
            speed_rng = (min(ratios), max(ratios)) if ratios else None
        inner = StepStats.of(np.concatenate(c.inner_times), deadline) if c.inner_times else None
        est_st = StepStats.of(np.concatenate(c.est_times), deadline) if c.est_times else None
        rows.append(CaseResult(
            spec=s, fast_mode=fast_mode_of(c.ctrl), engine=_engine_of(c.ctrl), backend=backend_of(c.ctrl), step=step,
            repeat_medians=medians, instrumented=StepStats.of(it[w:], deadline), breakdown=breakdown, solver=solver,
            iterations=iterations, speedup_vs_ipopt=speed, speedup_range=speed_rng,
            ipopt_cost=float(ipopt.cost) if ipopt is not None and ipopt.times else math.nan,
            check=check_case(c, cases, refs[s.label], opts, external), figures=dict(c.figures),
            figure_units=dict(c.units), status_counts=dict(c.status_counts), cost=c.cost, replaced_inputs=c.replaced,
            qp_calls=_int_or_none(getattr(c.ctrl, "n_qp", None)), build_s=c.build_s, run_s=c.run_s, samples=pooled,
            input_hold=c.hold, scenario=s.row.get("scenario", scenario), inner_loop=inner, box_share=c.box_share,
            inner_loop_evaluations=None if c.inner is None else c.inner.n_eval, estimator=est_st,
        ))
    references = {lab: dict(c.figures) for lab, c in cases.items() if not c.timed and lab not in dropped}
    road = getattr(exp.disturbance, "name", exp.road_name)
    partial = BenchReport(opts, exp.model.name, str(road), float(sc.Ts), float(sc.duration), deadline, steps,
                          str(opts.input_hold), date, machine, tuple(rows), references, tuple(skipped),
                          scenario=scenario, interrupted=interrupted)
    tres = evaluate_targets(partial, targets)
    warned = tuple((lab, w) for lab, c in cases.items() for w in c.warnings)
    return BenchReport(opts, exp.model.name, str(road), float(sc.Ts), float(sc.duration), deadline, steps,
                       str(opts.input_hold), date, machine, tuple(rows), references, tuple(skipped), tres,
                       time.perf_counter() - t_start, scenario, interrupted, warned)


def run_bench(
    controllers: str | Sequence[str | CaseSpec] = "quick",
    options: BenchOptions | None = None,
    *,
    reference: str | Path | Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    targets: Sequence[Target] = (),
    **option_fields: Any,
) -> BenchReport:
    """Time every configuration's step over the closed-loop scenario and check it (module docstring).

    Parameters
    ----------
    controllers : str or sequence of str or CaseSpec
        Case specs (``"quick"``, the default, and ``"suite"`` expand to their sets,
        :mod:`flatmpc.bench.specs`; a string may be comma-separated).
    options : BenchOptions, optional
        All options at once; or give its fields as keyword arguments (not both).
    reference : path or mapping, optional
        A JSON written by :meth:`BenchReport.write_json` on the same scenario (or its dict, or
        ``{label: figures}``): every configuration it holds must match its recorded figures.
    progress : callable, optional
        Called with one line of text after each run (the CLI prints it).
    targets : sequence of Target
        Targets to evaluate (default none: the report holds the run's own figures;
        ``benchmarks/bench_controllers.py`` passes the project's :data:`DEFAULT_TARGETS`).
    **option_fields
        :class:`BenchOptions` fields (``model``, ``road``, ``steps``, ``repeat``, ``warmup``, ...).

    Returns
    -------
    BenchReport

    Raises
    ------
    UnknownOptionError
        An unknown controller, model, road or controller option (before any run).
    ConfigurationError
        Invalid options, a malformed case, or a reference recorded on another scenario.
    """
    from flatmpc.bench.machine import machine_info
    from flatmpc.experiment import Experiment, default_scenario
    from flatmpc.model_loader import load_model

    if options is not None and option_fields:
        raise ConfigurationError(
            f"run_bench: give either options= or option keywords, received both (keywords {sorted(option_fields)})."
        )
    if options is None:
        valid = [f for f in BenchOptions.__dataclass_fields__]
        for k in option_fields:
            if k not in valid:
                raise UnknownOptionError("run_bench option", k, valid)
        options = BenchOptions(**option_fields)
    expand_specs(controllers)  # an unknown name or a malformed case fails before the model loads
    loaded = load_model(options.model)
    name = bench_scenario_name(loaded, options.scenario)
    specs, skipped = expand_specs(controllers, target_specs(targets, loaded.name, name, loaded.scenario_names()))
    sc = loaded.select_scenario(options.scenario, "bench") or default_scenario(loaded.system)
    duration = None if options.steps is None else options.steps * sc.Ts
    exp = Experiment.from_model(loaded, scenario=options.scenario, road=options.road, duration=duration,
                                input_hold=options.input_hold,  # type: ignore[arg-type]
                                keep_going_on_divergence=True, command="bench")
    specs, skipped = _drop_box_only_rows(controllers, specs, skipped, exp)
    steps = round(exp.scenario.duration / exp.scenario.Ts)
    road = str(getattr(exp.disturbance, "name", exp.road_name))
    external = load_reference(reference, loaded.name, road, steps, name)
    named = _named_labels(controllers)
    optional = frozenset(s.label for s in specs if s.label not in named)
    return _bench(exp, specs, options, machine_info(), external, skipped, progress, targets, name, optional)


def _named_labels(controllers: str | Sequence[str | CaseSpec]) -> set[str]:
    """Labels of the rows asked for by name (not through a set such as ``quick`` or ``suite``)."""
    from flatmpc.bench.specs import SETS

    items = controllers.split(",") if isinstance(controllers, str) else list(controllers)
    out: set[str] = set()
    for it in items:
        if isinstance(it, CaseSpec):
            out.add(it.label)
        elif it.strip() and it.strip() not in SETS:
            out.add(CaseSpec.parse(it).label)
    return out


def _drop_box_only_rows(controllers: Any, specs: list[CaseSpec], skipped: list[tuple[str, str]],
                        exp: Any) -> tuple[list[CaseSpec], list[tuple[str, str]]]:
    """The suite's ``solver=boxqp`` rows, skipped with the reason on a scenario with limits (QP rows).

    flatmpc's box QP solves box-only QPs; a scenario's limits give MPC-DF input-limit and soft rows
    (highway_bump: 60 at Np = 20). A row asked for by name keeps its error (it says to use DAQP)."""
    lim = exp.limits
    asked = [c.strip() for c in controllers.split(",")] if isinstance(controllers, str) else []
    if not (lim.has_input_limits or lim.soft) or "suite" not in asked:
        return specs, skipped
    named = set(asked)
    keep, out = [], list(skipped)
    for s in specs:
        if s.controller.startswith("mpc-df") and s.kwargs.get("solver") == "boxqp" and s.label not in named:
            out.append((s.label, "flatmpc's box QP solves box-only QPs, and this scenario's limits give MPC-DF "
                                 "QP rows (input limits, soft state limits)"))
        else:
            keep.append(s)
    return keep, out
