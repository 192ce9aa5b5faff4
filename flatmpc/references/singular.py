"""Where a plan meets the singular set of its maps: the decoupling dv/du singular between samples or at an end.

Call contract
-------------
::

    t_extra = singular_samples(traj, times, X, U, dbar, p)   # (k,) extra check times [s]
    tc, h = singular_points(traj, times, X, U, dbar, p)      # (j,) singular points [s], spacing there [s]
    keep = defined_samples(maps, X, U, dbar, p)              # (n,) bool: False at a 0/0 sample

At a point where the decoupling matrix B(x, u) = dv/du is singular (|det B| = 0), the input map
u = B^-1 (v - a(x)) is 0/0: the input is bounded nearby only if the plan's v meets a(x) there at
least as fast as B vanishes, else it grows without bound as the plan approaches the point. A
dense check on a fixed grid sees neither: a crossing between two samples leaves every sample
finite, and a sample on the point itself returns whatever the 0/0 rounds to.

:func:`singular_samples` finds the samples where ``|det B|`` has a local minimum (a sign change
or a touch, the plan's ends included) below ``SINGULAR_FRACTION`` of its largest value along
the plan, narrows each to the point where ``|det B|`` is smallest (``ROUNDS`` rounds of
``PROBES`` probes, vectorized), takes it as singular where ``|det B|`` falls there below
``ZERO_FRACTION`` of the largest or ``DROP`` of the sampled minimum (a root or a cusp as |n|,
where a regular minimum stays near its sampled value), and returns the times approaching it from
both sides at ``L 10^(-k/2)``, k = ``FIRST`` .. ``FIRST + DEPTH - 1`` (L the motion's duration:
the same offsets whatever the sampling, so a plan's verdict does not depend on it), within
[t_start, t_end]: the limit of the input at the point is what these samples show. The approach
stops at ``L 1e-7``, above the offset where the flat coordinates' rounding dominates the
vanishing numerator (a crossing the input passes bounded, the thrust's rate vanishing with the
thrust, stays bounded there).
:func:`defined_samples` marks a sample whose input is non-finite where ``|det B|`` vanishes
(relative ``ZERO_FRACTION``): the maps have no value there, and its approach samples stand for
it. A plan without a singular point (every model whose decoupling stays regular) gets no extra
times and no sample dropped.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flatmpc.errors import reraise_interrupt

__all__ = ["DEPTH", "DROP", "FIRST", "PROBES", "ROUNDS", "SINGULAR_FRACTION", "ZERO_FRACTION", "decoupling_measure",
           "defined_samples", "may_be_singular", "singular_points", "singular_samples"]

SINGULAR_FRACTION = 0.25
"""A sample's |det B| below this fraction of the plan's largest is a candidate singular point."""
ZERO_FRACTION = 1e-6
"""|det B| below this fraction of the plan's largest, after narrowing: a singular point."""
PROBES = 33
"""Probes per narrowing round."""
ROUNDS = 7
"""Narrowing rounds (the bracket shrinks by (PROBES - 1) / 2 per round)."""
FIRST = 4
"""The first approach offset: L 10^(-FIRST/2) (L the motion's duration)."""
DEPTH = 11
"""Approach samples per side: offsets L 10^(-k/2), k = FIRST .. FIRST + DEPTH - 1 (down to L 1e-7)."""
DROP = 1e-3
"""|det B| narrowed to below this fraction of its sampled minimum: it vanishes there (a cusp as |n| or a root)."""


def decoupling_measure(maps: Any, X: np.ndarray, U: np.ndarray, dbar: np.ndarray, p: np.ndarray) -> np.ndarray | None:
    """|det B(x, u)| at each row of X (n, nx), U (n, nu); None when the maps carry no decoupling matrix."""
    dec = getattr(maps, "decoupling", None)
    n = X.shape[0]
    if dec is None or n == 0:
        return None
    nu = maps.system.nu
    db = np.asarray(dbar, dtype=float).reshape(-1)
    Uf = np.where(np.isfinite(U), U, 0.0)  # B of an input-affine system does not depend on u
    try:
        B = dec.map(n)(X.T, Uf.T, np.tile(db[:, None], (1, n)), np.tile(np.asarray(p, dtype=float)[:, None], (1, n)))
    except Exception as exc:
        reraise_interrupt(exc)
        return None
    B = np.array(B, dtype=float).reshape(nu, nu, n, order="F")
    with np.errstate(all="ignore"):
        B = np.moveaxis(B, 2, 0)
        ok = np.all(np.isfinite(B), axis=(1, 2))
        out = np.full(n, np.nan)
        out[ok] = np.abs(np.linalg.det(B[ok]))
    return out


def defined_samples(maps: Any, X: np.ndarray, U: np.ndarray, dbar: np.ndarray, p: np.ndarray) -> np.ndarray:
    """False where the input is non-finite on the singular set (|det B| ~ 0): the maps' 0/0, not a violation."""
    keep = np.ones(X.shape[0], dtype=bool)
    bad = ~np.all(np.isfinite(U), axis=1) & np.all(np.isfinite(X), axis=1)
    if not bad.any():
        return keep
    d = decoupling_measure(maps, X, U, dbar, p)
    if d is None:
        return keep
    scale = float(np.nanmax(d, initial=0.0))
    keep[bad & (d <= ZERO_FRACTION * scale)] = False
    return keep


