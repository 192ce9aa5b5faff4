"""flatmpc.cgen: the C sources of an MPC-DF step, generated from its data (below the controllers).

Call contract
-------------
``texts, runtime = render_sources(data, runtime_data=...)`` and ``write_sources(data, out_dir)``
(:mod:`.render`) turn an :class:`~.data.ExportData` (:mod:`.data`) into the C library's sources:
the CasADi Functions through CasADi's CodeGenerator, the controller and its header from the
templates (``templates/``), the box-QP solver, the replay harness and the build files.

The step with QP rows (linear state maps): :mod:`.rows_qp` (the data flow, the soft-row QP on the
vendored DAQP of :mod:`.daqp_c`), :mod:`.force_qp` (actuator rows, QP, re-linearization),
:mod:`.residual` (the residual along the plan), :mod:`.condense` (the re-discretization and the
re-condensing) and :mod:`.rows_step` (the whole step as one library and one call), built by
``controllers/mpc_df/c_engine_rows.py`` from the controller's data and exported by
:mod:`.render_rows`; for nonlinear state maps :mod:`.nonlinear_step` (built by
``controllers/mpc_df/c_engine_nonlinear.py``).

Layers: this package imports the compiled layer, never a controller or the export. The data come
from :func:`flatmpc.controllers.mpc_df.extraction.extract` (the controller's layer); the
controller's C step (:mod:`flatmpc.controllers.mpc_df.c_engine`) and ``flatmpc export``
(:mod:`flatmpc.export`) both call it. ``flatmpc.export.cgen`` re-exports :mod:`.render`.
"""

from __future__ import annotations

from flatmpc.cgen.data import PER_STEP_INPUTS, ExportData, StepFunction
from flatmpc.cgen.render import (
    C_SOURCES,
    RUNTIME_STATE_FIELDS,
    TEMPLATES,
    check_export_size,
    render_sources,
    write_sources,
)

__all__ = ["C_SOURCES", "PER_STEP_INPUTS", "RUNTIME_STATE_FIELDS", "TEMPLATES", "ExportData", "StepFunction",
           "check_export_size", "render_sources", "write_sources"]
