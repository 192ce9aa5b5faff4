"""The scalar block's safeguarded Newton bisects where Newton crawls (flatmpc/flatness/inverse.py).

The map ``g(w) = (exp(w0) + w1, w0 + exp(w1))`` has a P-matrix Jacobian on the box [0, 10]^2 (positive
diagonal, determinant exp(w0 + w1) - 1 > 0), so it is one-to-one there (Gale-Nikaido). Its inverse tears w1
(linear in the first equation) and leaves one scalar equation in w0, ``w0 + exp(z0 - exp(w0)) = z1``:
a double exponential, on which a Newton step from the wrong side moves about 1 / exp(w0). With Newton
taken whenever it stayed inside the bracket, 48 iterations ended at w0 = 5.29 (residual 1e155) for points
whose w0 is 6-9.5; Newton is now taken only while it at least halves the step before the last
(Numerical Recipes' rtsafe rule), else the bracket is bisected.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flatmpc.flatness.inverse import solve_equations

W = ca.SX.sym("w", 2)
Z = ca.SX.sym("z", 2)
G = ca.vertcat(ca.exp(W[0]) + W[1], W[0] + ca.exp(W[1]))


@pytest.fixture(scope="module")
def inverse() -> ca.Function:
    lo, hi = np.zeros(2), 10.0 * np.ones(2)
    inv = solve_equations(G - Z, W, [Z], ["z"], lo, hi, 0.5 * (lo + hi), "double_exp", "w")
    assert "scalar Newton" in inv.method  # the torn scalar block this test is about
    return inv.function


@pytest.mark.parametrize("w_true", [(6.3, 2.8), (8.0, 9.0), (6.0, 7.2), (5.4, 9.2), (7.0, 5.0), (9.0, 3.0),
                                    (9.5, 9.5), (3.0, 3.0)])
def test_points_where_newton_crawled_invert(inverse: ca.Function, w_true: tuple[float, float]) -> None:
    g = ca.Function("g", [W], [G])
    w = np.array(w_true)
    got = np.asarray(inverse(np.asarray(g(w)).ravel())).ravel()
    np.testing.assert_allclose(got, w, rtol=1e-10, atol=1e-10)
