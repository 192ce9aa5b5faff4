"""What a bench run measured: per-step statistics, one result per row, the report (table, JSON, plot).

The JSON schema (``flatmpc-bench/1``) is documented in ``benchmarks/README.md``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flatmpc.bench.checks import SCHEMA, CorrectnessCheck
from flatmpc.bench.specs import BenchOptions, CaseSpec
from flatmpc.compare import StepTiming
from flatmpc.controllers.registry import FALLBACK_WARN_SHARE
from flatmpc.errors import ConfigurationError, UnknownOptionError

if TYPE_CHECKING:
    from flatmpc.bench.targets import TargetResult

__all__ = ["C_CALL_PARTS", "J_NOTE_RATIO", "SCHEMA", "BenchReport", "CaseResult", "StepStats", "partial_loop_note",
           "write_report_json"]

C_CALL_PARTS = ("map", "g_update")
"""Breakdown parts a C step does not time apart: they are inside its one call (shown as "-", the call under
"solve")."""

J_NOTE_RATIO = 1.5
"""A row whose closed-loop J exceeds the nmpc-ipopt row's by this factor gets a note under the table (MPC-DF solves
the flat problem, NMPC the nonlinear one: within ten percent or so they differ legitimately; a van of ours whose
MPC-DF braked at its limit from its own setpoint had J 6.9 times NMPC's and passed every check)."""


# ---------------------------------------------------------------------------- statistics
@dataclass(frozen=True)
class StepStats(StepTiming):
    """Statistics of per-step times [s]: :class:`flatmpc.compare.StepTiming` plus p90, mean, n.

    Attributes
    ----------
    median, p99, max : float
        Median, 99th percentile (linear interpolation) and maximum [s].
    over_budget : float
        Share of steps (0..1) longer than ``budget`` (the deadline).
    budget : float
        The deadline [s].
    p90, mean : float
        90th percentile and mean [s].
    n : int
        Number of steps.
    """

    p90: float = math.nan
    mean: float = math.nan
    n: int = 0

    @classmethod
    def of(cls, step_time: np.ndarray, budget: float) -> StepStats:
        """Statistics of an array of step times [s] (NaN entries are dropped)."""
        st = np.asarray(step_time, dtype=float).reshape(-1)
        st = st[np.isfinite(st)]
        if st.size == 0:
            return cls(math.nan, math.nan, math.nan, math.nan, float(budget), math.nan, math.nan, 0)
        p90, p99 = np.percentile(st, [90, 99])
        return cls(float(np.median(st)), float(p99), float(st.max()), float(np.mean(st > budget)), float(budget),
                   float(p90), float(st.mean()), int(st.size))

    def as_dict(self) -> dict[str, float | int]:
        """``{median, p90, p99, max, mean [s], share_over_deadline, deadline [s], n}``."""
        return {"median": self.median, "p90": self.p90, "p99": self.p99, "max": self.max, "mean": self.mean,
                "share_over_deadline": self.over_budget, "deadline": self.budget, "n": self.n}


