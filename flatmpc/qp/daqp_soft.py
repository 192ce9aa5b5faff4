"""A QP with soft rows solved by DAQP's own soft constraints: no slack variables in the QP.

Call contract
-------------
The problem of :class:`~flatmpc.controllers.limits_support.SoftRowsQP` (the rows of
``l <= A x <= u`` marked soft get one slack ``s >= 0`` each, ``l - s <= a x <= u + s``, with the
exact penalty ``q' s + 0.5 s' diag(h) s``; the other rows and the box stay hard)::

    qp = DaqpSoftRowsQP(problem, settings, soft, linear=q, quadratic=h)   # once
    res = qp.solve(g, A=..., l=..., u=..., H=...)    # what changed; res.x (n,), res.y (m,), res.z (n,)
    qp.last_slack                                    # (n_soft,): s of the soft rows at res.x [row unit]

solved with n variables and m rows instead of the n + n_soft variables and m + n_soft rows of the
explicit slacks. DAQP (0.11, ``daqp.Model.soft_weights``) softens a row marked ``DAQP_SOFT`` with
the penalty ``w s + s^2 / (2 rho)`` per violated side, weights in the problem's own scale: with
``w = q`` and ``rho = 1 / h`` that is the penalty above exactly. In DAQP's dual the row stays
hard while its multiplier is below ``w`` and beyond it the slack takes up the excess, which is
why the L1 part makes the penalty exact. Measured against the explicit slack QP (the wheel's
DAQP on :class:`SoftRowsQP`): 30 random problems with box, hard and soft rows and penalties
0.01-100, 8 warm solves each with A changing every other solve: x equal to 7e-15 relative.

A change of A or H keeps DAQP's working set (``update`` without ``sense`` reuses the last solve's
state), the same warm start as :class:`~flatmpc.qp.daqp_direct.DaqpSolver`.

Measured (shared 2-core AMD EPYC, load ~2, medians of 8 warm solves with A changing): a QP of the
half car's size (80 variables with their box, 80 soft and 80 hard rows) 0.34 ms against 6.0 ms
for the explicit slack QP (160 variables, 240 rows).
"""

from __future__ import annotations

import time

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError
from flatmpc.qp.problem import QPProblem, QPResult, QPSettings, QPStatus

__all__ = ["DaqpSoftRowsQP"]

_INF = 1e30
_SOFT = 8  # DAQP_SOFT (constants.h)
_STATUS = {1: QPStatus.SOLVED, 2: QPStatus.SOLVED, -1: QPStatus.PRIMAL_INFEASIBLE, -3: QPStatus.DUAL_INFEASIBLE,
           -4: QPStatus.MAX_ITER}

