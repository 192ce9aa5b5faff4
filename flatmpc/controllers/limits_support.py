"""Limits inside the controllers: the soft rows of a QP and the soft state limits as rows.

Call contract
-------------
* :class:`SoftRowsQP` wraps a QP backend adapter: the rows of ``l <= A x <= u`` marked soft
  become soft, ``l - s <= A x <= u + s`` with one slack ``s >= 0`` per row and the exact
  penalty ``q' s + 0.5 s' diag(h) s`` (L1 + L2), so the QP is feasible whatever the soft rows
  say; the remaining rows stay hard. It has the adapter's interface (``solve(g, A=, l=, u=,
  H=)`` on the original n variables, ``reset_warm_start``, ``name``, ``path``); the result's
  ``x`` is the original variables, the slacks are in :attr:`SoftRowsQP.last_slack`. With the
  direct DAQP backend the rows are softened by DAQP itself (:class:`~flatmpc.qp.daqp_soft.
  DaqpSoftRowsQP`: the same QP without slack variables, 18x faster at the half car's size);
  with any other backend the slacks are variables of the QP.
* :func:`soft_state_rows` turns a :class:`~flatmpc.scenario.Limits`' soft limits on states and
  on quantities affine in x (independent of u and d) into ``(name, a, lo, hi, width)`` with
  ``lo <= a' x <= hi`` [unit of the quantity]; a limited quantity that is not affine in x alone
  raises ConfigurationError naming it (no silent linearization).

The applied input's clipping and the decoupling check are :mod:`flatmpc.controllers.input_guard`
(:class:`InputGuard`, re-exported here).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.controllers.input_guard import CLIP_REL_TOL, SCREEN_MAX_NU, InputGuard, decoupling_screen
from flatmpc.errors import ConfigurationError
from flatmpc.qp import QPProblem, QPResult, QPSettings, make_qp_solver
from flatmpc.qp.daqp_soft import DaqpSoftRowsQP
from flatmpc.scenario import Limits
from flatmpc.system import FlatSystem

__all__ = ["CLIP_REL_TOL", "SCREEN_MAX_NU", "InputGuard", "SoftRowsQP", "decoupling_screen", "soft_state_rows"]

def soft_state_rows(system: FlatSystem, limits: Limits) -> list[tuple[str, np.ndarray, float, float, float]]:
    """``(name, a, lo, hi, width)`` per soft limit, as ``lo <= a' x <= hi`` (module docstring).

    Raises
    ------
    ConfigurationError
        A limited quantity depends on u or d, or nonlinearly on x.
    """
    out = []
    for name, kind, i, lo, hi in limits.soft:
        width = Limits.soft_scale(lo, hi)
        if kind == "state":
            a = np.zeros(system.nx)
            a[i] = 1.0
            out.append((name, a, lo, hi, width))
            continue
        e = system.quantities[i].expression
        J = ca.jacobian(e, system.x)
        if ca.depends_on(e, ca.vertcat(system.u, system.d)) or ca.depends_on(J, system.x):
            raise ConfigurationError(
                f"limit on quantity {name!r}: MPC-DF constrains quantities affine in the states alone "
                f"(e.g. a difference of two positions); {name!r} = {e} depends on the input, the disturbance or "
                "nonlinearly on x. Limit a state instead, or use NMPC (nmpc-ipopt), which takes any quantity."
            )
        Jf = ca.Function("qa", [system.p], [J, ca.substitute(e, system.x, ca.DM.zeros(system.nx))])
        a_dm, c0 = Jf(system.p_default)
        a = np.asarray(a_dm, dtype=float).reshape(-1)
        c = float(c0)
        out.append((name, a, lo - c, hi - c, width))
    return out


class SoftRowsQP:
    """A QP backend with its first ``n_soft`` rows softened (module docstring).

    Parameters
    ----------
    solver_name : str
        Backend for :func:`flatmpc.qp.make_qp_solver`.
    problem : QPProblem
        The original QP (n variables, m rows; the first ``n_soft`` rows soft).
    settings : QPSettings
        Backend settings.
    soft : numpy.ndarray of bool, shape (m,)
        Which rows are soft.
    linear, quadratic : numpy.ndarray, shape (n_soft,)
        Penalty ``linear' s + 0.5 s' diag(quadratic) s`` per slack (in the QP's cost units per
        row unit; both > 0).
    """

    def __init__(self, solver_name: str, problem: QPProblem, settings: QPSettings, soft: np.ndarray,
                 linear: np.ndarray, quadratic: np.ndarray) -> None:
        n, m = problem.n, problem.m
        mask = np.asarray(soft, dtype=bool).reshape(-1)
        ns = int(mask.sum())
        if mask.shape != (m,) or ns == 0:
            raise ConfigurationError(f"SoftRowsQP: need a mask of {m} rows with at least one soft row.")
        self._si = np.flatnonzero(mask)
        self._hi = np.flatnonzero(~mask)
        self.n, self.m, self.n_soft = n, m, ns
        self._q = np.asarray(linear, dtype=float).reshape(ns)
        self._h = np.asarray(quadratic, dtype=float).reshape(ns)
        N, M = n + ns, m + ns
        from flatmpc.qp.factory import validate_solver_name
        from flatmpc.qp.setup_cost import check_qp_setup

        kind, backend = validate_solver_name(solver_name)
        self._native: DaqpSoftRowsQP | None = None
        if (kind, backend) == ("direct", "daqp"):
            check_qp_setup(n, m, backend)
            self._native = DaqpSoftRowsQP(problem, settings, mask, self._q, self._h)
            self.inner = self._native
            return
        check_qp_setup(N, M, backend)  # before the arrays below are allocated
        self._H = np.zeros((N, N))
        self._H[:n, :n] = problem.H
        self._H[n:, n:] = np.diag(self._h)
        self._g = np.zeros(N)
        self._g[:n] = problem.g
        self._g[n:] = self._q
        lb = np.concatenate([problem.lb, np.zeros(ns)])
        ub = np.concatenate([problem.ub, np.full(ns, np.inf)])
        # rows: soft lower (a x + s >= l), soft upper (a x - s <= u), then the hard rows
        self._A = np.zeros((M, N))
        self._l = np.full(M, -np.inf)
        self._u = np.full(M, np.inf)
        self._A[:ns, n:] = np.eye(ns)
        self._A[ns: 2 * ns, n:] = -np.eye(ns)
        self._fill_rows(problem.A, problem.l, problem.u)
        self.inner = make_qp_solver(solver_name, QPProblem(self._H, self._g, lb, ub, self._A, self._l, self._u),
                                    settings)
        self._slack = np.zeros(ns)

    def _fill_rows(self, A: np.ndarray | None, l: np.ndarray | None, u: np.ndarray | None) -> None:
        n, ns, si, hi = self.n, self.n_soft, self._si, self._hi
        if A is not None:
            self._A[:ns, :n] = A[si]
            self._A[ns: 2 * ns, :n] = A[si]
            self._A[2 * ns:, :n] = A[hi]
        if l is not None:
            self._l[:ns] = l[si]
            self._l[2 * ns:] = l[hi]
        if u is not None:
            self._u[ns: 2 * ns] = u[si]
            self._u[2 * ns:] = u[hi]

    @property
    def last_slack(self) -> np.ndarray:
        """The soft rows' slacks at the last solve, (n_soft,) [row unit]."""
        return self._native.last_slack if self._native is not None else self._slack

    @property
    def name(self) -> str:
        """The wrapped backend's name."""
        return str(self.inner.name)

    @property
    def path(self) -> str:
        """The wrapped backend's path, with the softening noted."""
        if self._native is not None:
            return self._native.path
        return f"{self.inner.path}, {self.n_soft} soft rows (slack L1 + L2)"

    @property
    def accepts_x0(self) -> bool:
        """False: the slacks have no guess (the direct backends warm-start themselves)."""
        return False

    @property
    def settings(self) -> QPSettings:
        """The wrapped backend's settings."""
        return self.inner.settings

    def reset_warm_start(self) -> None:
        """Forget the wrapped backend's warm start."""
        self.inner.reset_warm_start()

    def set_penalty(self, linear: np.ndarray, quadratic: np.ndarray) -> None:
        """New penalty weights (e.g. after the rows were rescaled); applied at the next solve."""
        if self._native is not None:
            self._native.set_penalty(linear, quadratic)
            return
        self._q[:] = linear
        self._h[:] = quadratic
        n = self.n
        self._g[n:] = self._q
        self._H[n:, n:] = np.diag(self._h)
        self._h_dirty = True

    def solve(self, g: np.ndarray | None = None, *, x0: np.ndarray | None = None, A: np.ndarray | None = None,
              l: np.ndarray | None = None, u: np.ndarray | None = None, H: np.ndarray | None = None) -> QPResult:
        """Solve the softened QP; the result holds the original n variables and m row multipliers."""
        n, ns = self.n, self.n_soft
        if x0 is not None:
            raise ConfigurationError("SoftRowsQP.solve: takes no x0 (the backend warm-starts itself).")
        if self._native is not None:
            return self._native.solve(g, A=A, l=l, u=u, H=H)
        if g is not None:
            self._g[:n] = g
        rows = A is not None or l is not None or u is not None
        if rows:
            self._fill_rows(A, l, u)
        Hn = None
        if H is not None or getattr(self, "_h_dirty", False):
            if H is not None:
                self._H[:n, :n] = H
            Hn = self._H
            self._h_dirty = False
        res = self.inner.solve(self._g, A=self._A if A is not None else None, l=self._l if rows else None,
                               u=self._u if rows else None, H=Hn)
        self._slack = res.x[n:].copy()
        y = np.zeros(self.m)
        y[self._si] = res.y[:ns] + res.y[ns: 2 * ns]
        y[self._hi] = res.y[2 * ns:]
        return QPResult(res.x[:n].copy(), res.status, res.iterations, res.solve_time, res.objective, y,
                        res.z[:n].copy(), res.backend_status)

    def current_problem(self) -> QPProblem:
        """The softened QP with its slacks as variables (n + n_soft, the slacks last)."""
        return self.inner.current_problem()
