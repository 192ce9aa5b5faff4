"""Scaling study: step time of MPC-DF and NMPC against the prediction horizon Np.

Call contract
-------------
::

    rep = run_scaling(horizons=(5, 10, 20, 40, 80))      # -> ScalingReport
    print(rep.table()); rep.plot("scaling.png"); rep.write_json("scaling.json")

For every horizon Np the configurations (:func:`default_scaling_controllers`: ``mpc-df``, MPC-DF
solving its QP at every step with ProxSuite and DAQP, ``nmpc-ipopt``, ``nmpc-sqp``) get the
override ``Np=<Np>`` and go through the same protocol and correctness check as
:func:`flatmpc.bench.run_bench` (instrumented run 0, ``repeat`` timed runs, warm-up dropped;
the MPC-DF variants checked against ``mpc-df``, NMPC-SQP against NMPC-IPOPT, at the same Np).
MPC-DF's condensed QP has ``Np * nu`` variables; NMPC's NLP has ``Np * (nx + nu)``.

Runtime is bounded by the step counts: MPC-DF runs ``steps`` steps at every Np; NMPC runs
``steps`` steps except where ``nmpc_steps`` caps it (default 200 steps for Np >= 40, where
NMPC-IPOPT takes ~30 ms per step at Np = 80 on the 2-core development machine, i.e. ~6 s per
run). The default road is the 5 cm ``bump`` at 0.5 s (lasting 0.4 s), so even the capped 1 s
window holds the whole event; the MPC-DF and NMPC medians of one Np are then taken over windows
of different length (the table says how many steps each used).
"""

from __future__ import annotations

import datetime as _dt
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flatmpc.bench.report import (
    BenchReport,
    StepStats,
    _align,
    _fmt,
    _scenario_text,
    save_figure,
    write_report_json,
)
from flatmpc.bench.runner import _bench
from flatmpc.bench.specs import BenchOptions, CaseSpec, expand_specs
from flatmpc.errors import ConfigurationError, UnknownOptionError

__all__ = ["SCALING_SCHEMA", "ScalingOptions", "ScalingPoint", "ScalingReport", "default_scaling_controllers",
           "run_scaling"]

SCALING_SCHEMA = "flatmpc-bench-scaling/1"
"""``schema`` field of :meth:`ScalingReport.as_dict`."""

def default_scaling_controllers() -> tuple[str, ...]:
    """``mpc-df`` as configured, MPC-DF solving the QP at every step with ProxSuite and DAQP
    (``unconstrained_fast_path=false`` when MPC-DF has that option: on these roads the box is
    never active, so the default skips the backend), the constrained case (``box=binding`` on the
    paper road, where the box is then active on at least half of the steps at every Np: default
    backend, DAQP, ProxSuite), ``nmpc-ipopt`` and ``nmpc-sqp``."""
    from flatmpc.bench.specs import option_fields

    every = "@unconstrained_fast_path=false" if "unconstrained_fast_path" in option_fields("mpc-df") else ""
    qp = [f"mpc-df@solver=proxsuite{every}", f"mpc-df@solver=daqp{every}"] if every else ["mpc-df@solver=daqp"]
    bind = [f"mpc-df@box=binding@road=paper{s}" for s in ("", "@solver=daqp", "@solver=proxsuite")]
    return ("mpc-df", *qp, *bind, "nmpc-ipopt", "nmpc-sqp")


