"""QP layer: every backend against the unconstrained optimum, an active-bound point and KKT."""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.errors import ConfigurationError, DimensionError, SolverUnavailableError, UnknownOptionError
from flatmpc.qp import (
    QPProblem,
    QPSettings,
    QPStatus,
    installed_qpsolvers,
    kkt_residuals,
    known_qpsolvers,
    make_qp_solver,
    solver_names,
    validate_solver_name,
)

QPSOLVERS_BACKENDS = ("daqp", "osqp", "quadprog", "piqp", "clarabel", "proxqp")
ALL = ("proxsuite", "daqp", *(f"qpsolvers:{b}" for b in QPSOLVERS_BACKENDS))
BOX_ONLY = ("boxqp",)  # direct backends for box QPs (no rows)


def _backend(name: str) -> str:
    b = name.split(":", 1)[1] if name.startswith("qpsolvers:") else name
    if name.startswith("qpsolvers:") and b not in installed_qpsolvers():
        pytest.skip(f"qpsolvers backend {b} not installed")
    return name


def _random_qp(seed: int, n: int = 6, m: int = 0, box: float = np.inf) -> QPProblem:
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.5 * np.eye(n)
    g = rng.normal(size=n) * 4.0
    A = rng.normal(size=(m, n)) if m else None
    lo = -np.full(m, 0.5) if m else None
    up = np.full(m, 0.3) if m else None
    return QPProblem(H, g, -np.full(n, box), np.full(n, box), A, lo, up)


@pytest.mark.parametrize("name", (*ALL, *BOX_ONLY))
def test_unconstrained_optimum(name: str) -> None:
    """No bound active: x = -H^-1 g to 1e-8 relative, for two successive g (warm start path)."""
    name = _backend(name)
    P = _random_qp(0, box=1e6)
    s = make_qp_solver(name, P, QPSettings(eps_abs=1e-10))
    for k, g in enumerate((P.g, -0.5 * P.g + 1.0)):
        r = s.solve(np.asarray(g, dtype=float))
        xstar = np.linalg.solve(P.H, -g)
        assert r.status == QPStatus.SOLVED, (name, k, r.backend_status)
        assert np.max(np.abs(r.x - xstar)) <= 1e-8 * np.max(np.abs(xstar)), (name, k)
        assert np.isfinite(r.solve_time) and r.solve_time > 0


@pytest.fixture(scope="module")
def active_problem() -> QPProblem:
    """Box and row constraints both active (checked below), a point every backend must agree on."""
    return _random_qp(1, n=6, m=2, box=1.0)


def test_active_problem_has_active_bounds(active_problem: QPProblem) -> None:
    r = make_qp_solver("daqp", active_problem).solve()
    assert np.sum(np.abs(r.z) > 1e-8) >= 1 and np.sum(np.abs(r.y) > 1e-8) >= 1


@pytest.mark.parametrize("name", ALL)
def test_active_bounds_all_backends_agree_and_satisfy_kkt(name: str, active_problem: QPProblem) -> None:
    name = _backend(name)
    ref = make_qp_solver("daqp", active_problem).solve()
    r = make_qp_solver(name, active_problem, QPSettings(eps_abs=1e-10)).solve()
    assert r.status == QPStatus.SOLVED
    assert np.max(np.abs(r.x - ref.x)) <= 1e-6 * np.max(np.abs(ref.x))
    k = kkt_residuals(active_problem, r)
    assert k.ok(1e-6), (name, k)


def test_box_as_rows_matches_native_box(active_problem: QPProblem) -> None:
    a = make_qp_solver("proxsuite", active_problem).solve()
    b = make_qp_solver("proxsuite", active_problem, QPSettings(box_as_rows=True)).solve()
    assert np.allclose(a.x, b.x, atol=1e-8) and np.allclose(a.z, b.z, atol=1e-6)


