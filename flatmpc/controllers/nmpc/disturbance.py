"""The disturbance inside the prediction: Hermite weights at the RK4 stages, Taylor extrapolation.

Call contract: :func:`_hermite_weights` (Ts [s], substeps) -> (2 substeps + 1, 4) weights of
[d0, Ts d0', d1, Ts d1'] giving d at ``stage_offsets(Ts, substeps)`` inside one step;
:func:`_taylor_matrices` (nd, n_orders, Ts [s], Np) -> ((Np+1) nd n_orders, nd n_orders) stacked
E_k with dbar(t + k Ts) = E_k dbar(t) (``preview=False``).
"""

from __future__ import annotations

import math

import numpy as np

from flatmpc.simulation.integrator import stage_offsets


def _hermite_weights(Ts: float, substeps: int) -> np.ndarray:
    """Weights (2M+1, 4) of [d0, Ts*d0', d1, Ts*d1'] for d at the RK4 stage times of one step."""
    s = stage_offsets(Ts, substeps) / Ts
    return np.column_stack([2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2])


def _taylor_matrices(nd: int, n_orders: int, Ts: float, Np: int) -> np.ndarray:
    """E of shape ((Np+1) * nd*n_orders, nd*n_orders): stacked dbar(t + k Ts) = E_k dbar(t)."""
    n = nd * n_orders
    E = np.zeros((Np + 1, n, n))
    for k in range(Np + 1):
        tau = k * Ts
        for j in range(n_orders):  # derivative order of the row
            for i in range(j, n_orders):  # contributing higher order
                c = tau ** (i - j) / math.factorial(i - j)
                E[k, j * nd : (j + 1) * nd, i * nd : (i + 1) * nd] = c * np.eye(nd)
    return E.reshape((Np + 1) * n, n)
