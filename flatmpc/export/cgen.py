"""The C sources of an exported MPC-DF controller: :mod:`flatmpc.cgen.render`, re-exported here (the
generator sits below the controllers, :mod:`flatmpc.cgen`; this name keeps ``flatmpc.export.cgen`` working)."""

from __future__ import annotations

from flatmpc.cgen.data import ExportData, StepFunction
from flatmpc.cgen.render import (
    C_SOURCES,
    RUNTIME_STATE_FIELDS,
    SINGLE_TOL_U,
    SINGLE_TOL_V,
    TEMPLATES,
    check_export_size,
    double_tolerance,
    estimate_source_bytes,
    render_sources,
    single_tolerance,
    write_sources,
)

__all__ = ["C_SOURCES", "RUNTIME_STATE_FIELDS", "SINGLE_TOL_U", "SINGLE_TOL_V", "TEMPLATES", "ExportData",
           "StepFunction", "check_export_size", "double_tolerance", "estimate_source_bytes", "render_sources",
           "single_tolerance", "write_sources"]
