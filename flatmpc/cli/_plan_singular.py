"""Where a planned motion passes through the singular set of the decoupling matrix.

Call contract
-------------
``singular_crossings(plan, maps, t, X, U) -> list[Crossing]``: ``t`` (N,) [s] the plan's samples,
``X`` (N, nx) and ``U`` (N, nu) its states and inputs there. The measure is ``|det B(x, u)|`` of the
decoupling matrix ``maps.decoupling`` (dv/du) along the samples; every interior local minimum of it
is refined by a golden-section search between its neighbours, and one whose refined value is below
``REL_TOL`` of the largest sampled value is a crossing. At such a point the input map divides by a
vanishing factor: the input is unbounded unless the flat output's highest derivative vanishes with
it, and a fixed grid of samples steps over the spike (a propeller whose thrust is kT n|n| reversing at
n = 0). Each crossing carries the largest input found on a fine grid around it, for the message.
The held end points are not searched: a plan at rest may start on the singular set with a finite input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["REL_TOL", "Crossing", "crossing_message", "singular_crossings"]

REL_TOL = 1e-6
"""A refined |det B| below this fraction of the largest sampled |det B| is a crossing of the singular set."""

_FINE = 401
"""Samples of the input on the refined interval around a crossing."""


@dataclass(frozen=True)
class Crossing:
    """One passage through the singular set: time [s], relative |det B| there, the worst input nearby."""

    t: float
    relative: float
    input_name: str
    worst: float
    unit: str


def _measure(maps: Any, x: np.ndarray, u: np.ndarray, db: np.ndarray, p: np.ndarray) -> float:
    B = np.asarray(maps.decoupling(x, u, db, p), dtype=float).reshape(maps.system.nu, -1)
    if not np.all(np.isfinite(B)):  # no state for the flat coordinates there: no measure
        return 0.0
    d = abs(float(np.linalg.det(B)))
    return d if math.isfinite(d) else 0.0


def singular_crossings(plan: Any, maps: Any, t: np.ndarray, X: np.ndarray, U: np.ndarray) -> list[Crossing]:
    """The plan's interior passages through the decoupling matrix's singular set (module docstring).

    Parameters
    ----------
    plan : FlatTrajectory
        The plan (``state_input(times)`` maps it to states and inputs).
    maps : FlatnessMaps
        Its maps; without a ``decoupling`` Function nothing is searched.
    t : numpy.ndarray, shape (N,)
        Sample times [s].
    X, U : numpy.ndarray, shapes (N, nx), (N, nu)
        The planned states and inputs at ``t``.
    """
    if getattr(maps, "decoupling", None) is None or len(t) < 3:
        return []
    system = maps.system
    db = np.zeros(maps.n_dbar)
    p = np.asarray(system.p_default, dtype=float)
    D = np.array([_measure(maps, X[k], U[k], db, p) for k in range(len(t))])
    scale = float(np.max(D))
    if not scale > 0.0:
        return []

    def at(tk: float) -> float:
        xk, uk = plan.state_input(np.array([tk]))
        return _measure(maps, xk[0], uk[0], db, p)

    out: list[Crossing] = []
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for k in range(1, len(t) - 1):
        if not (D[k] <= D[k - 1] and D[k] <= D[k + 1]):
            continue
        a, b = float(t[k - 1]), float(t[k + 1])
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = at(c), at(d)
        for _ in range(60):
            if fc <= fd:
                b, d, fd = d, c, fc
                c = b - g * (b - a)
                fc = at(c)
            else:
                a, c, fc = c, d, fd
                d = a + g * (b - a)
                fd = at(d)
        tm = 0.5 * (a + b)
        rel = min(fc, fd, D[k]) / scale
        if rel >= REL_TOL:
            continue
        fine = np.linspace(float(t[k - 1]), float(t[k + 1]), _FINE)
        _, Uf = plan.state_input(fine)
        Uf = np.where(np.isfinite(Uf), Uf, np.inf)
        j = int(np.argmax(np.max(np.abs(Uf), axis=0)))
        col = Uf[:, j]
        worst = float(col[int(np.argmax(np.abs(col)))])
        if out and abs(out[-1].t - tm) < 1e-9 * max(1.0, abs(tm)):
            continue
        out.append(Crossing(tm, rel, system.inputs[j].name, worst, system.inputs[j].unit))
    return out


def crossing_message(c: Crossing, sampled: tuple[float, float]) -> str:
    """The warning line of one crossing; ``sampled`` the input's (min, max) over the plan's own samples."""
    return (f"the plan passes through the singular set of the decoupling matrix at t = {c.t:.6g} s (|det dv/du| "
            f"{c.relative:.2g} of its largest along the plan): the input map divides by a vanishing factor there, "
            f"so {c.input_name} is unbounded near it unless the flat output's highest derivative vanishes with it; "
            f"sampled finer around it, {c.input_name} reaches {c.worst:.4g} {c.unit} (on the plan's samples "
            f"[{sampled[0]:.4g}, {sampled[1]:.4g}]). The limits check above samples the plan and can miss it: plan "
            "a motion that stays off the singular set (a slower one, or one that stops before reversing).")