@dataclass(frozen=True)
class CaseResult:
    """The measurements and the check of one configuration.

    Attributes
    ----------
    spec : CaseSpec
        The configuration.
    fast_mode : str or None
        FastFunction mode its step uses (None when it has none or does not say).
    backend : str or None
        Solver backend description.
    step : StepStats
        Whole-step time over the timed runs after the warm-up [s].
    repeat_medians : tuple of float
        Median whole-step time of each timed run [s].
    instrumented : StepStats
        Whole-step time of the instrumented run 0 (includes the wrapper) [s].
    breakdown : dict of str to StepStats or None
        MPC-DF's own breakdown in run 0 (map, g_update, solve, input_map, and ``other`` = whole
        step minus their sum: the wrapper, the step's Python overhead and timer calls) [s].
    solver : StepStats or None
        The solver's own time per step in run 0 (MPC-DF ``solve``, NMPC ``last_solver_time``) [s].
    iterations : dict or None
        NMPC iterations per step in run 0: ``{"median", "max"}``.
    speedup_vs_ipopt : float or None
        Median whole-step time of ``nmpc-ipopt`` over this case's (same run) [-].
    speedup_range : tuple of float or None
        Range of the per-repeat ratios [-].
    check : CorrectnessCheck
        The correctness check.
    figures : dict of str to float
        Closed-loop figures of run 0 (units in ``figure_units``).
    figure_units : dict of str to str
        Unit of each figure.
    status_counts : dict of str to int
        Steps per StepStatus name in run 0.
    replaced_inputs : int
        Steps of run 0 whose applied input was a safe or last one instead of the controller's (its
        ``singular`` / ``nonfinite_u`` events).
    cost : float
        Closed-loop cost J of run 0 (:func:`flatmpc.bench.cost.run_cost`, as ``flatmpc compare``) [-].
    qp_calls : int or None
        MPC-DF: steps of the last timed run that called the QP backend (``n_qp``; the others
        took the exact unconstrained path), None for other controllers.
    build_s, run_s : float
        Wall time of building the controller and of all its runs [s].
    samples : numpy.ndarray
        The pooled whole-step times behind ``step`` [s] (for plots; not in :meth:`as_dict`).
    input_hold : str
        The plant's input hold this row ran under (``"zoh"`` or ``"inner_loop"``).
    scenario : str or None
        The model's named scenario the row ran on: its ``scenario=``, else the bench's
        (:attr:`BenchReport.scenario`; None: a model without named scenarios).
    inner_loop : StepStats or None
        Under ``inner_loop``: the plant's input-map evaluations per step, replayed and timed
        (:mod:`flatmpc.bench.runner`); already included in ``step`` [s].
    inner_loop_evaluations : int or None
        Input-map evaluations per step behind ``inner_loop``.
    box_share : float or None
        ``box=binding`` rows: share of run 0's steps whose QP solution has a bound active [-].
    estimator : StepStats or None
        ``estimator=`` rows: the estimator's own time per step over the timed runs [s] (not in ``step``).
    engine : str or None
        Where the controller's step ran: ``"c"`` (a generated C step) or ``"python"`` (MPC-DF's
        ``engine`` after construction; None for controllers without one).
    ipopt_cost : float
        J of the ``nmpc-ipopt`` row the speed-up is against (NaN: none): :meth:`BenchReport.table` notes a row
        whose J is more than :data:`J_NOTE_RATIO` times it (a fast but worse closed loop).
    """

    spec: CaseSpec
    fast_mode: str | None
    backend: str | None
    step: StepStats
    repeat_medians: tuple[float, ...]
    instrumented: StepStats
    breakdown: dict[str, StepStats] | None
    solver: StepStats | None
    iterations: dict[str, float] | None
    speedup_vs_ipopt: float | None
    speedup_range: tuple[float, float] | None
    check: CorrectnessCheck
    figures: dict[str, float]
    figure_units: dict[str, str]
    status_counts: dict[str, int]
    qp_calls: int | None
    build_s: float
    run_s: float
    samples: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    input_hold: str = "zoh"
    scenario: str | None = None
    inner_loop: StepStats | None = None
    inner_loop_evaluations: int | None = None
    box_share: float | None = None
    estimator: StepStats | None = None
    cost: float = math.nan
    ipopt_cost: float = math.nan
    replaced_inputs: int = 0
    engine: str | None = None

    @property
    def label(self) -> str:
        """The configuration's label."""
        return self.spec.label

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (schema in ``benchmarks/README.md``)."""
        return {
            "label": self.label,
            "controller": self.spec.controller,
            "overrides": {k: v for k, v in self.spec.overrides},
            "fast_mode": self.fast_mode,
            "engine": self.engine,
            "backend": self.backend,
            "step_time_s": self.step.as_dict(),
            "repeat_medians_s": list(self.repeat_medians),
            "instrumented_step_time_s": self.instrumented.as_dict(),
            "breakdown_s": None if self.breakdown is None else {k: v.as_dict() for k, v in self.breakdown.items()},
            "solver_time_s": None if self.solver is None else self.solver.as_dict(),
            "iterations": self.iterations,
            "speedup_vs_nmpc_ipopt": self.speedup_vs_ipopt,
            "speedup_range": None if self.speedup_range is None else list(self.speedup_range),
            "nmpc_ipopt_cost": None if not math.isfinite(self.ipopt_cost) else self.ipopt_cost,
            "check": self.check.as_dict(),
            "figures": dict(self.figures),
            "figure_units": dict(self.figure_units),
            "status_counts": dict(self.status_counts),
            "replaced_inputs": int(self.replaced_inputs),
            "closed_loop_cost": self.cost if math.isfinite(self.cost) else None,
            "qp_calls": self.qp_calls,
            "build_s": self.build_s,
            "run_s": self.run_s,
            "input_hold": self.input_hold,
            "scenario": self.scenario,
            "inner_loop_input_map_s": None if self.inner_loop is None else self.inner_loop.as_dict(),
            "inner_loop_evaluations_per_step": self.inner_loop_evaluations,
            "box_active_share": self.box_share,
            "estimator_step_time_s": None if self.estimator is None else self.estimator.as_dict(),
        }






def partial_loop_note(label: str, status_counts: Mapping[str, int], replaced: int) -> str | None:
    """The note on a row whose run 0 fell back, or applied a safe or last input, on more than
    ``FALLBACK_WARN_SHARE`` of its steps (the share ``flatmpc simulate`` and ``compare`` fail a run at), or None.
    The row's check fails only from ``FALLBACK_FAIL_SHARE`` of fallbacks on: below it the row still measured the
    controller, but its closed loop is partly another's (a valve started closed: 24 % of the inputs replaced)."""
    n = sum(status_counts.values())
    fb = int(status_counts.get("FALLBACK", 0))
    worst = max(fb, int(replaced))
    if not n or worst <= FALLBACK_WARN_SHARE * n:
        return None
    what = f"fell back on {fb}" if fb >= replaced else f"applied a safe or last input instead of its own on {replaced}"
    return (f"{label} {what} of its {n} steps in run 0 ({100 * worst / n:.0f} %): its closed loop and step times are "
            "partly not the controller's (flatmpc simulate and compare fail such a run)")

