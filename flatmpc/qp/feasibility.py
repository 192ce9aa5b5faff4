"""Whether a QP's constraints admit any point: the verdict behind an iterative backend's MAX_ITER.

An iterative backend (ProxSuite with native box constraints) may not detect an infeasible QP
and run to its iteration cap instead. :func:`constraints_feasible` decides it with one
linear program (HiGHS through ``scipy.optimize.linprog``: zero objective, the box as bounds, the
finite row bounds as inequality rows), about 1-2 ms for 20 variables.

Call contract
-------------
``constraints_feasible(A, l, u, lb, ub) -> bool | None``: True when some x has
``lb <= x <= ub`` and ``l <= A x <= u`` (within HiGHS' feasibility tolerance), False when HiGHS
proves there is none, None when it cannot tell (numerical trouble). Shapes as
:class:`~flatmpc.qp.problem.QPProblem`; infinite entries are absent bounds.
"""

from __future__ import annotations

import numpy as np

__all__ = ["constraints_feasible"]


def constraints_feasible(A: np.ndarray, l: np.ndarray, u: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> bool | None:
    """Feasibility of the constraint set (module docstring)."""
    from scipy.optimize import linprog

    n = lb.size
    if np.any(lb > ub):
        return False
    up, lo = np.isfinite(u), np.isfinite(l)
    A_ub = np.vstack([A[up], -A[lo]]) if A.size else np.zeros((0, n))
    b_ub = np.concatenate([u[up], -l[lo]]) if A.size else np.zeros(0)
    bounds = np.column_stack([np.where(np.isfinite(lb), lb, -np.inf), np.where(np.isfinite(ub), ub, np.inf)])
    res = linprog(np.zeros(n), A_ub=A_ub if b_ub.size else None, b_ub=b_ub if b_ub.size else None, bounds=bounds,
                  method="highs")
    if res.status == 0:
        return True
    if res.status == 2:
        return False
    return None
