"""Box-active QPs taken from real closed-loop steps, and every backend replayed on them.

Call contract
-------------
::

    bounds = binding_bounds(exp, {"Np": 20}, share=0.5)           # v limits that bind on >= 50 %
    seq = record_qp_sequence(exp, {"Np": 20, **bounds})          # the QPs MPC-DF solved, in order
    reps = replay_qp_sequence(seq, ["daqp", "proxsuite"])        # per backend: times, KKT, unsolved

:func:`record_qp_sequence` runs MPC-DF (``unconstrained_fast_path=False``, so the backend is
called at every step) in closed loop on the experiment and records each QP the controller
hands to its backend: the constant scaled Hessian and box of its
:class:`~flatmpc.qp.QPProblem` and the per-step linear term ``g`` (and rows, when they change).
:func:`replay_qp_sequence` builds one adapter per backend on that problem and solves the
recorded sequence in order (so warm starts see the same step-to-step change as in the loop),
interleaving the backends solve by solve,
timing each ``solve`` call [s] with ``perf_counter`` around it and checking every solution
with :func:`flatmpc.qp.kkt_residuals` (relative residuals <= ``kkt_tol``).

:func:`binding_bounds` finds limits that bind without a number chosen by hand: a pilot run
with the model's own v limits records the plan's level ``max_i |V_i| / v_lim`` per step; the
limits are scaled by the ``1 - share - margin`` quantile of that level, and tightened (by the
same rule on the constrained run) until the box is active on at least ``share`` of the steps
of the constrained closed loop, which is then measured and returned. Limits under which the
closed loop diverges or falls back are too tight: the next round takes the geometric mean of
that scale and the last one that did not bind enough.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, reraise_interrupt
from flatmpc.qp import QPProblem, QPSettings, kkt_residuals, make_qp_solver

__all__ = [
    "BoxQPSequence",
    "ReplayResult",
    "binding_bounds",
    "box_active",
    "record_qp_sequence",
    "replay_qp_sequence",
]


class _Recorder:
    """Stands in for a controller's QP adapter: forwards every call and records ``solve``'s data."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.g: list[np.ndarray] = []
        self.rows: list[dict[str, np.ndarray]] = []
        self.x: list[np.ndarray] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def solve(self, g: np.ndarray | None = None, **kw: Any) -> Any:
        res = self._inner.solve(g, **kw)
        self.g.append(np.array(self._inner._g if g is None else g, dtype=float))
        self.rows.append({k: np.array(v) for k, v in kw.items() if v is not None and k in ("A", "l", "u", "H")})
        self.x.append(np.array(res.x, dtype=float))
        return res


@dataclass(frozen=True, eq=False)
class BoxQPSequence:
    """The QPs of one closed-loop run, in order.

    Attributes
    ----------
    problem : QPProblem
        The adapter's problem at construction (scaled H, box; g of the first step).
    g : tuple of numpy.ndarray, shape (n,) each
        Linear term of every solve.
    rows : tuple of dict
        Per solve, the rows/Hessian passed with it (empty dicts when only g changed).
    x : tuple of numpy.ndarray
        The recording backend's solution of every solve (its level gives the box activity).
    overrides : dict
        The MPC-DF options of the run.
    box_share : float
        Share of solves with at least one bound active (:func:`box_active`) [-].
    fallbacks : int
        Fallback steps of the recorded closed loop.
    diverged : bool
        The recorded closed loop diverged.
    """

    problem: QPProblem
    g: tuple[np.ndarray, ...]
    rows: tuple[dict[str, np.ndarray], ...]
    x: tuple[np.ndarray, ...]
    overrides: dict[str, Any] = field(default_factory=dict)
    box_share: float = 0.0
    fallbacks: int = 0
    diverged: bool = False

    @property
    def n(self) -> int:
        """Number of QP variables (nv * Np)."""
        return self.problem.n

    def __len__(self) -> int:
        return len(self.g)


