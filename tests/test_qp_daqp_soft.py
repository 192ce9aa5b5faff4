"""DAQP's own soft constraints (flatmpc.qp.daqp_soft) against the same QP with its slacks as variables.

The explicit form is :class:`flatmpc.controllers.limits_support.SoftRowsQP` on ProxSuite at a tight
tolerance (on the direct DAQP backend SoftRowsQP takes the native form itself).
"""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.controllers.limits_support import SoftRowsQP
from flatmpc.errors import ConfigurationError, DimensionError
from flatmpc.qp import QPProblem, QPSettings
from flatmpc.qp.daqp_soft import DaqpSoftRowsQP

TIGHT = QPSettings(eps_abs=1e-11, eps_rel=1e-11, max_iter=10000)


def _problem(seed: int) -> tuple[QPProblem, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n, msoft, mhard = int(rng.integers(3, 16)), int(rng.integers(1, 10)), int(rng.integers(0, 6))
    m = msoft + mhard
    G = rng.normal(size=(n, n))
    H = G @ G.T + n * np.eye(n)
    A = rng.normal(size=(m, n))
    u, l = rng.uniform(0.1, 2, m), -rng.uniform(0.1, 2, m)
    if seed % 4 == 0:
        l[: msoft // 2] = -np.inf  # one-sided soft rows
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    k = int(rng.integers(0, n))
    lb[:k], ub[:k] = -1.0, 1.5
    mask = np.zeros(m, dtype=bool)
    mask[rng.permutation(m)[:msoft]] = True
    q = rng.uniform(0.5, 3, msoft) * (0.01, 1.0, 100.0)[seed % 3]
    h = rng.uniform(0.5, 5, msoft)
    return QPProblem(H, rng.normal(size=n) * 20, lb, ub, A, l, u), mask, q, h


@pytest.mark.parametrize("seed", range(12))
def test_native_soft_rows_equal_the_explicit_slacks(seed: int) -> None:
    """x, the slacks, the row multipliers and the objective agree over warm solves in which g, A, the
    row bounds, H and the penalty change."""
    P, mask, q, h = _problem(seed)
    native = DaqpSoftRowsQP(P, QPSettings(), mask, q, h)
    explicit = SoftRowsQP("proxsuite", P, TIGHT, mask, q, h)
    rng = np.random.default_rng(100 + seed)
    for it in range(6):
        kw: dict[str, np.ndarray] = {}
        if it % 2:
            kw["A"] = P.A + rng.normal(size=P.A.shape) * 0.05
        if it == 2:
            kw["l"], kw["u"] = P.l * 1.1, P.u * 0.9
        if it == 3:
            kw["H"] = P.H + np.eye(P.n)
        if it == 4:
            native.set_penalty(2 * q, h)
            explicit.set_penalty(2 * q, h)
        g = P.g + rng.normal(size=P.n) * 5
        a, b = native.solve(g, **kw), explicit.solve(g, **kw)
        assert a.ok and b.ok
        scale = 1.0 + np.max(np.abs(b.x))
        assert np.max(np.abs(a.x - b.x)) <= 1e-7 * scale
        assert np.max(np.abs(native.last_slack - explicit.last_slack)) <= 1e-7 * scale
        assert np.max(np.abs(a.y - b.y)) <= 1e-6 * (1.0 + np.max(np.abs(b.y)))
        assert a.objective == pytest.approx(b.objective, rel=1e-8, abs=1e-8)


def test_a_soft_row_gives_way_and_the_slack_is_the_excess() -> None:
    """x in [-1, 1] and the soft row x >= 3 (q = h = 1): the box binds, the slack is 2; a hard
    backend reading the same row would have no feasible point."""
    one = np.ones(1)
    P = QPProblem(np.eye(1), np.zeros(1), -one, one, np.ones((1, 1)), np.array([3.0]), np.array([np.inf]))
    qp = DaqpSoftRowsQP(P, QPSettings(), np.array([True]), one, one)
    res = qp.solve(np.zeros(1))
    assert res.ok and res.x[0] == pytest.approx(1.0, abs=1e-12)
    assert qp.last_slack[0] == pytest.approx(2.0, abs=1e-12)
    assert res.objective == pytest.approx(0.5 + 2.0 + 0.5 * 4.0)


def test_the_direct_daqp_backend_takes_the_native_form() -> None:
    P, mask, q, h = _problem(1)
    qp = SoftRowsQP("daqp", P, QPSettings(), mask, q, h)
    assert "no slack variables" in qp.path
    res = qp.solve(P.g)
    explicit = qp.current_problem()  # the same QP with its slacks as variables
    assert explicit.n == P.n + int(mask.sum())
    from flatmpc.qp import make_qp_solver

    ref = make_qp_solver("proxsuite", explicit, TIGHT).solve(explicit.g)
    assert np.max(np.abs(ref.x[: P.n] - res.x)) <= 1e-7 * (1.0 + np.max(np.abs(res.x)))


def test_bad_weights_and_masks_are_refused() -> None:
    P, mask, q, h = _problem(2)
    with pytest.raises(ConfigurationError, match="at least one soft row"):
        DaqpSoftRowsQP(P, QPSettings(), np.zeros(P.m, dtype=bool), q, h)
    qp = DaqpSoftRowsQP(P, QPSettings(), mask, q, h)
    with pytest.raises(ConfigurationError, match="finite and > 0"):
        qp.set_penalty(0 * q, h)
    with pytest.raises(DimensionError):
        qp.set_penalty(q[:-1] if q.size > 1 else np.ones(2), h)
