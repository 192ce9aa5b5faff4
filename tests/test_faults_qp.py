"""Fault injection, QP backends: ProxSuite on an infeasible QP reports the infeasibility (not
MAX_ITER after thousands of iterations), and its iterations are capped from the deadline.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from flatmpc.controllers.mpc_df.options import MPCDFOptions
from flatmpc.qp import QPProblem, QPSettings, QPStatus, make_qp_solver


def _problem(row_low: float, n: int = 20) -> QPProblem:
    """20 variables in [-1, 1] with one row sum(x) >= row_low: infeasible above 20."""
    rng = np.random.default_rng(3)
    M = rng.normal(size=(n, n))
    return QPProblem(M @ M.T + np.eye(n), rng.normal(size=n), -np.ones(n), np.ones(n), np.ones((1, n)),
                     np.array([row_low]), np.array([np.inf]))


@pytest.mark.parametrize("time_limit", [None, 2e-3])
def test_proxsuite_reports_an_infeasible_qp(time_limit: float | None) -> None:
    qp = make_qp_solver("proxsuite", _problem(50.0), QPSettings(time_limit=time_limit))
    rng = np.random.default_rng(0)
    for _ in range(3):
        res = qp.solve(rng.normal(size=20))
        assert res.status == QPStatus.PRIMAL_INFEASIBLE and not res.ok, res.backend_status
        assert "admit no point" in res.backend_status


def test_proxsuite_iterations_are_capped_from_the_deadline() -> None:
    free = make_qp_solver("proxsuite", _problem(50.0))
    capped = make_qp_solver("proxsuite", _problem(50.0), QPSettings(time_limit=2e-3))
    g = np.ones(20)
    free.solve(g)
    capped.solve(g)  # the first: proven infeasible on the main workspace
    capped.solve(g)  # the second builds the capped workspace
    assert capped.capped_max_iter is not None and capped.capped_max_iter < 1000
    t0 = time.perf_counter()
    res = capped.solve(g)  # while the QPs stay infeasible: on the capped workspace
    wall = time.perf_counter() - t0
    slow = free.solve(g)
    assert res.status == QPStatus.PRIMAL_INFEASIBLE
    assert res.iterations < slow.iterations / 3
    assert wall < 0.05  # about the 2 ms limit; generous for a loaded machine


def test_feasible_solves_after_an_infeasible_streak_are_the_uncapped_ones() -> None:
    """Feasible QPs never run to the cap: after the streak the result is the plain solver's."""
    qp = make_qp_solver("proxsuite", _problem(15.0), QPSettings(time_limit=2e-3))
    ref = make_qp_solver("proxsuite", _problem(15.0))
    g = np.linspace(-1.0, 1.0, 20)
    for low in (50.0, 50.0, 30.0, 15.0, 10.0):  # infeasible, infeasible, infeasible, feasible, feasible
        res = qp.solve(g, l=np.array([low]))
        if low > 20.0:
            assert res.status == QPStatus.PRIMAL_INFEASIBLE
            continue
        ref.reset_warm_start()
        want = ref.solve(g, l=np.array([low]))
        assert res.status == want.status == QPStatus.SOLVED
        np.testing.assert_allclose(res.x, want.x, atol=1e-7)


def test_a_feasible_qp_still_solves_under_the_cap() -> None:
    qp = make_qp_solver("proxsuite", _problem(15.0), QPSettings(time_limit=5e-3))
    res = qp.solve(np.ones(20))
    assert res.status == QPStatus.SOLVED and res.x.sum() >= 15.0 - 1e-6


def test_mpc_df_passes_its_sample_time_as_the_deadline() -> None:
    assert MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0).qp_settings().time_limit == 0.01
    with pytest.raises(ValueError, match="time_limit"):
        QPSettings(time_limit=-1.0)
