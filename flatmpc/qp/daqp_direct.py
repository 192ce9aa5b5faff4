"""DAQP (dual active-set) used directly through its reusable ``daqp.Model`` workspace.

Call sequence::

    constructor:  d = daqp.Model(); d.settings = {...}
                  d.setup(H, g, A, bupper=[ub; u], blower=[lb; l], sense)   # once
    per solve:    d.update(f=g [, A=A, bupper=..., blower=...])             # only what changed
                  x, fval, exitflag, info = d.solve()

``update`` keeps the active set of the previous solve (DAQP's own warm start); with
``settings.warm_start = False`` the constraint senses are reset to "inactive" on every solve
(a cold start). DAQP takes no primal guess through ``update``, so ``solve(x0=...)`` raises.
Measured on the quarter-car QP: ``Model.update + solve`` is faster than the one-shot
``daqp.solve`` (which redoes the setup every call); see ``benchmarks/bench_mpc_df.py``.
Infinite bounds are passed as +-1e30 (DAQP's infinity).

When only g changes (the MPC hot path, warm start on), ``solve`` takes a short path: g copied
into the adapter's buffer, ``update(f=...)``, ``solve()``, a finiteness check on ``x.tolist()``
and the result; measured ~10 us of which ~7 us are DAQP's own two calls (its C solve reports
~1 us, the rest is the Cython wrapper building its result tuple and dict).
"""

from __future__ import annotations

import time

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, SolverUnavailableError
from flatmpc.qp.base import QPSolver
from flatmpc.qp.problem import QPProblem, QPResult, QPSettings, QPStatus

__all__ = ["DaqpSolver"]

_perf = time.perf_counter

_INF = 1e30
_STATUS = {
    1: QPStatus.SOLVED,
    2: QPStatus.SOLVED,  # soft-constraint optimum (no soft constraints are used here)
    -1: QPStatus.PRIMAL_INFEASIBLE,
    -3: QPStatus.DUAL_INFEASIBLE,
    -4: QPStatus.MAX_ITER,
}


class DaqpSolver(QPSolver):
    """DAQP direct (see the module docstring).

    Parameters
    ----------
    problem : QPProblem
        H and the box are fixed; g, A, l, u may change per solve.
    settings : QPSettings, optional
        ``eps_abs`` -> ``primal_tol``; ``max_iter`` -> ``iter_limit``; ``warm_start`` keeps the
        previous active set. ``eps_rel`` and ``box_as_rows`` do not apply to an active-set
        method and must be left at their defaults.
    """

    def __init__(self, problem: QPProblem, settings: QPSettings | None = None) -> None:
        super().__init__(problem, settings)
        try:
            import daqp
        except ImportError as exc:  # pragma: no cover - daqp is a hard dependency
            raise SolverUnavailableError(
                "QP solver", "daqp", [], hint="DAQP is not installed; run `pip install daqp`."
            ) from exc
        s = self.settings
        if s.eps_rel != QPSettings.eps_rel or s.box_as_rows != QPSettings.box_as_rows:
            raise ConfigurationError(
                "DaqpSolver: eps_rel and box_as_rows have no meaning for DAQP (an active-set method); "
                f"received eps_rel={s.eps_rel}, box_as_rows={s.box_as_rows}. Leave them at their defaults."
            )
        n, m = self.n, self.m
        self._bu = np.clip(np.concatenate([self._ub, self._u]), -_INF, _INF)
        self._bl = np.clip(np.concatenate([self._lb, self._l]), -_INF, _INF)
        self._sense = np.zeros(n + m, dtype=np.int32)
        self._Ad = np.ascontiguousarray(self._A) if m else np.zeros((0, n))
        d = daqp.Model()
        d.settings = {"primal_tol": float(s.eps_abs), "iter_limit": int(s.max_iter)}
        flag, _ = d.setup(self._H, self._g, self._Ad, self._bu, self._bl, self._sense)
        if flag < 0:
            raise ConfigurationError(
                f"DaqpSolver: daqp setup failed with exit flag {flag} (H not positive definite?). "
                "Check the Hessian, or use solver='proxsuite'."
            )
        self._d = d
        self._warm = bool(s.warm_start)
        self._gshape = (n,)
        self._y_empty = np.zeros(0)

    def reset_warm_start(self) -> None:
        """Clear DAQP's active set: every constraint back to inactive, as after construction."""
        self._sense[:] = 0
        flag, _ = self._d.setup(self._H, self._g, self._Ad, self._bu, self._bl, self._sense)
        if flag < 0:  # the same data was accepted at construction
            raise ConfigurationError(f"DaqpSolver.reset_warm_start: daqp setup failed with exit flag {flag}.")

    @property
    def name(self) -> str:
        """``"daqp"``."""
        return "daqp"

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
        """One ``update`` and one ``solve`` (see the module docstring)."""
        n, m = self.n, self.m
        if A is None and l is None and u is None and H is None and g is not None and self._warm:
            # the MPC hot path: only the linear term changes (no dict, no clip, no numpy reductions)
            if g.shape != self._gshape:
                raise DimensionError(f"daqp.solve: g must have shape ({n},), received {g.shape}.")
            gb = self._g
            gb[:] = g
            t0 = _perf()
            self._d.update(f=gb)
            x, fval, flag, info = self._d.solve()
            elapsed = _perf() - t0
            status = _STATUS.get(flag, QPStatus.FAILED)
            s_ = sum(x.tolist())
            if s_ - s_ != 0.0:  # nan or inf in x
                status, fval = QPStatus.FAILED, float("nan")
            lam = info["lam"]
            y, z = (self._y_empty, lam) if m == 0 else (lam[n : n + m], lam[:n])
            return QPResult(x, status, info["iterations"], elapsed, fval, y, z, str(flag))
        self._store(g, A, l, u, H)
        kw: dict[str, np.ndarray] = {}
        if H is not None:
            kw["H"] = self._H
        if g is not None:
            kw["f"] = self._g
        if A is not None:
            self._Ad[:] = self._A
            kw["A"] = self._Ad
        if l is not None or u is not None:
            self._bu[n:] = np.clip(self._u, -_INF, _INF)
            self._bl[n:] = np.clip(self._l, -_INF, _INF)
            kw["bupper"], kw["blower"] = self._bu, self._bl
        if not self.settings.warm_start:
            self._sense[:] = 0
            kw["sense"] = self._sense
        t0 = time.perf_counter()
        if kw:
            self._d.update(**kw)
        x, fval, flag, info = self._d.solve()
        elapsed = time.perf_counter() - t0
        lam = info["lam"]
        status = _STATUS.get(flag, QPStatus.FAILED)
        s_ = sum(x.tolist())
        if s_ - s_ != 0.0:  # nan or inf in x
            status, fval = QPStatus.FAILED, float("nan")
        return QPResult(x, status, info["iterations"], elapsed, fval, lam[n : n + m], lam[:n], str(flag))