def box_active(x: np.ndarray, lb: np.ndarray, ub: np.ndarray, rtol: float = 1e-6) -> bool:
    """At least one entry of x on its bound (within ``rtol`` of the bound's magnitude, at least 1e-9).

    Only the first ``x.size`` bounds count (an adapter with soft rows appends slack variables to
    its problem and returns the decision variables alone).
    """
    lb, ub = lb[: x.size], ub[: x.size]
    tol_l = rtol * np.maximum(np.abs(lb), 1e-3)
    tol_u = rtol * np.maximum(np.abs(ub), 1e-3)
    return bool(np.any((np.isfinite(lb) & (x <= lb + tol_l)) | (np.isfinite(ub) & (x >= ub - tol_u))))


def record_qp_sequence(exp: Any, overrides: Mapping[str, Any] | None = None, controller: str = "mpc-df",
                       steps: int | None = None) -> BoxQPSequence:
    """Run ``controller`` in closed loop with the QP called at every step and record its QPs.

    Parameters
    ----------
    exp : flatmpc.experiment.Experiment
        The scenario (its duration sets the number of steps unless ``steps`` is given).
    overrides : mapping, optional
        MPC-DF options (``Np``, ``v_min``/``v_max``, ``solver``...); ``unconstrained_fast_path``
        is forced False, and ``engine`` "python" (the C step solves inside C, where no QP can be
        recorded; the QPs are the same).
    controller : str
        An MPC-DF registry name.
    steps : int, optional
        Record only the first ``steps`` solves.
    """
    ov = {**dict(overrides or {}), "unconstrained_fast_path": False, "engine": "python"}
    ctrl = exp.make_controller(controller, **ov)
    qp = getattr(ctrl, "qp", None)
    if qp is None or not hasattr(qp, "current_problem"):
        raise ConfigurationError(f"record_qp_sequence: controller {controller!r} has no QP adapter (.qp) to record.")
    problem = qp.current_problem()
    rec = _Recorder(qp)
    ctrl.qp = rec
    res = exp.run(ctrl)
    ctrl.qp = qp
    n = len(rec.g) if steps is None else min(steps, len(rec.g))
    if n == 0:
        raise ConfigurationError(f"record_qp_sequence: {controller!r} made no QP solve in {res.n_steps} steps.")
    from flatmpc.controllers.base import StepStatus

    act = [box_active(x, problem.lb, problem.ub) for x in rec.x[:n]]
    diverged = bool(res.metadata.get("diverged", False)) or any(e.kind == "divergence" for e in res.events)
    return BoxQPSequence(problem, tuple(rec.g[:n]), tuple(rec.rows[:n]), tuple(rec.x[:n]), dict(ov),
                         float(np.mean(act)), int(np.sum(res.status == int(StepStatus.FALLBACK))), diverged)


def _levels(seq: BoxQPSequence) -> np.ndarray:
    """Per solve, ``max_i |x_i| / bound_i`` (1 = on the bound) over the finite, symmetric-side bounds."""
    lb, ub = seq.problem.lb, seq.problem.ub
    lim = np.where(np.isfinite(ub), np.abs(ub), np.where(np.isfinite(lb), np.abs(lb), np.inf))
    return np.array([float(np.max(np.abs(x) / lim[: x.size])) for x in seq.x])  # soft-row slacks trail


