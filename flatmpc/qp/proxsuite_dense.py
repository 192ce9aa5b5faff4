"""ProxSuite's dense ProxQP used directly, set up once (a first-class backend).

The call sequence, fixed by measurement and by two crashes of proxsuite 0.8.0 (setting
``settings.initial_guess`` after ``init()`` and before the first ``solve()`` is a segmentation
fault, ``/work/shared/notes/solver-quirks.md``; so is ``update()`` between ``init()`` and the
first ``solve()`` when ``initial_guess = WARM_START_WITH_PREVIOUS_RESULT``)::

    constructor:  qp = proxsuite.proxqp.dense.QP(n, 0, m, True)   # native box support
                  qp.settings.<every setting> = ...                # before init; initial_guess =
                                                                   #   EQUALITY_CONSTRAINED
                  qp.init(H, g, None, None, C, l, u, lb, ub)       # once: constant H, box, Ruiz
                  qp.solve()                                       # prime: results exist
                  qp.settings.initial_guess = WARM_START_WITH_PREVIOUS_RESULT   # after it (warm_start)
    per solve:    qp.update(g=g [, C=A, l=l, u=u], update_preconditioner=False)  # only what changed
                  qp.solve()                                       # warm: previous x, y, z
    on MAX_ITER:  initial_guess = EQUALITY_CONSTRAINED; qp.solve(); initial_guess = WARM_START...

The box never changes after ``init`` and H only for relinearized MPC (``solve(g, H=H_k)``), so
``update`` passes only what changed and keeps the Ruiz equilibration computed by ``init``
(``update_preconditioner=False``, explicit although it is 0.8.0's default): ProxSuite does not
recompute the preconditioner per step. ``tests/test_qp_proxsuite_sequence.py`` runs this sequence in a subprocess (a
segfault fails the test instead of killing pytest) and records the attribute writes and calls
to check their order.

Iterations are capped by ``settings.max_iter`` per attempt. A warm start that ends at MAX_ITER
is retried once, cold (``EQUALITY_CONSTRAINED_INITIAL_GUESS``) on the same data, and the warm
start is restored for the next solve: measured with max_iter = 200 on the box-active QPs that
``benchmarks/bench_qp_box.py`` records from the quarter car's closed loop, a warm start at
Np = 100 that once ends at MAX_ITER leaves ProxSuite's proximal parameters where the following
warm starts also fail (351 of 1500 solves); with the cold retry, 2 retries in 2800 solves and no
unsolved QP. With the default max_iter = 1000 the recorded run needed no retry at Np = 5..200.
``n_cold_retries`` counts them; the result's ``iterations`` is the sum of both
attempts and ``solve_time`` covers both. After a solve that failed (both attempts, e.g. an
infeasible QP) the next solve starts cold and is not retried: one attempt of at most
``max_iter`` iterations per step while the QPs stay infeasible, instead of two (measured on
``tests/test_limits.py``'s infeasible set, 20 variables: 16.7 ms -> about half per step).

Infeasibility: with native box constraints ProxSuite 0.8.0 does not always detect an infeasible
QP (measured: 20 variables in [-1, 1] and one row sum(x) >= 50 end at MAX_ITER after ~6000
iterations, 48 ms, whatever ``eps_primal_inf``); a solve that ends at MAX_ITER is therefore
decided by one linear program (:func:`flatmpc.qp.feasibility.constraints_feasible`, ~1-30 ms,
cached while the rows and the box stay the same) and reported ``PRIMAL_INFEASIBLE`` when the
constraints admit no point.

Deadline: while the QPs stay proven infeasible (an MPC whose rows cannot be met for a while),
every further solve would again run to ``max_iter``. With ``settings.time_limit`` (MPC-DF passes
its sample time) those solves run on a second workspace, built on the first proven-infeasible
solve, whose outer iteration cap is what fits in the time limit (the time of one outer iteration
measured by the priming solve; at least :data:`_MIN_OUTER`) and which always starts cold; the
first solve there that succeeds ends the streak, and the main workspace takes over again, cold
and with all the current data. Feasible solves never run on the capped workspace, so their
results do not depend on the machine's speed (highway_bump at Np = 20 and 50: the same
fallbacks with and without the limit). Measured on the 20-variable infeasible QP with a 2 ms
limit: ~200 instead of ~2000 iterations and 1.7 ms instead of 12.7 ms a step (cap 39 outer
iterations).

``WARM_START_WITH_PREVIOUS_RESULT`` reports ``PROXQP_SOLVED`` on points ~1e-5 inside an
active bound unless ``check_duality_gap`` is on (the complementarity is then wrong by the
same amount; measured again at Np = 100: 383 of 1500 solutions fail the KKT check without it),
so the duality-gap check is always enabled here, with ``eps_duality_gap_abs = eps_abs``.

The warm start is ProxSuite's previous primal-dual result, not an explicit shifted guess:
``solve(x0, None, None)`` after an ``update`` returned ``PROXQP_MAX_ITER_REACHED`` with a
point outside the box on a 6-variable test QP, and with native box constraints ProxSuite
accepts no box multipliers in ``solve(x, y, z)``. Passing ``x0`` therefore raises.

Equilibration: ProxSuite applies its own Ruiz scaling at ``init``. A further diagonal (Jacobi
or Ruiz) equilibration of the condensed Hessian in this adapter was measured on the quarter
car's scaled QP and makes it worse (condition number 27 -> 40 at Np = 100, 4.5e3 -> 1.8e4 at
Np = 200; its diagonal is already 1 at the top): the ill-conditioning is not diagonal, so it is
not done here (a better basis for v belongs to the condensing, :mod:`flatmpc.controllers`).
"""

