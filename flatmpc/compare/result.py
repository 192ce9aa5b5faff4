"""The result of :func:`flatmpc.compare.compare`: per-controller runs, the table, JSON/CSV files and plots."""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.metrics import Metrics
from flatmpc.simulation import SimulationResult
from flatmpc.simulation.files import atomic_write_text, finite_json

__all__ = ["REFUSED", "ComparisonResult", "ControllerRun", "RefusedController", "StepTiming"]

REFUSED = "refused"
"""The table's and the CSV's cell of a controller that refused the configuration."""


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
        meta = self.result.metadata
        how = {k.removeprefix("controller_"): v for k, v in meta.items()  # how the controller ran (assembly)
               if k.startswith("controller_") and k != "controller_warning"}
        return {**extra,
            "controller": self.name,
            "configuration": how,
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


@dataclass(frozen=True)
class RefusedController:
    """A controller that refused the comparison's configuration when it was built (no run).

    Attributes
    ----------
    name : str
        Registry name of the controller.
    error : str
        The exception's type name (``"ConfigurationError"``).
    message : str
        Its message: what the controller cannot do, and what to do instead.
    position : int
        Its place in the controllers asked for (0-based): the table keeps that order.
    """

    name: str
    error: str
    message: str
    position: int

    def line(self) -> str:
        """The one line that says why and what to do."""
        return (f"{self.name} refused the configuration ({self.error}): {self.message} The comparison goes on "
                f"without it; change what the message names, or leave {self.name} out of the controllers.")

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly record."""
        return {"controller": self.name, "refused": True, "error": self.error, "message": self.message}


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
    refused : tuple of RefusedController
        The controllers that refused the configuration (a "refused" column in the table, CSV
        and JSON, in the order asked for).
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
    refused: tuple[RefusedController, ...] = ()

    def _columns(self) -> list[ControllerRun | RefusedController]:
        """The runs and the refused controllers in the order they were asked for."""
        cols: list[ControllerRun | RefusedController] = list(self.runs)
        for r in sorted(self.refused, key=lambda x: x.position):
            cols.insert(min(r.position, len(cols)), r)
        return cols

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
                out.append((f"estimation error rms {k}", _entry_unit(k, units),
                            [None if e is None else e.rms.get(k) for e in ests]))
            out.append(("estimate within 3 sigma", "%", [None if e is None else 100.0 * e.within_3sigma_all
                                                          for e in ests]))
            out.append(("estimator step median", "ms", [None if e is None else 1e3 * e.step_median for e in ests]))
            out.append(("estimator step p99", "ms", [None if e is None else 1e3 * e.step_p99 for e in ests]))
        return out

    def preview_note(self) -> str | None:
        """A note when some runs read the disturbance ahead (a preview) and others only its present value, on a
        disturbance that moves: the costs are then not like for like (None otherwise)."""
        reads = {r.name: int(r.result.metadata.get("controller_n_preview", 0)) for r in self.runs}
        if not (any(reads.values()) and not all(reads.values()) and self.runs and self.runs[0].result.d.size
                and np.any(self.runs[0].result.d != 0.0)):
            return None
        if any(r.result.estimate is not None for r in self.runs):  # the preview is the estimate's: none sees ahead
            return None
        blind = [n for n, k in reads.items() if not k]
        ahead = [f"{n} ({k} samples)" for n, k in reads.items() if k]
        return (f"{', '.join(ahead)} read the disturbance ahead, {', '.join(blind)} only its present value: the "
                "comparison is not like for like; mpc-df-preview (or disturbance_model='preview') reads it ahead, "
                "nmpc's preview=False does not.")

    def terminal_note(self) -> str | None:
        """A note when some predictive runs end their horizon with a terminal weight and others without: their costs
        are of different problems (a half car's MPC-DF with the DARE weight 22 % below NMPC's J, equal without it)."""
        ends = {r.name: r.result.metadata.get("controller_terminal_cost") for r in self.runs}
        ends = {n: t for n, t in ends.items() if isinstance(t, str)}
        weighted = [f"{n} (terminal_cost={t!r})" for n, t in ends.items() if t != "none"]
        plain = [n for n, t in ends.items() if t == "none"]
        if not weighted or not plain:
            return None
        verb = "ends" if len(weighted) == 1 else "end"
        return (f"{', '.join(weighted)} {verb} the horizon with a terminal weight, {', '.join(plain)} without: the "
                "closed loops answer different problems; --set <controller>.terminal_cost=none compares like for like.")

    def table(self) -> str:
        """One aligned text table: a row per metric, a column per controller ("refused" in every cell of one
        that refused the configuration), under the header and the :meth:`preview_note`."""
        cols = self._columns()
        head = ["metric", "unit", *[c.name + (" (diverged)" if isinstance(c, ControllerRun) and c.diverged else "")
                                    for c in cols]]
        body = [[m, u, *_cells(cols, [_fmt(v) for v in vals])] for m, u, vals in self.rows()]
        if not body and self.refused:
            body = [["(no run)", "-", *_cells(cols, [])]]
        widths = [max(len(row[j]) for row in [head, *body]) for j in range(len(head))]

        def line(row: list[str]) -> str:
            cells = enumerate(zip(row, widths, strict=True))
            return "  ".join(c.ljust(w) if j < 2 else c.rjust(w) for j, (c, w) in cells)

        ts = f"{self.Ts:g} s" if self.Ts >= 1.0 else f"{1e3 * self.Ts:g} ms"
        title = (f"{self.model}: road {self.road!r}, {self.duration:g} s at Ts = {ts}; "
                 f"comparison wall time {self.wall_seconds:.1f} s")
        notes = [f"note: {n}" for n in (self.preview_note(), self.terminal_note()) if n is not None]
        return "\n".join([title, *self.header, *notes, line(head), line(["-" * w for w in widths]),
                          *[line(b) for b in body]])

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary of the comparison."""
        return {"model": self.model, "road": self.road, "Ts": self.Ts, "duration": self.duration,
                "wall_s": self.wall_seconds, "header": list(self.header),
                "controllers": [c.as_dict() for c in self._columns()]}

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
        cols = self._columns()
        w.writerow(["metric", "unit", *[c.name for c in cols]])
        for m, u, vals in self.rows():  # no value (or a non-finite one): an empty cell
            w.writerow([m, u, *_cells(cols, ["" if v is None or not math.isfinite(float(v)) else repr(float(v))
                                             for v in vals])])
        atomic_write_text(paths[0], text)  # whole files or none (a full disk keeps the old ones)
        atomic_write_text(paths[1], buf.getvalue())
        if plots and self.runs:  # every controller refused: nothing to draw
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


def _cells(cols: list[ControllerRun | RefusedController], run_cells: list[str]) -> list[str]:
    """One row's cells in column order: the runs' own, "refused" for a refused controller."""
    it = iter(run_cells)
    return [REFUSED if isinstance(c, RefusedController) else next(it) for c in cols]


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


def _duplicate_input_rows(result: SimulationResult) -> set[str]:
    """Metric rows of inputs whose log equals a quantity's (e.g. FA and actuator_force): listed once."""
    out: set[str] = set()
    for i, name in enumerate(result.input_names):
        for j in range(result.q.shape[1]):
            if result.q.shape[0] and np.array_equal(result.u[:, i], result.q[:, j]):
                out.update({f"peak {name}", f"rms {name}"})
                break
    return out


def _entry_unit(name: str, units: Mapping[str, str]) -> str:
    """The unit of an estimate's entry: its own, or a disturbance chain's derivative ``d_dK`` its base's per s^K."""
    if name in units:
        return units[name]
    base, sep, order = name.rpartition("_d")
    if sep and order.isdigit() and units.get(base):
        k = int(order)
        return f"{units[base]}/s" + (f"^{k}" if k > 1 else "")
    return ""