def binding_bounds(exp: Any, overrides: Mapping[str, Any] | None = None, share: float = 0.5, *,
                   controller: str = "mpc-df", margin: float = 0.2, tries: int = 8,
                   strict: bool = True) -> dict[str, Any]:
    """``{"v_min": ..., "v_max": ...}``: the model's v limits scaled until they bind on >= ``share`` of the steps.

    Parameters
    ----------
    exp : flatmpc.experiment.Experiment
        The scenario.
    overrides : mapping, optional
        Other MPC-DF options (``Np``...); its ``v_min``/``v_max`` (else the registry's) are scaled.
    share : float
        Required share of steps with an active bound in the constrained closed loop (0 < share < 1).
    margin : float
        Extra share aimed at by the quantile (the closed loop moves once the box binds).
    tries : int
        Tightening rounds before giving up.
    strict : bool
        True: raise when no round reaches ``share``. False: return the limits of the round with
        the largest share among those whose loop neither diverged nor fell back (the bench then
        runs the row and its check reports "not binding").

    Raises
    ------
    ConfigurationError
        The limits are not on both sides of zero, or no round reached ``share``. Infinite limits
        start from the largest |v| of the unconstrained closed loop.
    """
    if not 0.0 < share < 1.0:
        raise ConfigurationError(f"binding_bounds: share must lie in (0, 1), received {share!r}.")
    ov = dict(overrides or {})
    ctrl = exp.make_controller(controller, **ov)
    vmin = np.array(ctrl.options.v_min, dtype=float)
    vmax = np.array(ctrl.options.v_max, dtype=float)
    if not (np.all(np.isfinite(vmin)) and np.all(np.isfinite(vmax))):
        # no finite limits: start from the largest |v| the unconstrained closed loop applies
        res = exp.run(ctrl)
        peak = np.max(np.abs(np.asarray(res.v, dtype=float).reshape(res.n_steps, -1)), axis=0)
        if not (np.all(np.isfinite(peak)) and np.all(peak > 0)):
            raise ConfigurationError(
                f"binding_bounds: the unconstrained closed loop applies |v| = {peak.tolist()}; with v ~ 0 no "
                "limit can bind. Use a scenario that excites the system."
            )
        vmin, vmax = np.where(np.isfinite(vmin), vmin, -peak), np.where(np.isfinite(vmax), vmax, peak)
    if not (np.all(vmin < 0) and np.all(vmax > 0)):
        raise ConfigurationError(
            f"binding_bounds: needs v limits on both sides of 0, received v_min={vmin.tolist()}, "
            f"v_max={vmax.tolist()}. Give v_min/v_max in the overrides."
        )
    scale, got = 1.0, 0.0
    too_tight: float | None = None  # largest scale whose closed loop diverged or fell back
    loose = 1.0  # a scale whose box binds on fewer steps than asked
    best: dict[str, Any] | None = None
    for _ in range(tries):
        bounds = {"v_min": tuple((scale * vmin).tolist()), "v_max": tuple((scale * vmax).tolist())}
        seq = record_qp_sequence(exp, {**ov, **bounds}, controller)
        got = seq.box_share
        if not (seq.diverged or seq.fallbacks) and (best is None or got > best["box_share"]):
            best = {**bounds, "box_share": got}
        if seq.diverged or seq.fallbacks:
            too_tight = scale
        elif got >= share:
            return {**bounds, "box_share": got}
        else:
            loose = scale
        if too_tight is None:
            q = float(np.quantile(_levels(seq), max(1.0 - share - margin, 0.05)))
            scale *= max(min(q, 0.9), 1e-6)
        else:  # between a loop that failed and one that did not bind enough
            scale = float(np.sqrt(too_tight * loose))
    if not strict and best is not None:
        return best
    raise ConfigurationError(
        f"binding_bounds: after {tries} rounds the box is active on {100 * got:.0f} % of the steps"
        + ("" if too_tight is None else " (tighter limits made the closed loop diverge or fall back)")
        + f", expected >= {100 * share:.0f} %. The scenario may not excite the input; try another road."
    )


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@dataclass(frozen=True)
class ReplayResult:
    """One backend on one recorded sequence.

    Attributes
    ----------
    solver : str
        Factory name.
    times : numpy.ndarray
        Wall time of every ``solve`` call [s].
    iterations : numpy.ndarray
        Iterations each solve reports (-1 when none).
    not_solved : int
        Solves whose status is not SOLVED (the controller would fall back).
    kkt_failures : int
        Solved points whose relative KKT residuals exceed ``kkt_tol``.
    kkt_worst : float
        Largest relative KKT residual over the SOLVED solves [-].
    max_dx : float
        Largest ``max|x - x_recorded|`` over the solves, in the QP's scaled units [-].
    error : str
        Why the backend could not run (empty when it ran).
    cold_retries : int or None
        ProxSuite direct: warm starts that hit MAX_ITER and were retried cold (None for others).
    """

    solver: str
    times: np.ndarray
    iterations: np.ndarray
    not_solved: int
    kkt_failures: int
    kkt_worst: float
    max_dx: float
    error: str = ""
    cold_retries: int | None = None

    @property
    def passed(self) -> bool:
        """Ran, every solve SOLVED and within the KKT tolerance."""
        return not self.error and self.not_solved == 0 and self.kkt_failures == 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (times in s)."""
        t = self.times
        ok = t.size > 0
        return {"solver": self.solver, "n": int(t.size), "passed": self.passed,
                "median_s": float(np.median(t)) if ok else None,
                "p99_s": float(np.percentile(t, 99)) if ok else None,
                "max_s": float(t.max()) if ok else None,
                "iterations_median": float(np.median(self.iterations)) if ok else None,
                "iterations_max": int(self.iterations.max()) if ok else None,
                "not_solved": self.not_solved, "kkt_failures": self.kkt_failures,
                "kkt_worst_rel": _finite(self.kkt_worst), "max_dx": _finite(self.max_dx), "error": self.error,
                "cold_retries": self.cold_retries}


def replay_qp_sequence(seq: BoxQPSequence, solvers: Sequence[str], settings: QPSettings | None = None, *,
                       kkt_tol: float = 1e-6) -> dict[str, ReplayResult]:
    """Solve the recorded sequence with every backend, interleaved (module docstring).

    Solve k is made by every backend (the order rotated by one per solve, so that load from
    other processes and cache effects spread over all of them) before solve k + 1. Backends with
    ``accepts_x0`` get their own previous solution as the primal guess. A backend that raises while
    being built or solving is reported with ``error`` set and dropped from the remaining solves.
    """
    s = settings if settings is not None else QPSettings()
    qps: dict[str, Any] = {}
    errors: dict[str, str] = {}
    for name in solvers:
        try:
            qps[name] = make_qp_solver(name, seq.problem, s)
        except Exception as exc:  # a backend that cannot take this problem is a measured outcome
            reraise_interrupt(exc)
            errors[name] = f"{type(exc).__name__}: {exc}"
    live = list(qps)
    n = len(seq)
    times = {b: np.full(n, np.nan) for b in live}
    its = {b: np.full(n, -1, dtype=np.int64) for b in live}
    bad = dict.fromkeys(live, 0)
    kbad = dict.fromkeys(live, 0)
    worst = dict.fromkeys(live, 0.0)
    dx = dict.fromkeys(live, 0.0)
    prev: dict[str, np.ndarray | None] = dict.fromkeys(live)
    for k in range(n):
        g, rows = seq.g[k], seq.rows[k]
        order = [live[(k + j) % len(live)] for j in range(len(live))] if live else []
        for b in order:
            qp = qps[b]
            x0 = prev[b] if (qp.accepts_x0 and s.warm_start) else None
            t0 = time.perf_counter()
            try:
                r = qp.solve(g, x0=x0, **rows) if x0 is not None else qp.solve(g, **rows)
            except Exception as exc:
                reraise_interrupt(exc)
                errors[b] = f"solve {k}: {type(exc).__name__}: {exc}"
                live.remove(b)
                continue
            times[b][k] = time.perf_counter() - t0
            its[b][k] = r.iterations
            if not r.ok:
                bad[b] += 1
                prev[b] = None
                continue
            prev[b] = np.array(r.x)
            rel = kkt_residuals(qp.current_problem(), r).max_rel()
            worst[b] = max(worst[b], rel)
            kbad[b] += rel > kkt_tol
            dx[b] = max(dx[b], float(np.max(np.abs(r.x - seq.x[k]))))
    out: dict[str, ReplayResult] = {}
    for b in solvers:
        if b not in qps:
            out[b] = ReplayResult(b, np.zeros(0), np.zeros(0, dtype=np.int64), 0, 0, math.nan, math.nan, errors[b])
            continue
        ok = np.isfinite(times[b])
        out[b] = ReplayResult(b, times[b][ok], its[b][ok], bad[b], int(kbad[b]), float(worst[b]), float(dx[b]),
                              errors.get(b, ""), getattr(qps[b], "n_cold_retries", None))
    return out