from __future__ import annotations

import time

import numpy as np

from flatmpc.errors import SolverUnavailableError
from flatmpc.qp.base import QPSolver
from flatmpc.qp.problem import QPProblem, QPResult, QPSettings, QPStatus

_MAX_ITER_IN = 10
"""ProxSuite's inner iterations per outer one (its default 1500; see ``_init_workspace``)."""
_MIN_OUTER = 10
"""The least outer iteration cap of the capped workspace (module docstring, Deadline)."""

__all__ = ["ProxsuiteDenseSolver"]


def _import_proxsuite():
    try:
        import proxsuite
    except ImportError as exc:  # pragma: no cover - proxsuite is a hard dependency
        raise SolverUnavailableError(
            "QP solver", "proxsuite", [], hint='ProxSuite is not installed; run `pip install proxsuite`.'
        ) from exc
    return proxsuite


class ProxsuiteDenseSolver(QPSolver):
    """ProxSuite dense QP, initialized once, per solve only the changed data updated.

    Parameters
    ----------
    problem : QPProblem
        H and the box are fixed for the adapter's lifetime; g, A, l, u may change per solve.
    settings : QPSettings, optional
        ``eps_abs`` -> ``eps_abs`` and ``eps_duality_gap_abs``; ``eps_rel`` -> ``eps_rel`` and
        ``eps_duality_gap_rel``; ``max_iter``; ``warm_start`` -> ``initial_guess =
        WARM_START_WITH_PREVIOUS_RESULT`` (else ``EQUALITY_CONSTRAINED_INITIAL_GUESS``);
        ``box_as_rows`` -> box passed as ``C = I`` rows instead of ``l_box``/``u_box``;
        ``time_limit`` -> a lower ``max_iter`` (module docstring, Deadline).
    """

    def __init__(self, problem: QPProblem, settings: QPSettings | None = None) -> None:
        super().__init__(problem, settings)
        self._feasible: tuple[bytes, bool | None] | None = None
        self._capped = None  # the deadline-capped workspace, built on the first proven-infeasible solve
        self.capped_max_iter: int | None = None
        if self.settings.time_limit is not None:
            import scipy.optimize  # noqa: F401  (the infeasibility LP's import, here rather than inside a step)
        self._init_workspace()

    def reset_warm_start(self) -> None:
        """A new ProxSuite workspace, initialised as in the constructor (its warm start lives there)."""
        self._init_workspace()

    def _init_workspace(self) -> None:
        """The main workspace (created, configured, initialised and primed) and the solver state."""
        ps = _import_proxsuite()
        self._qp, self._outer_seconds = self._make_workspace(int(self.settings.max_iter), self.settings.warm_start)
        self.n_cold_retries = 0
        self._prev_solved = True  # the primed workspace is a solved start
        self._streak = False  # the last solve was proven infeasible: the next ones run capped
        self._main_stale = False  # the capped workspace solved last: the main one needs all the data, cold
        out = ps.proxqp.QPSolverOutput
        self._max_iter = out.PROXQP_MAX_ITER_REACHED
        self._status_map = {
            out.PROXQP_SOLVED: QPStatus.SOLVED,
            out.PROXQP_MAX_ITER_REACHED: QPStatus.MAX_ITER,
            out.PROXQP_PRIMAL_INFEASIBLE: QPStatus.PRIMAL_INFEASIBLE,
            out.PROXQP_DUAL_INFEASIBLE: QPStatus.DUAL_INFEASIBLE,
            out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: QPStatus.INACCURATE,
        }

    def _make_workspace(self, max_iter: int, warm: bool) -> tuple[object, float]:
        """A QP object (every setting before ``init``, module docstring) and the measured time of one
        outer iteration of its priming solve [s]."""
        ps = _import_proxsuite()
        s = self.settings
        n, m = self.n, self.m
        self._rows = s.box_as_rows
        n_in = m + n if self._rows else m
        qp = ps.proxqp.dense.QP(n, 0, n_in) if self._rows else ps.proxqp.dense.QP(n, 0, n_in, True)
        # Every setting BEFORE init (proxsuite 0.8.0 segfaults otherwise; module docstring).
        qp.settings.eps_abs = s.eps_abs
        qp.settings.eps_rel = s.eps_rel
        qp.settings.max_iter = int(max_iter)
        # ProxSuite tests max_iter (outer BCL iterations) and counts the inner semi-smooth Newton ones,
        # up to max_iter_in = 1500 per outer one: an infeasible softened QP (20 stages of input rows)
        # ran 1e5 iterations, 5 s, under max_iter = 100; with max_iter_in = max_iter still 1e4 (0.5 s).
        # Capped at 10 the same step stops at ~1e3, within 10 feasible steps, and every recorded
        # box-active QP at Np = 5, 20, 100 still passes the KKT check (benchmarks/bench_qp_box.py).
        qp.settings.max_iter_in = min(int(qp.settings.max_iter_in), _MAX_ITER_IN)
        qp.settings.verbose = False
        qp.settings.compute_timings = False
        qp.settings.check_duality_gap = True
        qp.settings.eps_duality_gap_abs = s.eps_abs
        qp.settings.eps_duality_gap_rel = s.eps_rel
        ig = ps.proxqp.InitialGuess
        self._cold, self._warm_guess = ig.EQUALITY_CONSTRAINED_INITIAL_GUESS, ig.WARM_START_WITH_PREVIOUS_RESULT
        qp.settings.initial_guess = self._cold
        if self._rows:
            self._C = np.vstack([self._A, np.eye(n)])
            self._cl = np.concatenate([self._l, self._lb])
            self._cu = np.concatenate([self._u, self._ub])
            qp.init(self._H, self._g, None, None, self._C, self._cl, self._cu)
        else:
            C = self._A if m else None
            qp.init(self._H, self._g, None, None, C, self._l if m else None, self._u if m else None, self._lb, self._ub)
        t0 = time.perf_counter()
        qp.solve()  # prime (an update before the first solve segfaults with warm starts)
        outer = (time.perf_counter() - t0) / max(int(qp.results.info.iter_ext), 1)
        if warm:  # only now: written between init and the first solve it segfaults
            qp.settings.initial_guess = self._warm_guess
        return qp, outer


    @property
    def name(self) -> str:
        """``"proxsuite"``."""
        return "proxsuite"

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
        """One ``update`` of the changed data and one ``solve``, a cold retry on MAX_ITER; while the QPs are
        proven infeasible, on the capped workspace (module docstring)."""
        self._store(g, A, l, u, H)
        t0 = time.perf_counter()
        if self._streak and self.settings.time_limit is not None:
            res = self._solve_capped(t0)
            if res is not None:
                return res
        qp, m = self._qp, self.m
        rows_changed = A is not None or l is not None or u is not None
        Hk = self._H if H is not None else None
        if self._main_stale:  # the capped workspace solved last: every current datum, and a cold start
            self._full_update(qp)
            self._main_stale = False
            self._prev_solved = False
        elif rows_changed:
            if self._rows:
                self._C[:m] = self._A
                self._cl[:m], self._cu[:m] = self._l, self._u
                qp.update(H=Hk, g=self._g, C=self._C, l=self._cl, u=self._cu, update_preconditioner=False)
            else:
                qp.update(H=Hk, g=self._g, C=self._A if A is not None else None, l=self._l, u=self._u,
                          update_preconditioner=False)
        elif g is not None or H is not None:
            qp.update(H=Hk, g=self._g, update_preconditioner=False)
        cold_first = self.settings.warm_start and not self._prev_solved
        if cold_first:  # the previous result failed: warm-starting from it is no start at all
            qp.settings.initial_guess = self._cold
        qp.solve()
        if cold_first:
            qp.settings.initial_guess = self._warm_guess
        res = qp.results
        info = res.info
        iters = info.iter
        if info.status == self._max_iter and self.settings.warm_start and not cold_first:
            # the warm start stalled: once cold on the same data, then warm again (module docstring)
            self.n_cold_retries += 1
            qp.settings.initial_guess = self._cold
            qp.solve()
            qp.settings.initial_guess = self._warm_guess
            res = qp.results
            info = res.info
            iters += info.iter
        out = self._result(res, iters, t0)
        self._prev_solved = out.status == QPStatus.SOLVED
        self._streak = out.status == QPStatus.PRIMAL_INFEASIBLE
        return out

    def _result(self, res: object, iters: int, t0: float) -> QPResult:
        """The QPResult of ProxSuite's results, MAX_ITER decided by the feasibility LP (module docstring)."""
        m = self.m
        info = res.info  # type: ignore[attr-defined]
        x = res.x  # type: ignore[attr-defined]
        zall = res.z  # type: ignore[attr-defined]  # [rows (m), box (n)] in both layouts
        y, z = zall[:m], zall[m:]
        status = self._status_map.get(info.status, QPStatus.FAILED)
        backend_status = info.status.name
        if status == QPStatus.MAX_ITER and self._infeasible():
            status = QPStatus.PRIMAL_INFEASIBLE
            backend_status += " (the constraints admit no point: a linear program proves it)"
        obj = info.objValue
        s_ = sum(x.tolist())
        if s_ - s_ != 0.0:  # nan or inf in x
            status, obj = QPStatus.FAILED, float("nan")
        return QPResult(x, status, iters, time.perf_counter() - t0, obj, y, z, backend_status)

    def _full_update(self, qp: object) -> None:
        """Pass every current datum (H, g, rows) to a workspace, keeping its preconditioner."""
        m = self.m
        if self._rows:
            self._C[:m] = self._A
            self._cl[:m], self._cu[:m] = self._l, self._u
            qp.update(H=self._H, g=self._g, C=self._C, l=self._cl, u=self._cu,  # type: ignore[attr-defined]
                      update_preconditioner=False)
        else:
            qp.update(H=self._H, g=self._g, C=self._A if m else None, l=self._l if m else None,  # type: ignore[attr-defined]
                      u=self._u if m else None, update_preconditioner=False)

    def _solve_capped(self, t0: float) -> QPResult | None:
        """One cold solve on the deadline-capped workspace; None when the main workspace must solve
        (no cap would be lower than max_iter, or the QP turned out feasible but needs more iterations)."""
        if self._capped is None:
            limit = float(self.settings.time_limit)  # type: ignore[arg-type]
            cap = max(_MIN_OUTER, int(limit / max(self._outer_seconds, 1e-9)))
            if cap >= int(self.settings.max_iter):
                self._streak = False
                return None
            self._capped, _ = self._make_workspace(cap, warm=False)  # initialised with the current data
            self.capped_max_iter = cap
        else:
            self._full_update(self._capped)
        qp = self._capped
        qp.solve()  # type: ignore[attr-defined]
        res = qp.results  # type: ignore[attr-defined]
        if res.info.status == self._max_iter and not self._infeasible():
            self._streak = False  # feasible after all: the main workspace solves it, cold, in full
            self._main_stale = True
            return None
        out = self._result(res, res.info.iter, t0)
        self._main_stale = True
        self._prev_solved = False
        self._streak = out.status == QPStatus.PRIMAL_INFEASIBLE
        return out

    def _infeasible(self) -> bool:
        """Whether the current rows and box admit no point (module docstring, Infeasibility; cached)."""
        from flatmpc.qp.feasibility import constraints_feasible

        A = self._A if self.m else np.zeros((0, self.n))
        key = b"".join(np.ascontiguousarray(a).tobytes() for a in (A, self._l, self._u, self._lb, self._ub))
        if self._feasible is None or self._feasible[0] != key:
            self._feasible = (key, constraints_feasible(A, self._l, self._u, self._lb, self._ub))
        return self._feasible[1] is False
