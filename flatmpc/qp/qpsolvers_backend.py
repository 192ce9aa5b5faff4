"""Any installed qpsolvers backend, through ``qpsolvers.solve_problem``.

Call sequence per solve: build ``qpsolvers.Problem(P=H, q=g, G, h, lb=lb, ub=ub)`` with the
two-sided rows ``l <= A x <= u`` as one-sided rows ``G = [A; -A]``, ``h = [u; -l]`` (infinite
sides dropped), then ``qpsolvers.solve_problem(problem, solver=name, initvals=x0, **tol)``.
qpsolvers sets each backend up from scratch per call, so this path is for comparison and for
backends without a direct adapter, not the fastest one (measured in
``benchmarks/bench_mpc_df.py``).

Tolerances are passed under each backend's own names where qpsolvers forwards them
(:data:`TOLERANCE_OPTIONS`); backends not listed there run with their own defaults, which
``describe`` states.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from flatmpc.errors import SolverUnavailableError, reraise_interrupt
from flatmpc.qp.base import QPSolver
from flatmpc.qp.problem import QPProblem, QPResult, QPSettings, QPStatus

__all__ = ["TOLERANCE_OPTIONS", "QpsolversSolver", "installed_qpsolvers", "known_qpsolvers"]

TOLERANCE_OPTIONS: dict[str, Callable[[QPSettings], dict[str, float | int]]] = {
    "osqp": lambda s: {"eps_abs": s.eps_abs, "eps_rel": s.eps_rel, "max_iter": int(s.max_iter), "polishing": True},
    "proxqp": lambda s: {"eps_abs": s.eps_abs, "eps_rel": s.eps_rel, "max_iter": int(s.max_iter)},
    "piqp": lambda s: {"eps_abs": s.eps_abs, "eps_rel": s.eps_rel, "max_iter": int(s.max_iter)},
    "clarabel": lambda s: {
        "tol_gap_abs": s.eps_abs,
        "tol_gap_rel": max(s.eps_rel, 1e-12),
        "tol_feas": s.eps_abs,
        "max_iter": int(s.max_iter),
    },
    "daqp": lambda s: {"primal_tol": s.eps_abs, "iter_limit": int(s.max_iter)},
    "quadprog": lambda s: {},  # exact active-set method, no tolerance options
}
"""Backend name -> the keyword arguments forwarded to qpsolvers for the given settings."""


def installed_qpsolvers() -> tuple[str, ...]:
    """``qpsolvers.available_solvers`` (empty when qpsolvers is missing)."""
    try:
        import qpsolvers
    except ImportError:  # pragma: no cover - qpsolvers is a hard dependency
        return ()
    return tuple(qpsolvers.available_solvers)


def known_qpsolvers() -> tuple[str, ...]:
    """Every backend qpsolvers knows about (installed or not), from its ``*_solve_problem`` functions."""
    try:
        import qpsolvers.solvers as qs
    except ImportError:  # pragma: no cover
        return ()
    suffix = "_solve_problem"
    return tuple(sorted(a[: -len(suffix)] for a in dir(qs) if a.endswith(suffix)))


class QpsolversSolver(QPSolver):
    """A qpsolvers backend behind the adapter interface.

    Parameters
    ----------
    problem : QPProblem
        The QP (H and the box fixed; g, A, l, u may change per solve).
    settings : QPSettings, optional
        Mapped through :data:`TOLERANCE_OPTIONS`; ``box_as_rows`` is a ProxSuite-direct option
        and must stay False.
    backend : str
        The qpsolvers name (``"osqp"``, ``"quadprog"``, ``"piqp"``, ``"clarabel"``, ``"proxqp"``,
        ``"daqp"``, ...).

    Raises
    ------
    SolverUnavailableError
        ``backend`` is not in ``qpsolvers.available_solvers`` (the message names the installed
        ones and the pip command).
    """

    path = "qpsolvers"
    accepts_x0 = True

    def __init__(self, problem: QPProblem, settings: QPSettings | None = None, *, backend: str) -> None:
        super().__init__(problem, settings)
        installed = installed_qpsolvers()
        if backend not in installed:
            raise SolverUnavailableError(
                "qpsolvers backend",
                backend,
                installed,
                hint=(
                    f'Install it with `pip install "qpsolvers[{backend}]"` (or all of flatmpc\'s optional '
                    'backends with `pip install "flatmpc[solvers]"`).'
                ),
            )
        if self.settings.box_as_rows:
            from flatmpc.errors import ConfigurationError

            raise ConfigurationError(
                "QPSettings.box_as_rows applies to solver='proxsuite' only; leave it False for qpsolvers backends."
            )
        import qpsolvers
        import qpsolvers.solvers as qs

        self._qpsolvers = qpsolvers
        self._backend = backend
        # Sparse-only backends get CSC matrices (qpsolvers would convert, with a warning, per call).
        self._sparse = backend in qs.sparse_solvers and backend not in qs.dense_solvers
        self._kwargs = TOLERANCE_OPTIONS.get(backend, lambda s: {})(self.settings)
        self._kwargs["verbose"] = False  # OSQP would print a line per solve otherwise
        self.uses_backend_defaults = backend not in TOLERANCE_OPTIONS

    @property
    def name(self) -> str:
        """The qpsolvers backend name."""
        return self._backend

    def reset_warm_start(self) -> None:
        """Nothing to forget: every solve builds a new qpsolvers Problem; the warm start is the
        caller's ``x0`` (the shifted previous plan), which the controller's reset clears."""
        return None

    def _rows(self) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray]:
        """One-sided rows (G, h) and the index maps of the upper and lower sides."""
        if self.m == 0:
            return None, None, np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        iu = np.flatnonzero(np.isfinite(self._u))
        il = np.flatnonzero(np.isfinite(self._l))
        if iu.size + il.size == 0:
            return None, None, iu, il
        G = np.vstack([self._A[iu], -self._A[il]])
        h = np.concatenate([self._u[iu], -self._l[il]])
        return G, h, iu, il

    def solve(
        self,
        g: np.ndarray | None = None,
        *,
        x0: np.ndarray | None = None,
        A: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
        H: np.ndarray | None = None,
    ) -> QPResult:
        """Build the qpsolvers Problem from the current data and solve it (module docstring)."""
        self._store(g, A, l, u, H)
        G, h, iu, il = self._rows()
        lb = np.where(np.isfinite(self._lb), self._lb, -np.inf)
        ub = np.where(np.isfinite(self._ub), self._ub, np.inf)
        has_box = bool(np.any(np.isfinite(lb)) or np.any(np.isfinite(ub)))
        P = self._H
        if self._sparse:
            from scipy.sparse import csc_matrix

            P = csc_matrix(P)
            G = csc_matrix(G) if G is not None else None
        prob = self._qpsolvers.Problem(P, self._g.copy(), G, h, lb=lb if has_box else None, ub=ub if has_box else None)
        init = x0 if (x0 is not None and self.settings.warm_start) else None
        t0 = time.perf_counter()
        try:
            sol = self._qpsolvers.solve_problem(prob, solver=self._backend, initvals=init, **self._kwargs)
            err = ""
        except Exception as exc:
            reraise_interrupt(exc)
            sol, err = None, f"{type(exc).__name__}: {exc}"
        elapsed = time.perf_counter() - t0
        n, m = self.n, self.m
        if sol is None or sol.x is None or not sol.found:
            x = np.full(n, np.nan) if sol is None or sol.x is None else np.asarray(sol.x, dtype=float)
            return QPResult(x, QPStatus.FAILED, -1, elapsed, float("nan"), np.zeros(m), np.zeros(n), err or "not found")
        x = np.asarray(sol.x, dtype=float)
        y = np.zeros(m)
        if sol.z is not None and G is not None:
            zz = np.asarray(sol.z, dtype=float)
            y[iu] += zz[: iu.size]
            y[il] -= zz[iu.size :]
        z = np.asarray(sol.z_box, dtype=float) if (sol.z_box is not None and has_box) else np.zeros(n)
        status = QPStatus.SOLVED if np.all(np.isfinite(x)) else QPStatus.FAILED
        obj = float(0.5 * x @ self._H @ x + self._g @ x) if status == QPStatus.SOLVED else float("nan")
        iters = int(sol.extras.get("iter", -1)) if isinstance(getattr(sol, "extras", None), dict) else -1
        return QPResult(x, status, iters, elapsed, obj, y, z, "found")