@dataclass(frozen=True)
class ScalingOptions:
    """Options of :func:`run_scaling` (validated here).

    Parameters
    ----------
    model : str or pathlib.Path
        Model (default the quarter car).
    road : str
        Road (default ``"bump"``: the event starts at 0.5 s).
    horizons : tuple of int
        Prediction horizons Np [steps], increasing, each >= 1.
    controllers : tuple of str
        Case specs (:class:`~flatmpc.bench.CaseSpec`) without ``Np``; each gets ``Np=<Np>``
        (default :func:`default_scaling_controllers`).
    steps : int
        Closed-loop steps per run for MPC-DF (and NMPC where not capped).
    nmpc_steps : mapping of int to int
        Step cap for NMPC from a horizon on: the cap of the largest key <= Np applies.
    repeat, warmup : int
        Timed runs per point and steps dropped per run (as :class:`~flatmpc.bench.BenchOptions`).
    backend_rtol, sqp_rtol : float
        Correctness tolerances (as :class:`~flatmpc.bench.BenchOptions`) [relative].
    scenario : str or None
        A named scenario of the model file (``"default"`` is ``scenario()``; None: ``scenario()``),
        checked against the model (as :attr:`~flatmpc.bench.BenchOptions.scenario`); ``road``
        still replaces its road.
    """

    model: str | Path = "quarter_car"
    road: str = "bump"
    horizons: tuple[int, ...] = (5, 10, 20, 40, 80)
    controllers: tuple[str, ...] = field(default_factory=default_scaling_controllers)
    steps: int = 400
    nmpc_steps: Mapping[int, int] = field(default_factory=lambda: {40: 200})
    repeat: int = 1
    warmup: int = 20
    backend_rtol: float = 1e-4
    sqp_rtol: float = 1e-3
    scenario: str | None = None

    def __post_init__(self) -> None:
        hz = tuple(self.horizons)
        if not hz or any(isinstance(h, bool) or int(h) != h or h < 1 for h in hz) or list(hz) != sorted(set(hz)):
            raise ConfigurationError(
                f"ScalingOptions.horizons must be distinct increasing integers >= 1, received {self.horizons!r}."
            )
        object.__setattr__(self, "horizons", tuple(int(h) for h in hz))
        caps = dict(self.nmpc_steps)
        for k, v in caps.items():
            if int(k) != k or k < 1 or int(v) != v or v <= self.warmup:
                raise ConfigurationError(
                    f"ScalingOptions.nmpc_steps: expected {{Np: steps}} with steps > warmup ({self.warmup}), "
                    f"received {k!r}: {v!r}."
                )
        object.__setattr__(self, "nmpc_steps", {int(k): int(v) for k, v in sorted(caps.items())})
        specs, _ = expand_specs(list(self.controllers))
        for s in specs:
            if "Np" in s.kwargs:
                raise ConfigurationError(f"ScalingOptions.controllers: {s.label!r} sets Np; the study sets it.")
        object.__setattr__(self, "controllers", tuple(self.controllers))
        # validates steps, repeat, warmup, the tolerances and the scenario
        BenchOptions(model=self.model, road=self.road, steps=self.steps, repeat=self.repeat, warmup=self.warmup,
                     backend_rtol=self.backend_rtol, sqp_rtol=self.sqp_rtol, scenario=self.scenario)

    def steps_for(self, controller: str, Np: int) -> int:
        """Steps per run of one controller at horizon Np."""
        if not controller.startswith("nmpc"):
            return self.steps
        cap = [v for k, v in self.nmpc_steps.items() if k <= Np]
        return min(self.steps, cap[-1]) if cap else self.steps


@dataclass(frozen=True)
class ScalingPoint:
    """One configuration at one horizon.

    Attributes
    ----------
    Np : int
        Horizon [steps].
    label : str
        Configuration without the Np override (e.g. ``"mpc-df@solver=daqp"``).
    controller : str
        Registry name.
    n_qp_variables : int
        MPC-DF: ``Np * nu`` (the condensed QP); NMPC: ``Np * (nx + nu)`` (the NLP).
    steps : int
        Steps per run.
    step : StepStats
        Whole-step time [s].
    solver : StepStats or None
        Solver's own time [s].
    speedup_vs_ipopt : float or None
        NMPC-IPOPT's median over this point's (same Np) [-].
    passed : bool
        Its correctness check passed.
    check : dict
        The check (:meth:`CorrectnessCheck.as_dict`).
    """

    Np: int
    label: str
    controller: str
    n_qp_variables: int
    steps: int
    step: StepStats
    solver: StepStats | None
    speedup_vs_ipopt: float | None
    passed: bool
    check: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return {"Np": self.Np, "label": self.label, "controller": self.controller,
                "n_variables": self.n_qp_variables, "steps": self.steps, "step_time_s": self.step.as_dict(),
                "solver_time_s": None if self.solver is None else self.solver.as_dict(),
                "speedup_vs_nmpc_ipopt": self.speedup_vs_ipopt, "passed": self.passed, "check": self.check}


