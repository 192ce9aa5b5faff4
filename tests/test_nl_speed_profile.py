"""The per-phase profile of MPC-DF's C step for a nonlinear state map (flatmpc/cgen/nonlinear_step.py's fields
``prof`` and ``calls``): on the maglev switched on at 1 mA with its coil limit binding, every step's phases add up
to its total, each part's time lies within it, and the counted QPs are the step's QP solves.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.nonlinear_step import CALLS, PROFILE
from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

NATURAL = Path(__file__).parent / "natural_models"

pytestmark = [pytest.mark.compiled,
              pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")]


def test_the_profile_splits_each_step_into_its_phases() -> None:
    exp = Experiment.from_model(str(NATURAL / "maglev.py"), scenario="coil_start", duration=0.06,
                                limits={"u": (0.0, 15.0)})
    exp = replace(exp, scenario=replace(exp.scenario, Np=10))
    c = exp.make_controller("mpc-df", engine="c")
    assert c.engine == "c" and c._engine.nonlinear
    f = c._engine.fields
    assert f["prof"].size == len(PROFILE) and f["calls"].size == len(CALLS)
    rows: list[tuple[np.ndarray, np.ndarray, int]] = []
    step = c.step

    class Probe:
        def __getattr__(self, name: str) -> object:
            return getattr(c, name)

        def reset(self) -> None:
            c.reset()

        def step(self, t: float, x: np.ndarray, d: np.ndarray, p: np.ndarray) -> np.ndarray:
            n0 = c.n_qp
            u = step(t, x, d, p)
            rows.append((f["prof"].copy(), f["calls"].copy(), c.n_qp - n0))
            return u

    exp.run(Probe())
    assert len(rows) == 30
    phases = [PROFILE.index(n) for n in ("start", "feedback", "rediscretize", "chain", "starts", "sampled", "output")]
    parts = [PROFILE.index(n) for n in ("plan_lin", "sample_jac", "sample", "merit", "qp", "qp_solve")]
    for prof, calls, n_qp in rows:
        total = prof[PROFILE.index("total")]
        assert total > 0.0 and np.all(prof >= 0.0)
        assert abs(prof[phases].sum() - total) <= 1e-6 * total  # each phase ends where the next begins
        assert np.all(prof[parts] <= total)
        assert prof[PROFILE.index("qp_solve")] <= prof[PROFILE.index("qp")]
        assert calls[CALLS.index("qp")] == n_qp
    # from_flat along the plan on the cold steps (the first one at least); the steps that continue the samples'
    # converged plan call it on none
    plan_lin = [r[1][CALLS.index("plan_lin")] for r in rows]
    assert plan_lin[0] >= 1 and 0 in plan_lin
    # the plant's samples with their Jacobians along the plans iterated from, without them along the others tried;
    # a start or a trial whose merit is taken with its Jacobian is not sampled again, so that fewer passes go
    # without Jacobians than merits are computed (one per start and per trial)
    n = {name: sum(r[1][CALLS.index(name)] for r in rows) for name in ("sample_jac", "sample", "merit")}
    assert n["sample_jac"] > 0 and 0 < n["sample"] < n["merit"], n
