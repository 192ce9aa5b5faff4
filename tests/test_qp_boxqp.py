"""The boxqp backend (flatmpc's own box-QP C solver, direct): against DAQP, KKT, warm start, failures."""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.compiled import codegen
from flatmpc.errors import ConfigurationError, SolverUnavailableError
from flatmpc.qp import BoxQPSolver, QPProblem, QPSettings, QPStatus, kkt_residuals, make_qp_solver


def _box_qp(seed: int, n: int, kind: str) -> QPProblem:
    """A strictly convex box QP; ``kind`` picks the box: "tight" (many active bounds), "mixed"
    (some bounds infinite, some coordinates fixed by lb == ub) or "loose" (few active)."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    H = M @ M.T / n + 0.1 * np.eye(n)
    g = rng.normal(size=n) * 5.0
    if kind == "tight":
        lb, ub = -0.1 * rng.random(n), 0.1 * rng.random(n)
    elif kind == "mixed":
        lb, ub = -rng.random(n), rng.random(n)
        lb[rng.random(n) < 0.3] = -np.inf
        ub[rng.random(n) < 0.3] = np.inf
        if n > 2:
            ub[1] = lb[1] = 0.25  # a coordinate fixed by its box
    else:
        lb, ub = -np.full(n, 50.0), np.full(n, 50.0)
    return QPProblem(H, g, lb, ub)


SIZES = (1, 2, 3, 5, 8, 13, 21, 30, 40)
CASES = [(seed, n, kind) for seed, n in enumerate(SIZES) for kind in ("tight", "mixed", "loose")]


@pytest.mark.parametrize("seed, n, kind", CASES)
def test_matches_daqp_and_passes_kkt(seed: int, n: int, kind: str) -> None:
    P = _box_qp(seed, n, kind)
    r = make_qp_solver("boxqp", P).solve(np.array(P.g))
    ref = make_qp_solver("daqp", P).solve(np.array(P.g))
    assert r.status == QPStatus.SOLVED and ref.ok, (r.backend_status, ref.backend_status)
    scale = max(1.0, float(np.max(np.abs(ref.x))))
    assert np.max(np.abs(r.x - ref.x)) <= 1e-8 * scale
    assert np.max(np.abs(r.z - ref.z)) <= 1e-7 * max(1.0, float(np.max(np.abs(ref.z))))
    k = kkt_residuals(P, r)
    assert k.ok(1e-9), k
    assert r.objective == pytest.approx(P.objective(r.x), rel=1e-12, abs=1e-12)
    assert r.y.shape == (0,) and r.z.shape == (n,) and r.iterations >= 1


def test_many_active_bounds_case_is_really_active() -> None:
    """The "tight" family activates most bounds (so the cases above exercise the active set)."""
    P = _box_qp(8, 40, "tight")
    r = make_qp_solver("boxqp", P).solve()
    active = np.sum((r.x == P.lb) | (r.x == P.ub))
    assert active >= 30 and np.sum(r.z != 0.0) == active


def test_warm_start_sequence_matches_cold() -> None:
    P = _box_qp(3, 20, "mixed")
    warm = make_qp_solver("boxqp", P)
    cold = make_qp_solver("boxqp", P, QPSettings(warm_start=False))
    rng = np.random.default_rng(11)
    iters = []
    for k in range(30):
        g = P.g + 0.3 * np.sin(0.2 * k) * rng.normal(size=P.n)
        a, b = warm.solve(g), cold.solve(g)
        fresh = make_qp_solver("boxqp", P).solve(g)
        assert a.ok and b.ok
        assert np.max(np.abs(a.x - b.x)) <= 1e-10 * max(1.0, float(np.max(np.abs(b.x))))
        assert kkt_residuals(warm.current_problem(), a).ok(1e-9)
        assert b.iterations == fresh.iterations and np.array_equal(b.x, fresh.x)  # cold = fresh
        iters.append((a.iterations, b.iterations))
    assert sum(i for i, _ in iters) < sum(j for _, j in iters)  # the warm start saves Newton steps


def test_hessian_update() -> None:
    P = _box_qp(5, 12, "mixed")
    H2 = P.H + np.diag(np.linspace(0.5, 3.0, P.n)) + 0.05 * np.ones((P.n, P.n))
    s = make_qp_solver("boxqp", P)
    assert s.solve(np.array(P.g)).ok
    r = s.solve(np.array(P.g), H=H2)
    P2 = QPProblem(H2, P.g, P.lb, P.ub)
    ref = make_qp_solver("daqp", P2).solve()
    assert r.ok and np.max(np.abs(r.x - ref.x)) <= 1e-9 * max(1.0, float(np.max(np.abs(ref.x))))
    assert kkt_residuals(s.current_problem(), r).ok(1e-9)
    assert np.array_equal(s.current_problem().H, P2.H)
    r2 = s.solve(np.array(P.g) * 0.5)  # H2 stays in force
    assert np.allclose(r2.x, make_qp_solver("daqp", P2).solve(P.g * 0.5).x, atol=1e-9)


def test_not_convex_is_reported_not_raised() -> None:
    P = QPProblem(np.diag([1.0, -1.0, 2.0]), [0.3, 0.1, -0.2], -np.ones(3), np.ones(3))
    s = make_qp_solver("boxqp", P)
    r = s.solve(np.array(P.g))
    assert r.status != QPStatus.SOLVED and not r.ok and r.backend_status == "boxqp NOT_CONVEX"
    assert np.all(np.isfinite(r.x))
    # the adapter stays usable: a convex H afterwards solves
    r2 = s.solve(np.array(P.g), H=np.diag([1.0, 1.0, 2.0]))
    assert r2.ok and np.allclose(r2.x, [-0.3, -0.1, 0.1])


def test_nan_g_fails_safely_and_recovers() -> None:
    P = _box_qp(2, 6, "mixed")
    s = make_qp_solver("boxqp", P)
    good = s.solve(np.array(P.g))
    g = np.array(P.g)
    g[3] = np.nan
    r = s.solve(g)
    assert r.status == QPStatus.FAILED and r.backend_status == "boxqp NONFINITE" and np.isnan(r.objective)
    assert np.all(np.isfinite(r.x)) and np.all(r.z == 0.0)
    again = s.solve(np.array(P.g))
    assert again.ok and np.allclose(again.x, good.x, atol=1e-12)


def test_max_iter_is_reported() -> None:
    P = _box_qp(7, 30, "tight")
    r = make_qp_solver("boxqp", P, QPSettings(max_iter=2)).solve()
    assert r.status == QPStatus.MAX_ITER and r.iterations == 2 and not r.ok


def test_rows_and_x0_and_settings_are_rejected() -> None:
    P = QPProblem(np.eye(2), np.ones(2), -np.ones(2), np.ones(2), np.array([[1.0, 1.0]]), [-1.0], [1.0])
    with pytest.raises(ConfigurationError, match=r"rows are not supported.*daqp"):
        make_qp_solver("boxqp", P)
    box = QPProblem(np.eye(2), np.ones(2), -np.ones(2), np.ones(2))
    s = make_qp_solver("boxqp", box)
    with pytest.raises(ConfigurationError, match="without x0"):
        s.solve(np.ones(2), x0=np.zeros(2))
    with pytest.raises(ConfigurationError, match="rows are not supported"):
        s.solve(np.ones(2), A=np.ones((1, 2)), l=np.zeros(1), u=np.ones(1))
    with pytest.raises(ConfigurationError, match="eps_rel"):
        make_qp_solver("boxqp", box, QPSettings(eps_rel=1e-6))
    assert not BoxQPSolver.accepts_x0 and s.path == "direct" and s.name == "boxqp"


def test_reset_warm_start_reproduces_a_fresh_adapter_bitwise() -> None:
    P = _box_qp(4, 25, "mixed")
    rng = np.random.default_rng(3)
    gs = [P.g + rng.normal(size=P.n) for _ in range(8)]

    def run(s: BoxQPSolver) -> list[tuple]:
        return [(r.x, r.z, r.iterations, r.objective) for r in (s.solve(g) for g in gs)]

    used = make_qp_solver("boxqp", P)
    run(used)
    used.solve(gs[0] * -3.0)
    used.reset_warm_start()
    again, fresh = run(used), run(make_qp_solver("boxqp", P))
    for (x1, z1, i1, f1), (x2, z2, i2, f2) in zip(again, fresh, strict=True):
        assert np.array_equal(x1, x2) and np.array_equal(z1, z2) and i1 == i2 and f1 == f2


def test_no_compiler_is_solver_unavailable(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setattr(codegen, "_LOADED", {})  # as in a process that has not loaded it yet
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "empty-cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    box = QPProblem(np.eye(2), np.ones(2), -np.ones(2), np.ones(2))
    with pytest.raises(SolverUnavailableError, match=r"no-such-cc.*is not an executable") as e:
        make_qp_solver("boxqp", box)
    msg = str(e.value)
    assert "install gcc" in msg.lower() and "CC" in msg and "solver='daqp'" in msg
    assert "'boxqp' is not available" in msg and "available: " in msg and "boxqp," not in msg
    assert not (tmp_path / "empty-cache").exists() or not any((tmp_path / "empty-cache").rglob("*.so"))


def test_failed_build_is_solver_unavailable(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """A "compiler" that exits 0 without writing the shared object (``true``) is a failed build."""
    import shutil

    if shutil.which("true") is None:
        pytest.skip("no `true` program on PATH")
    monkeypatch.setattr(codegen, "_LOADED", {})
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "true")
    with pytest.raises(SolverUnavailableError, match=r"cannot: .*failed.*solver='daqp'"):
        make_qp_solver("boxqp", QPProblem(np.eye(2), np.ones(2)))


def test_build_is_cached_across_processes(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """A second process (simulated: the loaded-library table cleared) only loads the cached build."""
    monkeypatch.setattr(codegen, "_LOADED", {})
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    before = codegen.stats["compiled"]
    P = _box_qp(1, 4, "mixed")
    a = make_qp_solver("boxqp", P).solve()
    assert codegen.stats["compiled"] == before + 1 and len(list((tmp_path / "cache").rglob("*.so"))) == 1
    monkeypatch.setattr(codegen, "_LOADED", {})
    b = make_qp_solver("boxqp", P).solve()
    assert codegen.stats["compiled"] == before + 1 and np.array_equal(a.x, b.x)
