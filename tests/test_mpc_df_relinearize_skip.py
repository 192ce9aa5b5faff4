"""MPC-DF's re-linearization skips a re-solve whose point is known (rows._relinearize, _rows_inactive).

After a solve, the actuator rows are linearized again along the new plan; when none of them is active
at the solution (multiplier zero, inside its bounds by more than the primal tolerance) and the new
rows hold there, the solution satisfies the new QP's KKT conditions and the re-solve would return it.
Here the same closed loops run with the re-solves forced (``rows.exact_skip`` off): every input, the
closed-loop cost and the soft limit's excess equal the skipping loop's to 1e-9 relative, with fewer
solves; the C step with rows (which skips by the same rule) equals both. Systems: the quarter car's
highway_bump (soft travel rows, hard force rows; and with the force rows soft from stage 3 on) and our
own drag cart (tests/models_rows/drag_cart.py: force and speed limits binding). The C kernel's own
re-solve of every skipped one is compared in tests/test_cgen_force_qp.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment
from flatmpc.metrics import closed_loop_cost
from flatmpc.scenario import Limits

HERE = Path(__file__).parent

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled  # the generated-C path (tests/conftest.py)


def _measure(exp: Experiment, c) -> tuple[np.ndarray, float, list[tuple[int, float]]]:
    """The loop's inputs, its closed-loop cost (as ``flatmpc compare``, v the controller's) and every soft
    limit's (samples beyond by more than 1e-6 of its width, largest excess)."""
    r = exp.run(c)
    sc, system, n = exp.scenario, exp.system, r.n_steps
    J = float(closed_loop_cost(r, sc.cost.Q_matrix(system.state_names) + 0.0, sc.cost.R_matrix(system.nu),
                               quantity_weights=dict(sc.cost.quantities), reference=sc.reference, maps=exp.maps))
    soft = []
    for _, kind, i, lo, hi in exp.limits.soft:
        s = r.x[:n, i] if kind == "state" else r.q[:n, i]
        exc = np.maximum(np.maximum(s - hi, lo - s), 0.0)
        tol = 1e-6 * Limits.soft_scale(lo, hi)  # as benchmarks/limits_acceptance.py counts a sample beyond
        soft.append((int(np.sum(exc > tol)), float(np.max(exc, initial=0.0))))
    return r.u[:n].copy(), J, soft


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), [
    ("quarter_car", "highway_bump", {}),
    ("quarter_car", "highway_bump", {"input_hard_stages": 3}),  # soft actuator rows from stage 3 on
    (str(HERE / "models_rows" / "drag_cart.py"), None, {}),
])
def test_skipped_resolves_would_return_the_same_plan(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    skip = exp.make_controller("mpc-df", engine="python", **opts)
    full = exp.make_controller("mpc-df", engine="python", **opts)
    full.rows.exact_skip = False
    cc = exp.make_controller("mpc-df", engine="c", **opts)
    (u_s, J_s, soft_s), (u_f, J_f, soft_f), (u_c, J_c, soft_c) = (_measure(exp, c) for c in (skip, full, cc))
    assert full.n_qp - skip.n_qp >= 20, (full.n_qp, skip.n_qp)  # the rule fires
    assert cc.n_qp == skip.n_qp
    for u, J, soft in ((u_s, J_s, soft_s), (u_c, J_c, soft_c)):
        assert np.max(np.abs(u - u_f) / (1.0 + np.abs(u_f))) <= 1e-9
        assert abs(J - J_f) <= 1e-9 * abs(J_f)
        assert [n for n, _ in soft] == [n for n, _ in soft_f]
        assert all(abs(a - b) <= 1e-9 * (1.0 + b) for (_, a), (_, b) in zip(soft, soft_f, strict=True))
