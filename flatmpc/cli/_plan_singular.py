"""Where a planned motion passes through the singular set of the decoupling matrix: the plan command's warning.

Call contract
-------------
``singular_crossings(plan, maps, t, X, U) -> list[Crossing]``: ``t`` (N,) [s] the plan's samples,
``X`` (N, nx) and ``U`` (N, nu) its states and inputs there. The points are the planner's own
(:func:`flatmpc.references.singular.singular_points`: the local minima of ``|det B(x, u)|`` of the
decoupling matrix dv/du along the samples, narrowed, where it vanishes), the plan's ends left out: a
plan at rest may start on the singular set with a finite input. At such a point the input map divides
by a vanishing factor: the input is unbounded unless the flat output's highest derivative vanishes with
it, and a fixed grid of samples steps over the spike (a propeller whose thrust is kT n|n| reversing at
n = 0). Each crossing carries ``|det B|`` there relative to its largest on the samples and the largest
input found on a fine grid between its neighbouring samples, for the message.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Crossing", "crossing_message", "singular_crossings"]

_FINE = 401
"""Samples of the input between a crossing's neighbouring samples."""


@dataclass(frozen=True)
class Crossing:
    """One passage through the singular set: time [s], relative |det B| there, the worst input nearby."""

    t: float
    relative: float
    input_name: str
    worst: float
    unit: str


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
    from flatmpc.references.singular import decoupling_measure, singular_points

    system = maps.system
    db = np.zeros(maps.n_dbar)
    p = np.asarray(system.p_default, dtype=float)
    tc, h = singular_points(plan, t, X, U, db, p)
    inner = (tc - h > t[0]) & (tc + h < t[-1])  # the held ends are not crossings
    if not inner.any():
        return []
    scale = float(np.nanmax(decoupling_measure(maps, X, U, db, p)))
    Xc, Uc = plan.state_input(tc[inner])
    rel = decoupling_measure(maps, np.atleast_2d(Xc), np.atleast_2d(Uc), db, p) / scale
    out: list[Crossing] = []
    for tm, hm, r in zip(tc[inner], h[inner], rel, strict=True):
        _, Uf = plan.state_input(np.linspace(tm - hm, tm + hm, _FINE))
        Uf = np.where(np.isfinite(Uf), Uf, np.inf)
        j = int(np.argmax(np.max(np.abs(Uf), axis=0)))
        col = Uf[:, j]
        worst = float(col[int(np.argmax(np.abs(col)))])
        out.append(Crossing(float(tm), float(r), system.inputs[j].name, worst, system.inputs[j].unit))
    return out


def crossing_message(c: Crossing, sampled: tuple[float, float]) -> str:
    """The warning line of one crossing; ``sampled`` the input's (min, max) over the plan's own samples."""
    return (f"the plan passes through the singular set of the decoupling matrix at t = {c.t:.6g} s (|det dv/du| "
            f"{c.relative:.2g} of its largest along the plan): the input map divides by a vanishing factor there, "
            f"so {c.input_name} is unbounded near it unless the flat output's highest derivative vanishes with it; "
            f"sampled finer around it, {c.input_name} reaches {c.worst:.4g} {c.unit} (on the plan's samples "
            f"[{sampled[0]:.4g}, {sampled[1]:.4g}]). The limits check above samples the plan and can miss it: plan "
            "a motion that stays off the singular set (a slower one, or one that stops before reversing).")
