"""MPC-DF's iterations on the plant's samples when plans ride an input limit: the merit's weight on hard rows.

The QP's actuator rows hold a limit the plan rides to first order; the plant's samples exceed it to second order.
Weighed at ``soft_penalty`` (1e4 per unit of the limit's width) that excess made every QP step and every fraction
down to 1/64 raise the merit: the steps kept the shifted previous plan, and the closed loop's cost stayed above
NMPC's on the same sampled OCP (a user's chemostat +13 %, the CSTR below +3.0 %). With ``merit_multipliers=True``
the hard rows are weighed at :data:`~flatmpc.controllers.mpc_df.merit.MERIT_WEIGHT` times their largest multiplier
(not the default: the maglev's coil start at Np = 50 went from +2.9 % to +16 % with it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.bench.cost import run_cost
from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df import iterated
from flatmpc.experiment import Experiment

MODELS = Path(__file__).with_name("natural_models")
needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


@pytest.fixture(scope="module")
def cstr() -> Experiment:
    return Experiment.from_model(str(MODELS / "cstr.py"))


def test_the_samples_iterations_reach_nmpc_cost_where_the_plans_ride_a_limit(cstr: Experiment) -> None:
    """The CSTR's scenario: MPC-DF (the Python step on the plant's samples, the OCP NMPC solves) at most 0.05 % above
    NMPC-IPOPT's closed-loop J (measured 0.07 % below; with the hard rows at soft_penalty 3.0 % above)."""
    J_nmpc = run_cost(cstr, cstr.run("nmpc-ipopt"))
    c = cstr.make_controller("mpc-df", engine="python", merit_multipliers=True)
    assert c._plan_sample is not None and c.force_limits and not c.rows.layout.soft_mask.any()
    r = cstr.run(c)
    J = run_cost(cstr, r)
    assert J / J_nmpc - 1.0 < 5e-4, (J, J_nmpc)


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow  # a C step's first compile and two closed loops: over 10 s
def test_the_c_step_weighs_the_merit_as_the_python_step(cstr: Experiment) -> None:
    """The C step's closed loop (flatmpc_nl_parts.h's merit and multiplier_weight) equals the Python step's."""
    r = cstr.run(cstr.make_controller("mpc-df", engine="python", merit_multipliers=True))
    cc = cstr.make_controller("mpc-df", engine="c", merit_multipliers=True)
    rc = cstr.run(cc)
    np.testing.assert_allclose(rc.u, r.u, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(r.u))))
    assert abs(run_cost(cstr, rc) / run_cost(cstr, r) - 1.0) < 1e-9


def test_the_merit_weight_follows_the_hard_rows_multipliers(cstr: Experiment) -> None:
    """The weight is the largest hard-row multiplier in the merit's units: zero where every row's multiplier is
    zero (no row active), positive where one is active; both occur on the CSTR's run."""
    c = cstr.make_controller("mpc-df", engine="python", merit_multipliers=True)
    seen: list[tuple[float, float]] = []
    orig = iterated._multiplier_weight

    def spy(ctrl: object, y: np.ndarray | None) -> float:
        w = orig(ctrl, y)
        seen.append((w, 0.0 if y is None else float(np.max(np.abs(y), initial=0.0))))
        return w

    iterated._multiplier_weight = spy
    try:
        cstr.run(c)
    finally:
        iterated._multiplier_weight = orig
    assert any(y > 0 for _, y in seen) and any(y == 0 for _, y in seen), seen[:5]
    assert all((w > 0) == (y > 0) for w, y in seen), seen[:5]
