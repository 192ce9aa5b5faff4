"""Why an input map has no finite u at a point, and what to do: for error messages only (numpy, slow).

Call contract
-------------
``no_input_reason(maps, x, v, dbar, p) -> (why, what)``: ``input_beyond_range``'s diagnosis where there is
one, else a decoupling singular at the middle of the inputs' range, or a v outside what one input gives
over its range. ``input_beyond_range(maps, x, v, dbar, p) -> (why, what) or None``: a u outside the
declared range that gives v (:func:`~flatmpc.flatness.inverse.solve_beyond_reach`): beyond the inverse's
reach, or within it where flat_input touches v without crossing it (a root of even multiplicity: a
singular point, such as P = V^2 / R at rest); None when none does. ``why`` completes "no finite input
gives ...: "; ``what`` is one sentence.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from flatmpc.flatness.inverse import REACH_WIDENINGS, solve_beyond_reach

if TYPE_CHECKING:
    from flatmpc.flatness.maps import FlatnessMaps

__all__ = ["input_beyond_range", "no_input_reason"]


def _input_range(maps: FlatnessMaps) -> tuple[np.ndarray, np.ndarray]:
    """The inputs' declared ranges (lo, hi)."""
    lo = np.array([s.range[0] for s in maps.system.inputs], dtype=float)
    hi = np.array([s.range[1] for s in maps.system.inputs], dtype=float)
    return lo, hi


def input_beyond_range(maps: FlatnessMaps, x: np.ndarray, v: np.ndarray, dbar: np.ndarray,
                       p: np.ndarray) -> tuple[str, str] | None:
    """``(why, what to do)`` where a u outside the declared range gives v at x, else None (module docstring)."""
    lo, hi = _input_range(maps)
    names = maps.system.input_names
    u_far = solve_beyond_reach(maps.flat_input, x, v, dbar, p, lo, hi)
    if u_far is None:
        return None
    would = ", ".join(f"{n} = {val:.6g}" for n, val in zip(names, u_far.tolist(), strict=True))
    rng = ", ".join(f"{n} in {a:g} .. {b:g}" for n, a, b in zip(names, lo.tolist(), hi.tolist(), strict=True))
    width = np.where(np.isfinite(hi - lo), hi - lo, np.inf)
    reach = 2.0**REACH_WIDENINGS * width
    if np.all((u_far >= lo - reach) & (u_far <= hi + reach)):  # within the reach: a root without a sign change
        return (f"u would be {would}, outside the declared range ({rng}), where flat_input touches v without "
                "crossing it (a root of even multiplicity, where the input acts on the output to second order "
                "only: a singular point), which the inverse's bracket does not find",
                "Expected a v an input inside its declared range gives; widen the input's range to hold that u "
                "and derive again (derive then reports the singular set), or ask for a v away from it.")
    return (f"the inverse found no u within 2^{REACH_WIDENINGS} x the range ({rng}) around it (u would be "
            f"{would})", "Expected a v that an input near its declared range gives; ask for less (a v "
            "bound, an input limit) or widen the input's range and derive again.")


def no_input_reason(maps: FlatnessMaps, x: np.ndarray, v: np.ndarray, dbar: np.ndarray,
                    p: np.ndarray) -> tuple[str, str]:
    """``(why, what to do)`` where the input map returned no finite u at (x, v) (module docstring)."""
    beyond = input_beyond_range(maps, x, v, dbar, p)
    if beyond is not None:
        return beyond
    lo, hi = _input_range(maps)
    names = maps.system.input_names
    why = "the inverse found no solution"
    if maps.decoupling is not None:
        u_mid = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
        B = np.asarray(maps.decoupling(x, u_mid, dbar, p), dtype=float).reshape(maps.system.nu, -1)
        smin = float(np.linalg.svd(B, compute_uv=False)[-1]) if np.all(np.isfinite(B)) else float("nan")
        if smin == 0.0:
            why = ("the decoupling matrix dy^(r)/du is singular there (smallest singular value 0 at the middle of "
                   "the inputs' range)")
    if why == "the inverse found no solution" and maps.system.nu == 1 and np.isfinite(lo[0] + hi[0]):
        with np.errstate(all="ignore"):
            ends = [float(np.asarray(maps.flat_input(x, e, dbar, p)).reshape(-1)[0]) for e in (lo[0], hi[0])]
        if all(np.isfinite(ends)) and not min(ends) <= float(v[0]) <= max(ends):
            return (f"{maps.v_names[0]} = {float(v[0]):.6g} lies outside the {ends[0]:.6g} .. {ends[1]:.6g} that "
                    f"{names[0]} gives over its range {lo[0]:g} .. {hi[0]:g} here, and no {names[0]} outside the "
                    "range gives it either", "Expected a v the input can give at this state; bound v (v_min, "
                    "v_max) to what the input gives.")
    return why, ("Expected a state where the inputs act on the outputs' highest derivatives; start away from the "
                 "singular set (print(maps) names it) or choose another flat output.")