def test_kkt_detects_wrong_points(active_problem: QPProblem) -> None:
    r = make_qp_solver("daqp", active_problem).solve()
    assert kkt_residuals(active_problem, r).ok(1e-9)
    bad_x = r.x + 1e-3
    assert not kkt_residuals(active_problem, (bad_x, r.y, r.z)).ok(1e-6)
    assert not kkt_residuals(active_problem, (r.x, r.y, -r.z)).ok(1e-6)  # wrong multiplier signs
    # scale invariance: the same problem scaled by 1e-15 gives the same relative residuals
    tiny = QPProblem(active_problem.H * 1e-15, active_problem.g * 1e-15, active_problem.lb, active_problem.ub,
                     active_problem.A, active_problem.l, active_problem.u)
    k1 = kkt_residuals(active_problem, (bad_x, r.y, r.z))
    k2 = kkt_residuals(tiny, (bad_x, r.y * 1e-15, r.z * 1e-15))
    assert np.isclose(k1.stationarity_rel, k2.stationarity_rel, rtol=1e-9)


def test_direct_adapters_reject_x0(active_problem: QPProblem) -> None:
    box = QPProblem(active_problem.H, active_problem.g, active_problem.lb, active_problem.ub)
    for name in ("proxsuite", "daqp", *BOX_ONLY):
        s = make_qp_solver(name, box if name in BOX_ONLY else active_problem)
        with pytest.raises(ConfigurationError, match="without x0"):
            s.solve(active_problem.g, x0=np.zeros(6))


def test_per_step_rows_and_hessian_update(active_problem: QPProblem) -> None:
    """New H, A, l, u through solve(): every backend matches a freshly built problem."""
    P = active_problem
    H2 = P.H + np.eye(6)
    A2 = P.A[::-1].copy()
    new = QPProblem(H2, P.g, P.lb, P.ub, A2, [-0.2, -1.0], [0.2, 1.0])
    ref = make_qp_solver("quadprog" if "quadprog" in installed_qpsolvers() else "daqp", new).solve()
    for name in ("proxsuite", "daqp"):
        s = make_qp_solver(name, P)
        s.solve(P.g)
        r = s.solve(P.g, H=H2, A=A2, l=np.array([-0.2, -1.0]), u=np.array([0.2, 1.0]))
        assert r.ok and np.max(np.abs(r.x - ref.x)) < 1e-6, name
        assert kkt_residuals(s.current_problem(), r).ok(1e-6)


def test_solver_names_and_errors() -> None:
    names = solver_names()
    assert names[:2] == ["proxsuite", "daqp"]
    assert validate_solver_name("proxsuite") == ("direct", "proxsuite")
    assert validate_solver_name("daqp") == ("direct", "daqp")
    assert validate_solver_name("qpsolvers:daqp") == ("qpsolvers", "daqp")
    for b in installed_qpsolvers():
        if b != "daqp":
            assert validate_solver_name(b) == ("qpsolvers", b)
    with pytest.raises(UnknownOptionError, match="proxsuite") as e:
        validate_solver_name("nosuchsolver")
    assert not isinstance(e.value, SolverUnavailableError)
    missing = [b for b in known_qpsolvers() if b not in installed_qpsolvers()]
    if not missing:
        pytest.skip("every qpsolvers backend is installed")
    with pytest.raises(SolverUnavailableError, match=r"pip install \"qpsolvers\[") as e2:
        validate_solver_name(missing[0])
    assert "proxsuite" in str(e2.value) and isinstance(e2.value, ImportError)


def test_problem_validation() -> None:
    with pytest.raises(DimensionError):
        QPProblem(np.eye(2), np.zeros(3))
    with pytest.raises(ConfigurationError):
        QPProblem(np.eye(2), np.zeros(2), [1.0, 0.0], [0.0, 1.0])
    with pytest.raises(ConfigurationError):
        QPProblem(np.eye(2) * np.nan, np.zeros(2))
    with pytest.raises(ConfigurationError):
        QPSettings(eps_abs=0.0)
    with pytest.raises(ConfigurationError):
        make_qp_solver("daqp", QPProblem(np.eye(2), np.zeros(2)), QPSettings(box_as_rows=True))


def test_infeasible_is_reported_not_raised() -> None:
    P = QPProblem(np.eye(2), np.ones(2), -np.ones(2), np.ones(2), np.array([[1.0, 1.0]]), [5.0], [6.0])
    for name in ("proxsuite", "daqp"):
        r = make_qp_solver(name, P).solve()
        assert not r.ok and r.status != QPStatus.SOLVED, name
