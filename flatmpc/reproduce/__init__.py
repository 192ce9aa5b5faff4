"""The paper's experiment end to end: runs, Tables 2-3, claims, Figures 3-8, report, raw results.

Call contract
-------------
::

    from flatmpc.reproduce import reproduce
    res = reproduce("out/", duration=None, progress=print)   # -> ReproductionResult
    print(res.text())                                        # Tables 2-3 and the claims
    res.ok                                                   # False when a main run failed

``reproduce`` runs :data:`~flatmpc.reproduce.runs.DEFAULT_RUNS` (MPC-DF and DF-FF, the passive
suspension, MPC-DF with preview, and the diagnostics of "Where we differ") on the scenario of
``models/quarter_car.py`` and writes into ``out_dir``:

===============================  ===============================================================
file                             content
===============================  ===============================================================
``report.md``                    settings, Tables 2-3 vs the paper, claims, figures, solve time,
                                 "Where we differ from the paper, and why"
``results.json``                 every number of the report (tables, claims, findings, settings,
                                 per-run metrics and outcome)
``fig3_road_profile.png`` ...    Figures 3-8 (:data:`~flatmpc.reproduce.figures.FIGURES`)
``runs/<id>.npz``, ``.csv``      the log of every run that produced one (CSV with a JSON sidecar)
===============================  ===============================================================

Nothing is half-written: the output folder is checked before any run; every file is written
into a hidden staging folder inside ``out_dir`` and moved into place only at the end, after the
previous reproduction's files (those its ``results.json`` lists, the report, the figures and
``runs/``) are removed, with ``results.json`` last. An interrupted reproduction leaves the old
files as they were (or, interrupted while moving, a folder without ``results.json`` and with an
``INCOMPLETE`` marker), never old tables beside new logs. ``results.json`` holds no nan or inf
(``null`` instead).

A run that fails is recorded, not raised. When a **main** run (MPC-DF or DF-FF) fails, the tables,
figures and report cannot be made: ``reproduce`` still writes the logs and ``results.json``
(``"complete": false``) and returns a result with ``ok == False``; ``flatmpc reproduce`` exits 1.
A failing reference or diagnostic run (e.g. MPC-DF with preview) is a finding of the report.
"""

from __future__ import annotations

import inspect
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import flatmpc.reproduce.runs as run_module
from flatmpc.errors import ConfigurationError
from flatmpc.reproduce.runs import DEFAULT_RUNS, RunRecord, RunSpec, execute, run_by_id
from flatmpc.reproduce.staging import finite_json, publish, staging_folder
from flatmpc.reproduce.tables import ClaimVerdict, PaperTable, claims_text, evaluate_claims, paper_table
from flatmpc.simulation.files import check_output_dir

__all__ = ["DEFAULT_RUNS", "ReproductionResult", "RunRecord", "RunSpec", "reproduce"]

RESULTS_FORMAT = "flatmpc.reproduce"


@dataclass(frozen=True, eq=False)
class ReproductionResult:
    """Everything one reproduction produced.

    Attributes
    ----------
    out_dir : pathlib.Path
        Where the files were written.
    records : tuple of RunRecord
        One per run, in execution order.
    tables : tuple of PaperTable
        Table 2 (peak) and Table 3 (RMS); empty when a main run failed.
    claims : tuple of ClaimVerdict
        The headline claims, peak and RMS each (empty when a main run failed).
    results : mapping
        The content of ``results.json``.
    files : tuple of pathlib.Path
        Every file written.
    wall_s : float
        Wall time of the whole reproduction [s].
    """

    out_dir: Path
    records: tuple[RunRecord, ...]
    tables: tuple[PaperTable, ...]
    claims: tuple[ClaimVerdict, ...]
    results: Mapping[str, Any]
    files: tuple[Path, ...] = field(default_factory=tuple)
    wall_s: float = math.nan

    @property
    def failed_main(self) -> tuple[RunRecord, ...]:
        """The main runs (MPC-DF, DF-FF) that failed."""
        return tuple(r for r in self.records if r.spec.main and not r.ok)

    @property
    def ok(self) -> bool:
        """True when both main runs completed (the tables, figures and report exist)."""
        return not self.failed_main

    def record(self, run_id: str) -> RunRecord:
        """The record of one run by id (``"mpc-df"``, ``"dfff_zoh"``, ...)."""
        return run_by_id(self.records, run_id)

    def text(self) -> str:
        """Tables 2-3 and the claims as plain text (what ``flatmpc reproduce`` prints)."""
        if not self.ok:
            return "\n".join(f"main run {r.spec.id!r} failed: {r.error}" for r in self.failed_main)
        return "\n\n".join([*(t.text() for t in self.tables), claims_text(self.claims)])


def _settings(experiment: Any, records: Sequence[RunRecord], duration: float) -> dict[str, Any]:
    from flatmpc import paper

    sc = experiment.scenario
    system = experiment.system
    vmin, vmax = sc.v_bounds_array(system.nu)
    rec = {r.spec.id: r for r in records}
    dfff = rec.get("dfff")
    mpc = rec.get("mpc-df")
    ours = {"Ts": sc.Ts, "Np": sc.Np, "v_min": float(vmin[0]), "v_max": float(vmax[0]), "duration": duration}
    doc = inspect.getdoc(getattr(experiment.model.module, "scenario", None)) or ""
    K = (dfff.controller_gains.get("K") if dfff is not None else None) or [[]]
    return {
        "model": experiment.model.name,
        "model_file": str(experiment.model.path),
        "road": experiment.road_name,
        "Ts": sc.Ts,
        "Np": sc.Np,
        "duration": duration,
        "v_bounds": [float(vmin[0]), float(vmax[0])],
        "Q": {k: float(v) for k, v in sc.cost.Q.items()},
        "state_units": {s.name: s.unit for s in system.states},
        "R": float(sc.cost.R) if not isinstance(sc.cost.R, Sequence) else [float(r) for r in sc.cost.R],
        "terminal": None if sc.cost.terminal is None else {k: float(v) for k, v in sc.cost.terminal.items()},
        "quantity_weights": {k: float(v) for k, v in getattr(sc.cost, "quantities", {}).items()},
        "initial_state": sc.initial_state,
        "x0": {n: float(v) for n, v in zip(system.state_names, experiment.x0, strict=True)},
        "input_hold": sc.input_hold,
        "integrator": experiment.options.integrator,
        "substeps": experiment.options.substeps,
        "dfff_bandwidth": sc.dfff_bandwidth,
        "dfff_K": [float(k) for k in K[0]],
        "dfff_poles": dfff.controller_gains.get("closed_loop_poles", []) if dfff is not None else [],
        "dfff_options": dict(dfff.controller_options) if dfff is not None else {},
        "mpc_df_options": dict(mpc.controller_options) if mpc is not None else {},
        "mpc_df_describe": mpc.controller_summary if mpc is not None else "",
        "scenario_description": sc.description,
        "scenario_rationale": doc,
        "paper": dict(paper.PAPER_SETTINGS),
        "same_as_paper": {k: bool(math.isclose(float(ours[k]), float(paper.PAPER_SETTINGS[k]), rel_tol=1e-12))
                          for k in paper.PAPER_SETTINGS},
    }


def _run_entry(r: RunRecord, files: Sequence[Path], out: Path) -> dict[str, Any]:
    return {
        "label": r.spec.label,
        "controller": r.spec.controller,
        "role": r.spec.role,
        "purpose": r.spec.purpose,
        "input_hold": r.input_hold,
        "disturbance_derivatives": r.spec.disturbance_derivatives,
        "initial_state": r.spec.initial_state or "scenario",
        "overrides": {k: repr(v) for k, v in r.spec.overrides.items()},
        "x0": [float(v) for v in r.x0],
        "completed": r.ok,
        "error": r.error,
        "failed_at_s": r.failed_at_s,
        "n_steps": r.n_steps,
        "wall_s": r.wall_s,
        "n_events": 0 if r.result is None else len(r.result.events),
        "metrics": None if r.metrics is None else r.metrics.as_dict(),
        "files": [p.relative_to(out).as_posix() for p in files],
    }


def reproduce(
    out_dir: str | Path,
    *,
    duration: float | None = None,
    progress: Callable[[str], None] | None = None,
    runs: Sequence[RunSpec] | None = None,
) -> ReproductionResult:
    """Run the paper's experiment and write the report, figures, ``results.json`` and logs.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Output folder (created if needed; files of the same names are overwritten).
    duration : float, optional
        Simulated time [s] of every run; None: the paper's 14 s. Shorter runs are for tests; the
        report then says the settings differ from the paper's.
    progress : callable, optional
        Called with one line per finished simulation (name, steps, wall time, outcome) and one
        per written artefact group.
    runs : sequence of RunSpec, optional
        The runs (None: :data:`flatmpc.reproduce.runs.DEFAULT_RUNS`); must contain the main runs
        ``"mpc-df"`` and ``"dfff"``.

    Returns
    -------
    ReproductionResult
        Check ``.ok``: False when a main run failed (see the module docstring).

    Raises
    ------
    ConfigurationError
        ``runs`` lacks a main run, duplicate run ids, or a duration that is not a positive whole
        number of sample times.
    """
    from flatmpc.experiment import Experiment

    t0 = time.perf_counter()
    runs = run_module.DEFAULT_RUNS if runs is None else tuple(runs)
    ids = {s.id for s in runs}
    for main in ("mpc-df", "dfff"):
        if main not in ids:
            raise ConfigurationError(
                f"reproduce: the runs must include the main run {main!r} (Tables 2-3 compare MPC-DF and DF-FF); "
                f"received {sorted(ids)}."
            )
    final = check_output_dir(out_dir, "reproduction folder")  # before any run
    records = execute(runs, duration=duration, progress=progress)
    experiment = Experiment.from_model("quarter_car", duration=duration)
    dur = float(experiment.scenario.duration)
    final.mkdir(parents=True, exist_ok=True)
    with staging_folder(final) as out:
        return _write(out, final, records, experiment, dur, t0, progress)


def _write(out: Path, final: Path, records: tuple[RunRecord, ...], experiment: Any, dur: float, t0: float,
           progress: Callable[[str], None] | None) -> ReproductionResult:
    """Write every file into the staging folder ``out``, then publish them into ``final``."""
    from flatmpc import __version__, paper
    from flatmpc.reproduce.figures import write_figures
    from flatmpc.reproduce.findings import compute_findings, machine_info
    from flatmpc.reproduce.report import render_report

    run_dir = out / "runs"
    run_dir.mkdir(exist_ok=True)
    files: list[Path] = []
    run_files: dict[str, list[Path]] = {}
    for r in records:
        paths: list[Path] = []
        if r.result is not None and r.result.n_steps > 0:
            for suffix in (".npz", ".csv"):
                paths.append(r.result.save(run_dir / f"{r.spec.id}{suffix}"))
            paths.append(run_dir / f"{r.spec.id}.json")  # the CSV's sidecar
        run_files[r.spec.id] = paths
        files += paths

    settings = _settings(experiment, records, dur)
    results: dict[str, Any] = {
        "format": RESULTS_FORMAT,
        "flatmpc_version": __version__,
        "citation": paper.CITATION,
        "complete": False,
        "machine": machine_info(),
        "settings": settings,
        "runs": {r.spec.id: _run_entry(r, run_files[r.spec.id], out) for r in records},
    }
    failed_main = [r for r in records if r.spec.main and not r.ok]
    tables: tuple[PaperTable, ...] = ()
    claims: tuple[ClaimVerdict, ...] = ()
    mpc, dfff = run_by_id(records, "mpc-df"), run_by_id(records, "dfff")
    if (not failed_main and mpc.metrics is not None and dfff.metrics is not None and mpc.result is not None
            and dfff.result is not None):
        metrics = {"mpc-df": mpc.metrics, "dfff": dfff.metrics}
        tables = (paper_table("peak", metrics), paper_table("rms", metrics))
        claims = evaluate_claims(metrics)
        figures = write_figures(out, mpc.result, dfff.result, experiment.disturbance)
        files += figures
        if progress is not None:  # into the staging folder: the closing line names where they are published
            progress(f"wrote {len(figures)} figures")
        results.update(
            complete=True,
            tables={t.statistic: t.as_dict() for t in tables},
            claims=[c.as_dict() for c in claims],
            findings=compute_findings(records, experiment),
            figures=[p.name for p in figures],
        )
        results["wall_s"] = time.perf_counter() - t0
        report = out / "report.md"
        report.write_text(render_report(results, figures=figures, out_dir=out) + "\n")
        files.append(report)
    else:
        results["failed_main"] = {r.spec.id: r.error for r in failed_main}
        results["wall_s"] = time.perf_counter() - t0
    results_path = out / "results.json"
    results_path.write_text(json.dumps(finite_json(results), indent=1, allow_nan=False) + "\n")
    files.append(results_path)
    published = publish(out, final, files)
    if progress is not None:
        n_fig = len(results.get("figures", ()))
        progress(f"published {'report.md, ' if not failed_main else ''}results.json, "
                 + (f"{n_fig} figures " if n_fig else "") + f"and {len(records)} run logs in {final}")
    return ReproductionResult(final, records, tables, claims, results, published, time.perf_counter() - t0)