def _candidates(d: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float]:
    """``(indices, |det B| with non-finite as inf, its largest)`` of the samples' local minima of |det B| below
    ``SINGULAR_FRACTION`` of the largest (none for fewer than 3 samples or no positive largest)."""
    none = np.zeros(0, dtype=int)
    if d is None or d.size < 3:
        return none, np.zeros(0), 0.0
    scale = float(np.nanmax(d, initial=0.0))
    if not np.isfinite(scale) or scale <= 0.0:
        return none, np.zeros(0), 0.0
    dd = np.where(np.isfinite(d), d, np.inf)
    left = np.concatenate([[np.inf], dd[:-1]])
    right = np.concatenate([dd[1:], [np.inf]])
    return np.flatnonzero((dd <= left) & (dd <= right) & (dd <= SINGULAR_FRACTION * scale)), dd, scale


def may_be_singular(maps: Any, X: np.ndarray, U: np.ndarray, dbar: np.ndarray, p: np.ndarray) -> bool:
    """Whether samples X (n, nx), U (n, nu) hold a candidate singular point (:func:`singular_points`'s
    first test, without the plan): a local minimum of |det B| below ``SINGULAR_FRACTION`` of the largest."""
    return bool(_candidates(decoupling_measure(maps, X, U, dbar, p))[0].size)


def _measure_at(traj: Any, t: np.ndarray, dbar: np.ndarray, p: np.ndarray) -> np.ndarray:
    X, U = traj.state_input(t, dbar, p)
    d = decoupling_measure(traj.maps, np.atleast_2d(X), np.atleast_2d(U), dbar, p)
    return np.full(t.size, np.nan) if d is None else d


def singular_samples(traj: Any, times: np.ndarray, X: np.ndarray, U: np.ndarray, dbar: np.ndarray,
                     p: np.ndarray) -> np.ndarray:
    """Times [s] approaching every singular point of the plan between or at ``times`` (module docstring).

    Parameters and the points found as :func:`singular_points`.
    """
    tc, _ = singular_points(traj, times, X, U, dbar, p)
    if tc.size == 0:
        return np.zeros(0)
    L = np.array([_motion_length(traj, t) for t in tc])
    offs = 10.0 ** (-0.5 * np.arange(FIRST, FIRST + DEPTH))
    out = np.concatenate([(tc[:, None] - L[:, None] * offs[None, :]).reshape(-1),
                          (tc[:, None] + L[:, None] * offs[None, :]).reshape(-1)])
    return np.unique(out[(out >= traj.t_start) & (out <= traj.t_end)])


def _motion_length(traj: Any, t: float) -> float:
    """The duration [s] of the motion holding t (the plan's span outside every motion)."""
    for a, T in traj.motions:
        if a <= t <= a + T:
            return float(T)
    return float(traj.t_end - traj.t_start)


def singular_points(traj: Any, times: np.ndarray, X: np.ndarray, U: np.ndarray, dbar: np.ndarray,
                    p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the times [s] of the plan's singular points, the sample spacing around each [s]) (module docstring).

    Parameters
    ----------
    traj : FlatTrajectory
        The plan (read through ``state_input``).
    times : numpy.ndarray, shape (n,)
        The check's sorted sample times [s].
    X, U : numpy.ndarray, shapes (n, nx), (n, nu)
        The plan mapped at ``times``.
    dbar, p : numpy.ndarray
        What the plan is mapped with.
    """
    cand, dd, scale = _candidates(decoupling_measure(traj.maps, X, U, dbar, p))
    if cand.size == 0:
        return np.zeros(0), np.zeros(0)
    a = times[np.maximum(cand - 1, 0)]
    b = times[np.minimum(cand + 1, times.size - 1)]
    h = 0.5 * (b - a)
    for _ in range(ROUNDS):  # every candidate's bracket narrowed around its smallest |det B| at once
        frac = np.linspace(0.0, 1.0, PROBES)
        grid = a[:, None] + (b - a)[:, None] * frac[None, :]
        vals = _measure_at(traj, grid.reshape(-1), dbar, p).reshape(grid.shape)
        k = np.argmin(np.where(np.isfinite(vals), vals, np.inf), axis=1)
        rows = np.arange(grid.shape[0])
        a_new = grid[rows, np.maximum(k - 1, 0)]
        b_new = grid[rows, np.minimum(k + 1, PROBES - 1)]
        a, b = a_new, b_new
    tc = 0.5 * (a + b)
    dc = _measure_at(traj, tc, dbar, p)
    at_ends = (np.abs(tc - traj.t_start) <= 1e-9 * h) | (np.abs(tc - traj.t_end) <= 1e-9 * h)
    dc = np.where(np.isfinite(dc), dc, np.inf)  # no state there (the plan left the maps' domain): not a root
    singular = (dc <= ZERO_FRACTION * scale) | (dc <= DROP * dd[cand]) | at_ends & (dd[cand] <= ZERO_FRACTION * scale)
    return tc[singular], h[singular]
