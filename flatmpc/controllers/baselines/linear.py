"""The plant linearized at a point and discretized exactly under a zero-order hold.

Call contract
-------------
* ``linearize(system, p=None, x=None, u=None) -> (A, B, E)``: the Jacobians df/dx (nx, nx),
  df/du (nx, nu) and df/dd (nx, nd) at (x, u, d = 0), default x = 0, u = 0 and
  ``p = system.p_default``.
* ``discretize(A, B, Ts) -> (Ad, Bd)``: the exact ZOH discretization with sample time Ts [s],
  shapes (nx, nx) and (nx, nu), from the matrix exponential of ``[[A, B], [0, 0]] Ts``.
* ``dlqr(Ad, Bd, Q, R, N=None) -> (K, P)``: the discrete LQR of the stage cost
  ``x' Q x + 2 x' N u + u' R u``, K (nu, nx) with ``u = -K x`` and P (nx, nx) the Riccati
  solution; raises numpy's LinAlgError or ValueError when the Riccati equation has none.

Used by the LQR baseline and by MPC-DF's safeguard.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg

from flatmpc.system import FlatSystem


def linearize(
    system: FlatSystem, p: np.ndarray | None = None, x: np.ndarray | None = None, u: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A = df/dx, B = df/du, E = df/dd of the system at (x, u, d = 0), default x = 0, u = 0 (CasADi Jacobians)."""
    p = system.p_default if p is None else np.asarray(p, dtype=float)
    x = np.zeros(system.nx) if x is None else np.asarray(x, dtype=float)
    u = np.zeros(system.nu) if u is None else np.asarray(u, dtype=float)
    jac = ca.Function(
        "lin", [system.x, system.u, system.d, system.p],
        [ca.jacobian(system.f_expr, system.x), ca.jacobian(system.f_expr, system.u),
         ca.jacobian(system.f_expr, system.d) if system.nd else ca.SX(system.nx, 0)],
    )
    A, B, E = (np.array(m, dtype=float) for m in jac(x, u, np.zeros(system.nd), p))
    return A, B.reshape(system.nx, system.nu), E.reshape(system.nx, system.nd)


def discretize(A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization (Ad, Bd) via the matrix exponential of [[A, B], [0, 0]] Ts."""
    nx, nu = B.shape
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx], M[:nx, nx:] = A, B
    E = scipy.linalg.expm(M * Ts)
    return E[:nx, :nx], E[:nx, nx:]


def dlqr(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray,
         N: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The discrete LQR gain K (u = -K x) and the Riccati solution P of (Ad, Bd, Q, R, N) (module docstring)."""
    Nm = np.zeros(Bd.shape) if N is None else N
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R, s=Nm)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad + Nm.T)
    return K, P

