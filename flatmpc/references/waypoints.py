"""Waypoints: a sequence of points, planned with durations or with minimum time per segment.

Call contract
-------------
::

    plan = plan_waypoints(maps, [p0, p1, p2], durations=[2.0, 3.0])          # through p1, smooth
    plan = plan_waypoints(maps, [p0, p1, p2], durations=[2.0, 3.0], stop=True)   # at rest at p1
    plan = plan_waypoints(maps, [p0, p1, p2], optimal=True, limits=...)      # each segment optimal
    plan = plan_waypoints(maps, [p0, p1, p2], durations=None, limits=...)    # minimum time each

Points are those of :func:`~flatmpc.references.plan_point_to_point` (the first may take
``start_input``, the last ``end_input``). With ``durations`` and ``stop=False``, an
intermediate setpoint ``{output: value}`` is passed through: its derivatives (v included) are
chosen to minimize the integral of |v|^2 over the whole plan, each segment the polynomial of
degree 2 r + 1 of its end conditions, so z and v are continuous through every waypoint (C^r);
an intermediate point that gives derivatives, a state or inputs is met as given. With
``stop=True``, with ``optimal=True`` (each segment :func:`~flatmpc.references.plan_optimal` with
its duration) and with ``durations=None`` (each segment
:func:`~flatmpc.references.plan_minimum_time`), every intermediate setpoint is a stop at rest;
the segments join with equal z and v, so the plan is again continuous to the chain's order.
Several flat outputs are planned together (every point names all of them). ``plan.report`` is
a tuple of the segments' :class:`~flatmpc.references.optimal.PlanReport` (None for polynomial
segments); ``plan.motions`` the segments' (t0, T).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import output_offsets
from flatmpc.references.endpoints import Conditions, Point, box_of, check_in_box, end_conditions, not_at_rest_error
from flatmpc.references.trajectory import (
    After,
    FlatTrajectory,
    _poly_matrix,
    check_after,
    check_duration,
    plan_vectors,
    segment_from_outputs,
)

__all__ = ["plan_waypoints"]


def _gram(r: int) -> np.ndarray:
    """G[k, l] = int_0^1 (d^r s^k / ds^r)(d^r s^l / ds^r) ds, k, l = 0..2r+1."""
    n = 2 * r + 2
    G = np.zeros((n, n))
    for k in range(r, n):
        for l in range(r, n):
            ck = math.factorial(k) / math.factorial(k - r)
            cl = math.factorial(l) / math.factorial(l - r)
            G[k, l] = ck * cl / (k + l - 2 * r + 1)
    return G


def _pass_through(conds: list[Conditions], free: list[bool], durations: Sequence[float], c0: int, r: int, i: int,
                  nz: int) -> list[np.ndarray]:
    """Each segment's polynomial (low order first, in its normalized time) of output i (offset c0, order r)
    with the derivatives at the free waypoints chosen to minimize the integral of v_i^2."""
    Minv = np.linalg.inv(_poly_matrix(r))
    G = _gram(r)
    w, Vg = np.linalg.eigh(G)
    L = (Vg * np.sqrt(np.clip(w, 0.0, None))).T  # L' L = G
    idx = {k: j for j, k in enumerate(k for k, f in enumerate(free) if f)}
    nu_ = r * len(idx)  # unknowns: y^(1..r) at each free waypoint

    def ders(k: int) -> tuple[np.ndarray, np.ndarray]:
        """(constant part, (r + 1, nu_) map of the unknowns) of y^(0..r) at waypoint k."""
        c = conds[k]
        const = np.concatenate([c.z[c0 : c0 + r], [c.v[i]]])
        A = np.zeros((r + 1, nu_))
        if k in idx:
            const[1:] = 0.0
            A[1:, r * idx[k] : r * idx[k] + r] = np.eye(r)
        return const, A

    rows, rhs, parts = [], [], []
    for m, T in enumerate(durations):
        sc = T ** np.arange(r + 1)
        (ca_, Aa), (cb, Ab) = ders(m), ders(m + 1)
        const = Minv @ np.concatenate([ca_ * sc, cb * sc])
        A = Minv @ np.vstack([Aa * sc[:, None], Ab * sc[:, None]])
        parts.append((const, A))
        wt = math.sqrt(T ** (1 - 2 * r))
        rows.append(wt * (L @ A))
        rhs.append(-wt * (L @ const))
    if nu_:
        sol = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    else:
        sol = np.zeros(0)
    return [const + A @ sol for const, A in parts]


def _concatenate(maps: FlatnessMaps, parts: list[FlatTrajectory], after: After, box: Any, p: np.ndarray,
                 dbar: np.ndarray, limits: Mapping[str, tuple[float, float]] | None, reports: tuple) -> FlatTrajectory:
    segs = tuple(s for tr in parts for s in tr._segments)
    motions = tuple(m for tr in parts for m in tr.motions)
    a, b = parts[0], parts[-1]
    return FlatTrajectory(maps, segs, (a._start_z, a._start_v), (b._end_z, b._end_v), box, p, dbar, after=after,
                          motions=motions, limits=limits, report=reports)


def plan_waypoints(
    maps: FlatnessMaps,
    points: Sequence[Point],
    durations: Sequence[float] | None = None,
    t0: float = 0.0,
    *,
    stop: bool = False,
    optimal: bool = False,
    after: After = "hold",
    start_input: Any = None,
    end_input: Any = None,
    cost: Any = None,
    scenario: Any = None,
    limits: Mapping[str, tuple[float, float]] | None = None,
    basis: str = "bspline",
    n_coefficients: int = 20,
    p: np.ndarray | None = None,
    dbar: np.ndarray | None = None,
    box: Mapping[str, tuple[float, float]] | None = None,
) -> FlatTrajectory:
    """A plan through ``points`` (module docstring).

    Parameters
    ----------
    points : sequence of points
        At least two; the first is the start, the last the end.
    durations : sequence of float, optional
        One duration per segment [s]; None: the minimum time of each segment within the limits.
    stop : bool
        With durations: stop at rest at every intermediate setpoint (default: pass through it).
    optimal : bool
        With durations: each segment the optimal plan within the limits (stops at the waypoints).
    after, start_input, end_input, cost, scenario, limits, basis, n_coefficients, p, dbar, box
        As :func:`~flatmpc.references.plan_optimal` (``after`` applies to the plan's two ends).

    Raises
    ------
    ConfigurationError
        Fewer than two points, durations of the wrong length or not > 0, an end in motion
        with ``after='hold'``.
    PlanInfeasibleError
        A segment has no plan within the limits (optimal or minimum time).
    """
    _, t0 = check_duration(1.0, t0, "plan_waypoints")
    after = check_after(after, "plan_waypoints")
    pts = list(points)
    if len(pts) < 2:
        raise ConfigurationError(f"plan_waypoints: expected at least two points, received {len(pts)}.")
    if durations is not None:
        durations = [float(d) for d in durations]
        if len(durations) != len(pts) - 1:
            raise ConfigurationError(
                f"plan_waypoints: expected one duration per segment ({len(pts) - 1}), received {len(durations)}. "
                "Give durations=None for the minimum time of each segment."
            )
        for d in durations:
            check_duration(d, 0.0, "plan_waypoints")
    pv, db = plan_vectors(maps, p, dbar, "plan_waypoints")
    bx = box_of(maps, box)
    conds = []
    for k, pt in enumerate(pts):
        what = "start" if k == 0 else "end" if k == len(pts) - 1 else f"waypoint {k}"
        inp = start_input if k == 0 else end_input if k == len(pts) - 1 else None
        c = end_conditions(maps, pt, what, pv, db, inp, "plan_waypoints")
        check_in_box(maps, c, what, bx, pv, db, "plan_waypoints")
        conds.append(c)
    for k in (0, len(conds) - 1):
        if after == "hold" and not conds[k].at_rest(maps):
            raise not_at_rest_error(maps, conds[k], "start" if k == 0 else "end", "plan_waypoints")
    times = [t0]
    if durations is not None and not optimal:
        free = [0 < k < len(conds) - 1 and not stop and c.given == "setpoint" for k, c in enumerate(conds)]
        polys = [_pass_through(conds, free, durations, c0, int(r), i, maps.nz)
                 for i, (c0, r) in enumerate(zip(output_offsets(maps), maps.relative_degrees, strict=True))]
        parts = []
        for m, T in enumerate(durations):
            seg = segment_from_outputs(maps, times[-1], T, [pl[m] for pl in polys])
            z1, v1 = _end_of(maps, seg)
            parts.append(FlatTrajectory(maps, (seg,), (conds[m].z, conds[m].v) if m == 0 else _start_of(maps, seg),
                                        (z1, v1) if m < len(durations) - 1 else (conds[-1].z, conds[-1].v), box, pv,
                                        db, after="continue"))
            times.append(times[-1] + T)
        return _concatenate(maps, parts, after, box, pv, db, limits, (None,) * len(parts))
    from flatmpc.references.min_time import plan_minimum_time
    from flatmpc.references.optimal import plan_optimal

    parts = []
    common = dict(cost=cost, scenario=scenario, limits=limits, basis=basis, n_coefficients=n_coefficients, p=pv,
                  dbar=db, box=box, after="continue", free_end_inputs=False)
    for m in range(len(conds) - 1):
        if durations is None:
            tr = plan_minimum_time(maps, conds[m], conds[m + 1], times[-1], **common)  # type: ignore[arg-type]
        else:
            tr = plan_optimal(maps, conds[m], conds[m + 1], durations[m], times[-1],  # type: ignore[arg-type]
                              **common)
        parts.append(tr)
        times.append(tr.t_end)
    reports = tuple(tr.report for tr in parts)
    return _concatenate(maps, parts, after, box, pv, db, limits, reports)


def _start_of(maps: FlatnessMaps, seg: Any) -> tuple[np.ndarray, np.ndarray]:
    vals = seg.C[:, 0]
    return vals[: maps.nz].copy(), vals[maps.nz :].copy()


def _end_of(maps: FlatnessMaps, seg: Any) -> tuple[np.ndarray, np.ndarray]:
    vals = seg.C.sum(axis=1)
    return vals[: maps.nz].copy(), vals[maps.nz :].copy()
