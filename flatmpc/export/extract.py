"""Reading an MPC-DF controller for export: :mod:`flatmpc.controllers.mpc_df.extraction`, re-exported here
(the data contract is :mod:`flatmpc.cgen.data`; this name keeps ``flatmpc.export.extract`` working)."""

from __future__ import annotations

from flatmpc.cgen.data import PER_STEP_INPUTS, ExportData, StepFunction
from flatmpc.controllers.mpc_df.extraction import (
    _constants,
    _runs,
    _select_outputs,
    _sparse_sym,
    _toeplitz_blocks,
    extract,
    general_step_function,
)

__all__ = ["PER_STEP_INPUTS", "ExportData", "StepFunction", "extract", "general_step_function"]
__all__ += ["_constants", "_runs", "_select_outputs", "_sparse_sym", "_toeplitz_blocks"]  # the tests' helpers
