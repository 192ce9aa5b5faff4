"""MPC-DF's terminal weights (flatmpc.controllers.mpc_df.terminal): the horizon law's radius, the
bounded DARE's tail inside the v box, and terminal_cost="auto" in closed loop."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl

import flatmpc
from flatmpc.controllers.mpc_df.terminal import (
    bounded_cost_to_go,
    dare_cost_to_go,
    horizon_law_radius,
    tail_peak,
)
from flatmpc.errors import DivergenceError

TS = 0.01


def _chain(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n integrators with v held over TS (exact)."""
    Ac = np.diag(np.ones(n - 1), 1)
    Bc = np.zeros((n, 1))
    Bc[-1] = 1.0
    E = sl.expm(np.block([[Ac, Bc], [np.zeros((1, n + 1))]]) * TS)
    return E[:n, :n], E[:n, n:]


def _condensed_law_radius(A, B, Qz, R, PN, Np):
    """The first move of the batch least-squares MPC over V (no recursion), its closed loop's radius."""
    n = A.shape[0]
    Phi = np.vstack([np.linalg.matrix_power(A, k) for k in range(1, Np + 1)])
    G = np.zeros((n * Np, Np))
    for k in range(1, Np + 1):
        for j in range(k):
            G[n * (k - 1): n * k, j: j + 1] = np.linalg.matrix_power(A, k - 1 - j) @ B
    W = np.kron(np.eye(Np), Qz)
    W[-n:, -n:] = PN
    H = G.T @ W @ G + R * np.eye(Np)
    K0 = np.linalg.solve(H, G.T @ W @ Phi)[:1]
    return float(np.max(np.abs(np.linalg.eigvals(A - B @ K0))))


@pytest.mark.parametrize("n, Np", [(2, 3), (3, 5), (4, 10)])
def test_horizon_law_radius_is_the_condensed_mpc_law(n, Np):
    A, B = _chain(n)
    Qz = np.diag([1.0] + [1e-3] * (n - 1))
    R = np.array([[1e-6]])
    got = horizon_law_radius(A, B, Qz, R, np.zeros((n, 1)), Qz, Np)
    assert got == pytest.approx(_condensed_law_radius(A, B, Qz, R[0, 0], Qz, Np), rel=1e-9)


def test_a_short_horizon_on_a_triple_chain_does_not_stabilize_and_the_dare_does():
    A, B = _chain(3)
    Qz, R, N = np.diag([1.0, 0.0, 0.0]), np.array([[1e-8]]), np.zeros((3, 1))
    assert horizon_law_radius(A, B, Qz, R, N, Qz, 2) >= 1.0
    P = dare_cost_to_go(A, B, Qz, R, N)
    assert horizon_law_radius(A, B, Qz, R, N, P, 2) < 1.0


def test_bounded_cost_to_go_takes_the_smallest_factor_whose_tail_stays_in_the_box():
    A, B = _chain(4)
    Qz, R, N = np.diag([1.0, 1e-2, 1e-4, 1e-6]), np.array([[1e-6]]), np.zeros((4, 1))
    rows = np.array([[1.0, 0.0, 0.0, 0.0]])
    weights = np.array([1e4])
    starts = np.array([[0.1], [0.0], [0.0], [0.0]])
    v_half = np.array([50.0])
    P, rho = bounded_cost_to_go(A, B, Qz, R, N, rows, weights, v_half, starts)
    Qs = Qz + weights[0] * rows.T @ rows

    def peak(r):
        Pr = sl.solve_discrete_are(A, B, Qs, r * R)
        K = np.linalg.solve(r * R + B.T @ Pr @ B, B.T @ Pr @ A)
        return tail_peak(A, B, K, starts, v_half)

    assert rho > 1.0
    assert peak(rho) <= 1.0 < peak(rho / 10.0)
    np.testing.assert_allclose(P, sl.solve_discrete_are(A, B, Qs, rho * R), rtol=1e-8)
    # no bound on v: the soft rows' weight only, the input weight as given
    P1, rho1 = bounded_cost_to_go(A, B, Qz, R, N, rows, weights, np.array([np.inf]), starts)
    assert rho1 == 1.0
    np.testing.assert_allclose(P1, sl.solve_discrete_are(A, B, Qs, R), rtol=1e-8)


def test_tail_peak_follows_the_simulated_tail():
    A, B = _chain(2)
    K = np.array([[40.0, 12.0]])
    z0 = np.array([[0.3, -0.2], [0.0, 1.0]])
    z, peak = z0.copy(), 0.0
    for _ in range(5000):
        peak = max(peak, float(np.max(np.abs(K @ z))) / 7.0)
        z = (A - B @ K) @ z
    assert tail_peak(A, B, K, z0, np.array([7.0])) == pytest.approx(peak, rel=1e-12)
    assert tail_peak(A, B, np.zeros((1, 2)), z0, np.array([7.0])) == np.inf  # the chain alone is not stable


def test_auto_leaves_a_stabilizing_horizon_alone_on_the_flexible_joint():
    exp = flatmpc.Experiment.from_model("flexible_joint", input_hold="inner_loop", duration=1.0,
                                        limits={"w1": (-1.0, 1.0)})
    c = exp.make_controller("mpc-df")
    assert c.options.terminal_cost == "auto" and c.terminal_cost == "none"
    assert c.horizon_radius is not None and c.horizon_radius < 1.0
    ref = exp.run("mpc-df", terminal_cost="none")
    np.testing.assert_array_equal(exp.run(c).u, ref.u)
    # without soft rows the factory leaves the paper's cost
    assert flatmpc.Experiment.from_model("flexible_joint").make_controller("mpc-df").terminal_cost == "none"


def test_auto_holds_the_quarter_car_travel_limit_under_the_inner_loop_where_the_paper_cost_diverges():
    exp = flatmpc.Experiment.from_model("quarter_car", input_hold="inner_loop", duration=3.0,
                                        limits={"suspension_deflection": (-0.003, 0.003)})
    c = exp.make_controller("mpc-df", Np=10)
    assert c.terminal_cost == "bounded_dare" and c.horizon_radius >= 1.0 and c.terminal_rho > 1.0
    r = exp.run(c)
    travel = r.x[:, 0] - r.x[:, 2]
    assert np.max(np.abs(travel)) < 0.006
    with pytest.raises(DivergenceError):
        exp.run("mpc-df", Np=10, terminal_cost="none")