@dataclass(frozen=True, eq=False)
class ScalingReport:
    """The scaling study (module docstring).

    Attributes
    ----------
    options : ScalingOptions
        The options.
    model, road : str
        Model and road names.
    Ts : float
        Sample time [s] (the deadline).
    nu, nx : int
        Inputs and states of the model.
    date_utc : str
        Start time (ISO 8601).
    machine : MachineInfo
        Where it ran.
    points : tuple of ScalingPoint
        By horizon, then configuration.
    wall_s : float
        Wall time [s].
    scenario : str or None
        The model's named scenario it ran (``"default"``: ``scenario()``; None: a model without any).
    """

    options: ScalingOptions
    model: str
    road: str
    Ts: float
    nu: int
    nx: int
    date_utc: str
    machine: Any
    points: tuple[ScalingPoint, ...]
    wall_s: float
    scenario: str | None = None

    @property
    def passed(self) -> bool:
        """Every point passed its correctness check."""
        return all(p.passed for p in self.points)

    @property
    def labels(self) -> list[str]:
        """Configurations in the order given."""
        out: list[str] = []
        for p in self.points:
            if p.label not in out:
                out.append(p.label)
        return out

    def point(self, label: str, Np: int) -> ScalingPoint:
        """One point.

        Raises
        ------
        UnknownOptionError
            No such configuration at that horizon.
        """
        for p in self.points:
            if p.label == label and p.Np == Np:
                return p
        raise UnknownOptionError(f"scaling point at Np = {Np}", label, self.labels)

    def as_dict(self) -> dict[str, Any]:
        """Every figure, JSON-friendly (schema ``flatmpc-bench-scaling/1``, ``benchmarks/README.md``)."""
        o = self.options
        return {"schema": SCALING_SCHEMA, "kind": "scaling", "date_utc": self.date_utc, "model": self.model,
                "scenario": self.scenario, "road": self.road,
                "Ts_s": self.Ts, "nu": self.nu, "nx": self.nx, "horizons": list(o.horizons),
                "steps": o.steps, "nmpc_steps": {str(k): v for k, v in o.nmpc_steps.items()}, "repeat": o.repeat,
                "warmup": o.warmup, "machine": self.machine.as_dict(), "passed": self.passed,
                "points": [p.as_dict() for p in self.points], "wall_s": self.wall_s}

    def write_json(self, path: str | Path) -> Path:
        """Write :meth:`as_dict` to ``path`` (parent folders created); returns the path."""
        return write_report_json(self.as_dict(), path)

    def table(self) -> str:
        """Median (p99) whole-step time [us] per configuration (rows) and horizon (columns), steps per
        run, and NMPC-IPOPT's median over each configuration's at the same Np."""
        labels, hz = self.labels, self.options.horizons
        head = ["configuration", *[f"Np={n} ({n * self.nu} QP vars)" for n in hz], "steps/run"]
        body = []
        for lab in labels:
            row = [lab]
            for n in hz:
                p = self.point(lab, n)
                row.append(f"{_fmt(1e6 * p.step.median)} ({_fmt(1e6 * p.step.p99)})" + ("" if p.passed else " FAILED"))
            row.append("/".join(str(self.point(lab, n).steps) for n in hz))
            body.append(row)
        if "nmpc-ipopt" in labels:
            for lab in labels:
                if lab.startswith("nmpc-ipopt"):
                    continue
                sp = [self.point(lab, n).speedup_vs_ipopt for n in hz]
                body.append([f"  IPOPT / {lab}", *["-" if v is None else (f"{v:.0f}x" if v >= 100 else f"{v:.3g}x")
                                                    for v in sp], ""])
        lines = [f"{self.model}: scenario {_scenario_text(self.scenario)}, road {self.road!r}, "
                 f"Ts = {1e3 * self.Ts:g} ms; median (p99) step time [us] over "
                 f"Np {list(hz)}; {self.date_utc}",
                 f"machine: {self.machine.summary()}", "", *_align(head, body, left=1), "",
                 f"{self.options.repeat} timed run(s) per point, {self.options.warmup} warm-up steps dropped per run",
                 f"correctness: {sum(p.passed for p in self.points)}/{len(self.points)} passed"
                 + ("" if self.passed else " (FAILED: " + ", ".join(
                     f"{p.label}@Np={p.Np}" for p in self.points if not p.passed) + ")"),
                 f"wall time {self.wall_s:.1f} s"]
        return "\n".join(lines)

    def plot(self, path: str | Path) -> Path:
        """Log-log plot of median step time (p99 as a band) against Np, saved as PNG (matplotlib Agg)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(10, 5))
        for lab in self.labels:
            pts = sorted((p for p in self.points if p.label == lab), key=lambda p: p.Np)
            x = [p.Np for p in pts]
            med = [p.step.median for p in pts]
            p99 = [p.step.p99 for p in pts]
            (line,) = ax.loglog(x, med, "o-", label=f"{lab} (median)")
            ax.fill_between(x, med, p99, color=line.get_color(), alpha=0.15)
            for p in pts:
                if not p.passed:
                    ax.plot([p.Np], [p.step.median], "x", color="red", ms=10)
        ax.axhline(self.Ts, color="k", lw=0.8, ls="--", label=f"deadline Ts = {1e3 * self.Ts:g} ms")
        from matplotlib.ticker import NullFormatter, ScalarFormatter

        ax.set_xticks(list(self.options.horizons))
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(f"prediction horizon Np (MPC-DF QP variables = Np * nu = Np * {self.nu})")
        ax.set_ylabel("controller step time [s]")
        ax.set_title(f"{self.model}, scenario {_scenario_text(self.scenario)}, road {self.road!r}: "
                     f"step time vs horizon (band: median..p99)", fontsize=9)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        return save_figure(fig, path, self.machine.summary()[:150])


def run_scaling(
    options: ScalingOptions | None = None,
    *,
    progress: Callable[[str], None] | None = None,
    **option_fields: Any,
) -> ScalingReport:
    """Run the scaling study (module docstring).

    Parameters
    ----------
    options : ScalingOptions, optional
        All options; or give its fields as keywords (not both).
    progress : callable, optional
        Called with a line of text per run.
    **option_fields
        :class:`ScalingOptions` fields.

    Returns
    -------
    ScalingReport

    Raises
    ------
    UnknownOptionError, ConfigurationError
        As :func:`flatmpc.bench.run_bench`.
    """
    from flatmpc.bench.machine import machine_info
    from flatmpc.experiment import Experiment, default_scenario
    from flatmpc.model_loader import load_model

    if options is not None and option_fields:
        raise ConfigurationError("run_scaling: give either options= or option keywords, received both.")
    if options is None:
        valid = list(ScalingOptions.__dataclass_fields__)
        for k in option_fields:
            if k not in valid:
                raise UnknownOptionError("run_scaling option", k, valid)
        options = ScalingOptions(**option_fields)
    t0 = time.perf_counter()
    date = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    machine = machine_info()
    loaded = load_model(options.model)
    sc = loaded.select_scenario(options.scenario) or default_scenario(loaded.system)
    name = options.scenario if options.scenario is not None else ("default" if loaded.scenario is not None else None)
    base, _ = expand_specs(list(options.controllers))
    say = progress or (lambda _s: None)
    exps: dict[int, Any] = {}
    points: list[ScalingPoint] = []
    road = options.road
    for Np in options.horizons:
        groups: dict[int, list[CaseSpec]] = {}
        for s in base:
            groups.setdefault(options.steps_for(s.controller, Np), []).append(s)
        reports: dict[str, tuple[BenchReport, Any]] = {}
        for steps, specs in groups.items():
            if steps not in exps:
                exps[steps] = Experiment.from_model(loaded, scenario=sc, road=options.road, duration=steps * sc.Ts,
                                                    keep_going_on_divergence=True)
            exp = exps[steps]
            road = str(getattr(exp.disturbance, "name", exp.road_name))
            bopts = BenchOptions(model=options.model, road=options.road, steps=steps, repeat=options.repeat,
                                 warmup=options.warmup, backend_rtol=options.backend_rtol, sqp_rtol=options.sqp_rtol,
                                 scenario=options.scenario)
            say(f"Np = {Np}: {', '.join(s.label for s in specs)} over {steps} steps")
            rep = _bench(exp, [s.with_overrides(Np=Np) for s in specs], bopts, machine, {}, (), progress, (), name)
            for s in specs:
                reports[s.label] = (rep, rep.row(s.with_overrides(Np=Np).label))
        ip = reports.get("nmpc-ipopt")
        for s in base:
            _, row = reports[s.label]
            nvar = Np * loaded.system.nu if s.controller.startswith("mpc-df") else Np * (
                loaded.system.nx + loaded.system.nu)
            speed = None
            if ip is not None and row.step.median > 0:
                speed = float(ip[1].step.median / row.step.median)
            points.append(ScalingPoint(Np, s.label, s.controller, nvar, reports[s.label][0].steps, row.step,
                                       row.solver, speed, row.check.passed, row.check.as_dict()))
    return ScalingReport(options, loaded.name, road, float(sc.Ts), loaded.system.nu, loaded.system.nx, date, machine,
                         tuple(points), time.perf_counter() - t0, name)
