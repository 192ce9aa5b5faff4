"""The C step with rows sums the prediction's sensitivities to the plan (Psi, W3) over each stage's own part of the
plan only: a stage's state depends on the plan's entries up to its stage. ``c_engine_rows.causal`` checks it of
the constructed prediction (the engine refuses one that is not)."""

from __future__ import annotations

import numpy as np

from flatmpc.controllers.mpc_df.c_engine_rows import causal


def test_causal_tells_a_stage_that_reads_a_later_plan_entry() -> None:
    W = np.tril(np.ones((3, 3)))  # three stages, nx = nu = 1
    assert causal(W, 1, 1)
    W[0, 2] = 1e-300
    assert not causal(W, 1, 1)
    assert causal(np.kron(np.tril(np.ones((3, 3))), np.ones((2, 1))), 2, 1)  # nx = 2