@dataclass(frozen=True, eq=False)
class BenchReport:
    """Everything :func:`run_bench` measured (see the module docstring).

    Attributes
    ----------
    options : BenchOptions
        The options used.
    model, road : str
        Model and road names.
    Ts, duration, deadline : float
        Sample time, simulated time per run and deadline [s].
    steps : int
        Steps per run.
    input_hold : str
        The default input hold of the rows (:attr:`BenchOptions.input_hold`); each row states its own
        (``hold=`` rows, and NMPC and non-flat controllers always run under "zoh").
    date_utc : str
        ISO 8601 time the run started.
    machine : MachineInfo
        Where it ran.
    rows : tuple of CaseResult
        One per configuration, in the order given.
    references : dict of str to dict
        Figures of the reference configurations that were run untimed.
    skipped : tuple of (str, str)
        Configurations of the suite that could not run here and why.
    targets : tuple of TargetResult
        The performance targets on this report.
    wall_s : float
        Wall time of the whole benchmark [s].
    scenario : str or None
        The model's named scenario of the rows without ``scenario=`` (``--scenario``, else the
        model's bench default; ``"default"`` is ``scenario()``; None: a model without any).
    interrupted : bool
        The run was interrupted (Ctrl-C): ``rows`` holds the configurations finished before it,
        ``skipped`` the others.
    warnings : tuple of (str, str)
        ``(configuration, message)`` of every warning event of the configurations' instrumented runs (the
        kinds ``flatmpc compare`` prints: :data:`flatmpc.simulation.WARNING_EVENTS`).
    """

    options: BenchOptions
    model: str
    road: str
    Ts: float
    duration: float
    deadline: float
    steps: int
    input_hold: str
    date_utc: str
    machine: Any
    rows: tuple[CaseResult, ...]
    references: dict[str, dict[str, float]] = field(default_factory=dict)
    skipped: tuple[tuple[str, str], ...] = ()
    targets: tuple[TargetResult, ...] = ()
    wall_s: float = 0.0
    scenario: str | None = None
    interrupted: bool = False
    warnings: tuple[tuple[str, str], ...] = ()

    @property
    def passed(self) -> bool:
        """Every configuration passed its correctness check."""
        return all(r.check.passed for r in self.rows)

    def failures(self) -> list[CaseResult]:
        """The configurations that failed their check."""
        return [r for r in self.rows if not r.check.passed]

    def row(self, label: str) -> CaseResult:
        """The result of one configuration by label.

        Raises
        ------
        UnknownOptionError
            No configuration has that label.
        """
        for r in self.rows:
            if r.label == label:
                return r
        raise UnknownOptionError("benchmarked configuration", label, [r.label for r in self.rows])

    def as_dict(self) -> dict[str, Any]:
        """Every figure, JSON-friendly (schema ``flatmpc-bench/1``, documented in ``benchmarks/README.md``)."""
        return {
            "schema": SCHEMA,
            "kind": "controllers",
            "date_utc": self.date_utc,
            "model": self.model,
            "scenario": self.scenario,
            "road": self.road,
            "Ts_s": self.Ts,
            "duration_s": self.duration,
            "steps": self.steps,
            "repeat": self.options.repeat,
            "warmup": self.options.warmup,
            "deadline_s": self.deadline,
            "input_hold": self.input_hold,
            "options": self.options.as_dict(),
            "machine": self.machine.as_dict(),
            "passed": self.passed,
            "rows": [r.as_dict() for r in self.rows],
            "references": {k: dict(v) for k, v in self.references.items()},
            "skipped": [{"label": a, "reason": b} for a, b in self.skipped],
            "targets": [t.as_dict() for t in self.targets],
            "wall_s": self.wall_s,
            "interrupted": self.interrupted,
        }

    def write_json(self, path: str | Path) -> Path:
        """Write :meth:`as_dict` to ``path`` (parent folders created); returns the path."""
        return write_report_json(self.as_dict(), path)

    def table(self) -> str:
        """The report as text: timing table, breakdown, solver times, targets, machine."""
        us = 1e6
        head = ["configuration", "hold", "engine", "fast", "QP calls", "box %", "inner us", "median us", "p90", "p99",
                "max", "mean", f">{us * self.deadline:g}us %", "vs IPOPT", "J", "check"]
        with_est = any(r.estimator is not None for r in self.rows)
        if with_est:
            head.insert(7, "est us")
        body = []
        for r in self.rows:
            s = r.step
            sp = "-" if r.speedup_vs_ipopt is None else f"{r.speedup_vs_ipopt:.0f}x"
            chk = ("ok" if r.check.passed else f"FAILED ({', '.join(r.check.failed)})") + (
                "" if r.check.reference == r.label else f" {_fmt(r.check.reference_diff)} vs {r.check.reference}")
            qp = "-" if r.qp_calls is None else str(r.qp_calls)
            box = "-" if r.box_share is None else f"{100 * r.box_share:.0f}"
            inner = "-" if r.inner_loop is None else _fmt(us * r.inner_loop.median)
            row = [r.label, r.input_hold, r.engine or "-", r.fast_mode or "-", qp, box, inner, _fmt(us * s.median),
                   _fmt(us * s.p90), _fmt(us * s.p99), _fmt(us * s.max), _fmt(us * s.mean),
                   _fmt(100 * s.over_budget), sp, "-" if not math.isfinite(r.cost) else f"{r.cost:.6g}", chk]
            if with_est:
                row.insert(7, "-" if r.estimator is None else _fmt(us * r.estimator.median))
            body.append(row)
        lines = [
            f"{self.model}: scenario {_scenario_text(self.scenario)}, road {self.road!r}, "
            f"{self.steps} steps at Ts = {f'{self.Ts:g} s' if self.Ts >= 1.0 else f'{1e3 * self.Ts:g} ms'} "
            f"({self.duration:g} s), {self.options.repeat} timed run(s) per configuration after "
            f"{self.options.warmup} warm-up steps each, default input hold {self.input_hold}; {self.date_utc}",
            f"machine: {self.machine.summary()}",
            "hold: the row's plant input hold; under inner_loop the step time includes the plant's input-map "
            "evaluations ('inner us', median, timed by replay); box %: steps with a bound active (box=binding rows); "
            "vs IPOPT: against the nmpc-ipopt row of the same scenario, road, Np and Ts; J: run 0's closed-loop cost "
            "(as flatmpc compare)"
            + ("; est us: the estimator's own step (median), apart from the controller's" if with_est else ""),
            "",
            *_align(head, body, left=3),
        ]
        for r in self.rows:  # a row whose closed loop is partly another's: said, as flatmpc compare warns of it
            if (part := partial_loop_note(r.label, r.status_counts, r.replaced_inputs)) is not None:
                lines.append(f"note: {part}")
        for r in self.rows:  # a speed-up of a worse closed loop: said, the check compares like with like only
            if r.label != "nmpc-ipopt" and math.isfinite(r.cost) and r.ipopt_cost > 0 \
                    and r.cost > J_NOTE_RATIO * r.ipopt_cost:
                lines.append(f"note: {r.label}'s closed-loop J {r.cost:.6g} is {r.cost / r.ipopt_cost:.3g} times "
                             f"nmpc-ipopt's {r.ipopt_cost:.6g} on the same scenario: its speed-up compares a worse "
                             "closed loop (flatmpc compare shows where it departs)")
        bd = [r for r in self.rows if r.breakdown]
        if bd:
            names = list(bd[0].breakdown or {})
            lines += ["", "MPC-DF breakdown (run 0, median per step [us]; 'other' = whole step minus the parts)"]
            h = ["configuration", *names, "whole step"]

            def part(r: CaseResult, n: str) -> str:
                if n not in (r.breakdown or {}) or (r.engine == "c" and n in C_CALL_PARTS):
                    return "-"  # the C step is one call: its parts are inside "solve"
                return _fmt(us * (r.breakdown or {})[n].median)

            b = [[r.label, *[part(r, n) for n in names], _fmt(us * r.instrumented.median)] for r in bd]
            lines += _align(h, b, left=1)
            if any(r.engine == "c" for r in bd):
                lines.append("engine c: the whole C call (flat coordinates, gradient, rows, QP, input map) is under "
                             "'solve'; 'input_map' and 'other' are the Python around it")
        sv = [r for r in self.rows if r.solver is not None and r.iterations is not None]
        if sv:
            lines += ["", "NMPC solver's own time (run 0) [us] and iterations per step"]
            h = ["configuration", "solver median", "solver p99", "whole step median", "iterations median", "max"]
            b = [[r.label, _fmt(us * r.solver.median), _fmt(us * r.solver.p99),  # type: ignore[union-attr]
                  _fmt(us * r.instrumented.median), _fmt((r.iterations or {})["median"]),
                  _fmt((r.iterations or {})["max"])]
                 for r in sv]
            lines += _align(h, b, left=1)
        if self.skipped:
            lines += ["", "skipped:", *[f"  {a}: {b}" for a, b in self.skipped]]
        if self.targets:
            lines += ["", "targets (each measured on rows of the scenario it is stated for):",
                      *[t.line() for t in self.targets]]
        fails = self.failures()
        lines += ["", (f"correctness: {len(self.rows) - len(fails)}/{len(self.rows)} passed"
                       + ("" if not fails else "; FAILED: " + "; ".join(
                           f"{r.label}: {' '.join(r.check.messages)}" for r in fails)))]
        if self.interrupted:
            lines.append(f"interrupted (Ctrl-C): {len(self.rows)} configuration(s) finished and reported")
        lines.append(f"wall time {self.wall_s:.1f} s")
        return "\n".join(lines)


    def plot(self, path: str | Path) -> Path:
        """Per-configuration distribution of the whole-step time (log scale: box p25..p75, whiskers
        p1..p99, dot the median, cross the max) with the deadline; saved as PNG (matplotlib Agg)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Rectangle

        rows = [r for r in self.rows if r.samples.size]
        if not rows:
            raise ConfigurationError("BenchReport.plot: no timed steps to plot.")
        fig, ax = plt.subplots(figsize=(10, 0.38 * len(rows) + 1.6))
        for i, r in enumerate(rows):
            q = np.percentile(r.samples, [1, 25, 50, 75, 99])
            y = len(rows) - 1 - i
            color = "tab:blue" if r.check.passed else "tab:red"
            ax.plot([q[0], q[4]], [y, y], color=color, lw=1)
            ax.add_patch(Rectangle((q[1], y - 0.3), q[3] - q[1], 0.6, color=color, alpha=0.35))
            ax.plot([q[2]], [y], "o", color=color, ms=4)
            ax.plot([r.samples.max()], [y], "x", color=color, ms=4)
        ax.axvline(self.deadline, color="k", ls="--", lw=0.8, label=f"deadline {1e3 * self.deadline:g} ms")
        ax.set_xscale("log")
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels([r.label + ("" if r.check.passed else " (FAILED)") for r in reversed(rows)], fontsize=7)
        ax.set_xlabel("controller step time [s] (box p25..p75, whiskers p1..p99, o median, x max)")
        ax.set_title(f"{self.model}, scenario {_scenario_text(self.scenario)}, road {self.road!r}: "
                     f"{self.steps} steps x {self.options.repeat} run(s), "
                     f"{self.date_utc}", fontsize=9)
        ax.grid(True, which="both", axis="x", lw=0.3)
        ax.legend(fontsize=7, loc="lower right")
        return save_figure(fig, path, self.machine.summary()[:160], y=0.005)


def _scenario_text(name: str | None) -> str:
    """A scenario name for a header (``default`` is the model's ``scenario()``)."""
    if name is None:
        return "(the system's default)"
    return f"{name!r}" + (" (the model's scenario())" if name == "default" else "")


def _fmt(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "-" if v is None else str(v)
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1e5 or a < 1e-3:
        return f"{v:.2e}"
    return f"{v:.4g}" if a < 100 else f"{v:.0f}"


def _align(head: list[str], body: list[list[str]], left: int) -> list[str]:
    widths = [max(len(row[j]) for row in [head, *body]) for j in range(len(head))]

    def line(row: list[str]) -> str:
        return "  ".join(c.ljust(w) if j < left or j == len(row) - 1 else c.rjust(w)
                         for j, (c, w) in enumerate(zip(row, widths, strict=True))).rstrip()

    return [line(head), line(["-" * w for w in widths]), *[line(b) for b in body]]


def save_figure(fig: Any, path: str | Path, footer: str, y: float = 0.01) -> Path:
    """Write a bench figure to ``path`` (PNG, 120 dpi) with the machine summary ``footer``; returns the path."""
    import matplotlib.pyplot as plt

    fig.text(0.01, y, footer, fontsize=5)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def write_report_json(data: Mapping[str, Any], path: str | Path) -> Path:
    """Write a report's ``as_dict()`` as strict JSON (no NaN) to ``path``; parent folders created."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n")
    return p


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj

