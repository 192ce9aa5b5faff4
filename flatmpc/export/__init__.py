"""flatmpc.export: an MPC-DF controller as a self-contained C library (``flatmpc export``).

Call contract
-------------
``res = export_mpc_df(controller, out_dir, experiment=exp)`` reads the controller once
(:func:`flatmpc.controllers.mpc_df.extraction.extract`, the only module that touches its internals),
writes the C sources, header, Makefile and CMakeLists (:mod:`flatmpc.cgen`, the generator below the
controllers that their C step uses too; ``flatmpc.export.cgen`` and ``flatmpc.export.extract``
re-export both) and, with an
experiment, runs the Python controller in closed loop over it and writes the recording as
``replay.bin`` (:mod:`flatmpc.export.replay`) for the C test and bench. Supported: MPC-DF
(``"paper"`` or ``"preview"`` disturbance model), linear or nonlinear state maps, bounds on v;
and MPC-DF with QP rows (input limits, soft or hard state limits): the controller's own C step with
rows (:mod:`flatmpc.cgen.rows_step`), read by
:func:`flatmpc.controllers.mpc_df.extraction_rows.extract_rows` and written by
:mod:`flatmpc.cgen.render_rows`, for the configurations that step supports (a linear state map,
the hold re-discretized along the plan, the preview model, DAQP; anything else: ConfigurationError
naming it); for a nonlinear state map the controller's nonlinear-map C step with rows
(:mod:`flatmpc.cgen.nonlinear_step`), read by
:func:`flatmpc.controllers.mpc_df.extraction_nonlinear.extract_nonlinear` and written by
:mod:`flatmpc.cgen.render_nonlinear` (linearized along the plan, input limits, DAQP; a reference that
moves as a run-time input). Their recording carries the whole plan per step (replay version 2; 3 with
the reference per step) and replays through :mod:`flatmpc.export.rows`.

Files: the output folder is checked first (:func:`flatmpc.simulation.files.check_output_dir`),
everything is written into a temporary folder inside it and moved into place only when all of
it was written (``replay.bin`` last), so a failure (a full disk, Ctrl-C) leaves the folder as it
was: no partial or truncated source.

See ``docs/export_c.md`` for the C API and for dropping the library into a firmware project.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from flatmpc.errors import FileError
from flatmpc.export.build import build_program, build_shared, compiler_or_reason, run_program
from flatmpc.export.cgen import check_export_size, write_sources

# through the re-exporting submodule, so that ``flatmpc.export.extract`` stays the function once that
# submodule is imported (an import binds the submodule on the package; this import binds the name after it)
from flatmpc.export.extract import ExportData, extract
from flatmpc.export.replay import ExportedLibrary, Recording, compare, read_replay, record, self_spread, write_replay
from flatmpc.export.rows import RowsLibrary, RowsReplayComparison, compare_rows
from flatmpc.simulation.files import check_output_dir

__all__ = [
    "ExportData",
    "ExportResult",
    "ExportedLibrary",
    "Recording",
    "RowsLibrary",
    "RowsReplayComparison",
    "build_program",
    "build_shared",
    "compare",
    "compare_rows",
    "compiler_or_reason",
    "export_mpc_df",
    "extract",
    "has_rows",
    "load_library",
    "read_replay",
    "record",
    "run_program",
    "write_replay",
]


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_mpc_df` wrote.

    Attributes
    ----------
    out_dir : pathlib.Path
    data : ExportData or RowsExportData
        The controller's export data (dimensions, functions, constants); RowsExportData for the
        step with QP rows.
    files : dict of role to pathlib.Path
        The written sources and build files.
    recording : Recording or None
        The Python controller's closed-loop run (also in ``replay.bin``), when an experiment was given.
    simulation : SimulationResult or None
        That run.
    """

    out_dir: Path
    data: Any
    files: dict[str, Path]
    recording: Recording | None
    simulation: Any

    @property
    def tag(self) -> str:
        """The C prefix of the library (``mpcdf_<model>``)."""
        return self.data.tag


def export_mpc_df(controller: Any, out_dir: str | Path, *, experiment: Any = None) -> ExportResult:
    """Write the C library of an MPC-DF controller (module docstring).

    Parameters
    ----------
    controller : MPCDFController
        A freshly built controller (it is extracted before the recording run).
    out_dir : str or pathlib.Path
        Output directory (created; existing files of the same names are overwritten).
    experiment : Experiment, optional
        When given, the controller is simulated over it and ``replay.bin`` is written.

    Raises
    ------
    ConfigurationError
        The controller uses features the export does not support (the message says which).
    """
    out = check_output_dir(out_dir, "export folder")
    rows = has_rows(controller)
    if rows and not getattr(controller, "linear", True):
        from flatmpc.cgen.render_nonlinear import write_nonlinear_sources
        from flatmpc.controllers.mpc_df.extraction_nonlinear import extract_nonlinear

        data, write = extract_nonlinear(controller), write_nonlinear_sources
    elif rows:
        from flatmpc.cgen.render_rows import write_rows_sources
        from flatmpc.controllers.mpc_df.extraction_rows import extract_rows

        data, write = extract_rows(controller), write_rows_sources
    else:
        data, write = extract(controller), write_sources
        check_export_size(data)  # before the recording run: a refused export costs nothing
    if rows:  # the fallback laws and the input guard's data, and the notes on what the C still does otherwise
        from dataclasses import replace

        from flatmpc.export.fallback import fallback_data, fallback_notes

        data = replace(data, fallback=MappingProxyType(fallback_data(controller)), notes=fallback_notes(controller))
    rec = sim = None
    if experiment is not None:
        rec, sim = record(experiment, controller, plan=rows)
        if rows and getattr(controller, "linear", True):
            # the Python step's own spread under rounding of its measurements, the replay tolerance's floor: measured
            # on a twin, so that the exported controller keeps the recording's state and counters
            from dataclasses import replace

            twin = type(controller)(controller.system, controller.maps, replace(controller.options, engine="python"),
                                    p=controller.p, name=controller.name)
            base = rec if getattr(controller, "engine", "python") == "python" else None
            su, sp = self_spread(twin, rec, float(controller.options.Ts), base=base)
            data = replace(data, reals=MappingProxyType({**data.reals, "spread_u": su, "spread_plan": sp}))
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".partial_{os.getpid()}_", dir=out))
    try:
        try:
            staged = write(data, stage)
            if rec is not None:
                staged["replay"] = write_replay(stage / "replay.bin", rec)
        except OSError as exc:
            raise FileError(f"export: writing the C library into {str(out)!r} failed: {exc.strerror or exc}; "
                            "nothing was written (the folder is as it was). Free disk space or write to another "
                            "folder.") from exc
        files = {}
        for role, path in sorted(staged.items(), key=lambda kv: kv[0] == "replay"):  # replay.bin last
            files[role] = out / path.relative_to(stage)
            files[role].parent.mkdir(exist_ok=True)
            os.replace(path, files[role])
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    shutil.rmtree(stage, ignore_errors=True)
    return ExportResult(out, data, files, rec, sim)


def has_rows(controller: Any) -> bool:
    """Whether an MPC-DF controller's QP has rows (input limits or state constraints): the export of the
    step with rows."""
    return bool(getattr(controller, "n_state_rows", 0) or getattr(controller, "force_limits", False))


def load_library(result: ExportResult, so_path: str | Path | None = None) -> Any:
    """Build (unless ``so_path`` is given) and load the double-precision shared library of an export:
    an :class:`ExportedLibrary`, or a :class:`RowsLibrary` for the step with QP rows."""
    d = result.data
    so = Path(so_path) if so_path is not None else build_shared(result.out_dir, d.tag)
    if not isinstance(d, ExportData):
        return RowsLibrary(so, d)
    return ExportedLibrary(so, d.tag, d.nx, d.nu, d.n_dbar, d.Np * d.n_dbar if d.preview else 0, v_lo=d.v_lo,
                           v_hi=d.v_hi)
