"""The analysis box and its quasi-random samples.

The box holds every state, input and disturbance by name (``Signal.range``), the disturbance
derivatives ``<d>_d<k>`` (default: the disturbance's own range, as the derivation does) and any
overrides the caller gives. Samples are scrambled Sobol points (``scipy.stats.qmc.Sobol``, a
fixed seed), shape ``(len(names), n)``; parameters stay at their defaults.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from flatmpc.errors import UnknownOptionError
from flatmpc.flatness.sampling import check_bounds, sobol_points
from flatmpc.system import FlatSystem

__all__ = ["box_ranges", "half_widths", "nominal", "range_of", "sobol_samples"]

BoxLike = Mapping[str, tuple[float, float]] | None


def _derivative_base(name: str, disturbances: Sequence[str]) -> str | None:
    base, sep, k = name.rpartition("_d")
    return base if sep and k.isdigit() and int(k) >= 1 and base in disturbances else None


def box_ranges(system: FlatSystem, box: BoxLike = None) -> dict[str, tuple[float, float]]:
    """``{name: (low, high)}`` for the states, inputs and disturbances, with ``box`` overrides.

    ``box`` may also name disturbance derivatives (``zr_d1``); other derivative names resolve
    through :func:`range_of`.

    Raises
    ------
    UnknownOptionError
        A key is neither a state, an input, a disturbance nor a disturbance derivative.
    ConfigurationError
        A bound pair is not finite with low < high.
    """
    ranges: dict[str, tuple[float, float]] = {}
    for s in (*system.states, *system.inputs, *system.disturbances):
        ranges[s.name] = s.range
    for key, value in (box or {}).items():
        if key not in ranges and _derivative_base(str(key), system.disturbance_names) is None:
            raise UnknownOptionError(
                "signal in box", str(key), list(ranges),
                hint="box keys are state, input, disturbance and disturbance-derivative (<d>_d1) names.",
            )
        ranges[str(key)] = check_bounds(str(key), value)
    return ranges


def range_of(system: FlatSystem, ranges: Mapping[str, tuple[float, float]], name: str) -> tuple[float, float]:
    """The range of ``name``; a disturbance derivative defaults to its disturbance's range."""
    if name in ranges:
        return ranges[name]
    base = _derivative_base(name, system.disturbance_names)
    if base is None:
        raise KeyError(name)
    return ranges[base]


def sobol_samples(
    system: FlatSystem, ranges: Mapping[str, tuple[float, float]], names: Sequence[str], n: int, seed: int
) -> np.ndarray:
    """``n`` scrambled Sobol points of the box over ``names``, shape ``(len(names), n)``.

    ``n`` is rounded up to a power of two (Sobol's balance); the box's centre is not among them.
    """
    n = 1 << max(0, int(np.ceil(np.log2(max(1, n)))))
    return sobol_points(tuple(names), {k: range_of(system, ranges, k) for k in names}, n, seed)


def nominal(system: FlatSystem, ranges: Mapping[str, tuple[float, float]], names: Sequence[str]) -> np.ndarray:
    """The box's centre over ``names``, shape ``(len(names),)``."""
    return np.array([0.5 * sum(range_of(system, ranges, k)) for k in names], dtype=float)


def half_widths(system: FlatSystem, ranges: Mapping[str, tuple[float, float]], names: Sequence[str]) -> np.ndarray:
    """Half the box's width over ``names`` (the scale of each coordinate), shape ``(len(names),)``."""
    return np.array([0.5 * (range_of(system, ranges, k)[1] - range_of(system, ranges, k)[0]) for k in names])