class DaqpSoftRowsQP:
    """The soft-row QP on DAQP's soft constraints (module docstring).

    Parameters
    ----------
    problem : QPProblem
        The QP with its m rows (n variables).
    settings : QPSettings
        ``eps_abs`` -> DAQP's ``primal_tol``, ``max_iter`` -> its ``iter_limit``; ``warm_start``
        keeps the working set between solves. ``eps_rel`` and ``box_as_rows`` do not apply to an
        active-set method and must be left at their defaults.
    soft : numpy.ndarray of bool, shape (m,)
        Which rows are soft (at least one).
    linear, quadratic : numpy.ndarray, shape (n_soft,)
        Penalty ``linear' s + 0.5 s' diag(quadratic) s`` per slack [cost per row unit, cost per
        row unit squared], finite and > 0.

    Raises
    ------
    ConfigurationError
        No soft row, a penalty not finite and > 0, a setting that does not apply, or DAQP's
        setup failing (H not positive definite).
    """

    def __init__(self, problem: QPProblem, settings: QPSettings, soft: np.ndarray, linear: np.ndarray,
                 quadratic: np.ndarray) -> None:
        import daqp

        n, m = problem.n, problem.m
        mask = np.asarray(soft, dtype=bool).reshape(-1)
        if mask.shape != (m,) or not mask.any():
            raise ConfigurationError(f"DaqpSoftRowsQP: expected a mask of {m} rows with at least one soft row, "
                                     f"received shape {mask.shape} with {int(mask.sum())} soft.")
        if settings.eps_rel != QPSettings.eps_rel or settings.box_as_rows != QPSettings.box_as_rows:
            raise ConfigurationError(
                "DaqpSoftRowsQP: eps_rel and box_as_rows have no meaning for DAQP (an active-set method); received "
                f"eps_rel={settings.eps_rel}, box_as_rows={settings.box_as_rows}. Leave them at their defaults.")
        self.n, self.m = n, m
        self.n_soft = int(mask.sum())
        self._si = np.flatnonzero(mask)
        self.settings = settings
        nt = n + m  # DAQP's constraints: the box on every variable, then the rows
        self._H = np.array(problem.H, dtype=float)
        self._g = np.array(problem.g, dtype=float)
        self._Ad = np.ascontiguousarray(problem.A, dtype=float).copy()
        self._bu = np.clip(np.concatenate([problem.ub, problem.u]), -_INF, _INF)
        self._bl = np.clip(np.concatenate([problem.lb, problem.l]), -_INF, _INF)
        self._sense0 = np.zeros(nt, dtype=np.int32)
        self._sense0[n + self._si] = _SOFT
        self._sense = self._sense0.copy()  # what setup is given (DAQP keeps its own working set)
        self._w = np.zeros(nt)  # zero: DAQP's default, unused by the hard constraints
        self._rho = np.zeros(nt)
        self._d = daqp.Model()
        self._d.settings = {"primal_tol": float(settings.eps_abs), "iter_limit": int(settings.max_iter)}
        self._setup()
        self.set_penalty(linear, quadratic)
        self._x = np.zeros(n)  # the last solve's x (last_slack reads it)

    def _setup(self) -> None:
        self._sense[:] = self._sense0
        flag, _ = self._d.setup(self._H, self._g, self._Ad, self._bu, self._bl, self._sense)
        if flag < 0:
            raise ConfigurationError(f"DaqpSoftRowsQP: DAQP's setup failed with exit flag {flag} (H not positive "
                                     "definite?). Check the Hessian, or use solver='proxsuite'.")

    def _weights(self) -> None:
        self._d.soft_weights(rho_l=self._rho, rho_u=self._rho, w_l=self._w, w_u=self._w)

    @property
    def name(self) -> str:
        """``"daqp"``."""
        return "daqp"

    @property
    def path(self) -> str:
        """How the QP is solved."""
        return f"daqp.Model with soft constraints, {self.n_soft} soft rows (L1 + L2, no slack variables)"

    @property
    def accepts_x0(self) -> bool:
        """False: DAQP warm-starts from its working set."""
        return False

    def set_penalty(self, linear: np.ndarray, quadratic: np.ndarray) -> None:
        """New penalty weights (module docstring), in effect from the next solve."""
        q = np.asarray(linear, dtype=float).reshape(-1)
        h = np.asarray(quadratic, dtype=float).reshape(-1)
        if q.shape != (self.n_soft,) or h.shape != (self.n_soft,):
            raise DimensionError(f"DaqpSoftRowsQP.set_penalty: expected {self.n_soft} weights each, received "
                                 f"{q.shape} and {h.shape}.")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(h)) and np.all(q > 0) and np.all(h > 0)):
            raise ConfigurationError("DaqpSoftRowsQP.set_penalty: every linear and quadratic weight must be finite "
                                     "and > 0.")
        rows = self.n + self._si
        self._w[rows] = q
        self._rho[rows] = 1.0 / h
        self._q, self._h = q.copy(), h.copy()
        self._weights()

    def reset_warm_start(self) -> None:
        """Every row back to inactive (a cold start at the next solve)."""
        self._setup()
        self._weights()

    def solve(self, g: np.ndarray | None = None, *, x0: np.ndarray | None = None, A: np.ndarray | None = None,
              l: np.ndarray | None = None, u: np.ndarray | None = None, H: np.ndarray | None = None) -> QPResult:
        """One solve after the data given changed; x, y (rows), z (box) as every adapter's."""
        n = self.n
        if x0 is not None:
            raise ConfigurationError("DaqpSoftRowsQP.solve: takes no x0 (DAQP warm-starts from its working set).")
        kw: dict[str, np.ndarray] = {}
        if g is not None:
            self._g[:] = g
            kw["f"] = self._g
        if H is not None:
            self._H[:] = H
            kw["H"] = self._H
        if A is not None:
            self._Ad[:] = A
            kw["A"] = self._Ad
        if l is not None or u is not None:
            if l is not None:
                np.clip(l, -_INF, _INF, out=self._bl[n:])
            if u is not None:
                np.clip(u, -_INF, _INF, out=self._bu[n:])
            kw["bupper"], kw["blower"] = self._bu, self._bl
        if not self.settings.warm_start:
            kw["sense"] = self._sense0.copy()
        t0 = time.perf_counter()
        if kw:
            self._d.update(**kw)
        x, fval, flag, info = self._d.solve()  # fval: the objective with the soft rows' penalty
        elapsed = time.perf_counter() - t0
        status = _STATUS.get(flag, QPStatus.FAILED)
        if not np.all(np.isfinite(x)):
            status = QPStatus.FAILED
        self._x = x
        lam = info["lam"]
        return QPResult(x, status, int(info["iterations"]), elapsed, float(fval), lam[n:].copy(), lam[:n].copy(),
                        str(flag))

    @property
    def last_slack(self) -> np.ndarray:
        """The soft rows' slacks at the last solve's x, (n_soft,) [row unit]: each row's excess beyond its bounds."""
        n, si = self.n, self._si
        ax = self._Ad[si] @ self._x
        return np.maximum(np.maximum(ax - self._bu[n + si], self._bl[n + si] - ax), 0.0)

    def current_problem(self) -> QPProblem:
        """The explicit slack QP this solves (n + n_soft variables, the slacks last), for inspection."""
        n, m, ns, si = self.n, self.m, self.n_soft, self._si
        N = n + ns
        H = np.zeros((N, N))
        H[:n, :n] = self._H
        H[n:, n:] = np.diag(self._h)
        A = np.zeros((m + ns, N))
        A[:m, :n] = self._Ad
        A[si, n + np.arange(ns)] = 1.0  # a x + s >= l on the soft rows ...
        A[m:, :n] = self._Ad[si]
        A[m + np.arange(ns), n + np.arange(ns)] = -1.0  # ... and a x - s <= u

        def inf(a: np.ndarray) -> np.ndarray:
            return np.where(np.abs(a) >= _INF, np.sign(a) * np.inf, a)

        bl, bu = inf(self._bl[n:]), inf(self._bu[n:])
        u = bu.copy()
        u[si] = np.inf
        return QPProblem(H, np.concatenate([self._g, self._q]), np.concatenate([inf(self._bl[:n]), np.zeros(ns)]),
                         np.concatenate([inf(self._bu[:n]), np.full(ns, np.inf)]), A,
                         np.concatenate([bl, np.full(ns, -np.inf)]), np.concatenate([u, bu[si]]))
