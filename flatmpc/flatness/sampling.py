"""The verification box and quasi-random points in it.

Call contract
-------------
``box_ranges(system, dbar_names, box) -> dict[name, (low, high)]``: one range per state, input,
disturbance and dbar derivative name (units of the signal, per s^j for the j-th derivative).

``sobol_points(names, ranges, n, seed) -> ndarray (len(names), n)``: scrambled Sobol points of the
box, one column per point (a power of two is best; other counts are taken from the next one).

``default_sample_count(dim) -> int``: how many points the verification takes for a box of ``dim``
dimensions: ``128 * dim`` rounded up to a power of two, between 1024 and 8192. A region covering
1 % of the box is then missed with probability ``0.99**1024 < 4e-5``.

``numerically_zero(values, scale, rtol) -> bool``: whether sampled values vanish relative to the
sizes of the terms that make them.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.system import FlatSystem

__all__ = ["box_ranges", "check_bounds", "default_sample_count", "numerically_zero", "sobol_points"]


def box_ranges(
    system: FlatSystem, dbar_names: tuple[str, ...], box: Mapping[str, tuple[float, float]] | None
) -> dict[str, tuple[float, float]]:
    """The verification box: ``Signal.range`` of every signal, overridden by ``box``.

    A derivative name ``<d>_d<j>`` without an entry of its own takes the range of ``d``.

    Raises
    ------
    UnknownOptionError
        ``box`` names a signal that does not exist.
    ConfigurationError
        A box entry is not a pair of finite numbers with low < high.
    """
    ranges: dict[str, tuple[float, float]] = {}
    for s in (*system.states, *system.inputs, *system.disturbances):
        ranges[s.name] = (float(s.range[0]), float(s.range[1]))
    base = {n: s.range for n, s in zip(system.disturbance_names, system.disturbances, strict=True)}
    for name in dbar_names:
        if name not in ranges:
            ranges[name] = base[name.rsplit("_d", 1)[0]]
    for key, value in (box or {}).items():
        if key not in ranges:
            raise UnknownOptionError(
                "signal in box", key, list(ranges), hint="box keys are state, input, disturbance and dbar names."
            )
        ranges[key] = check_bounds(key, value)
    return ranges


def check_bounds(key: str, value: object) -> tuple[float, float]:
    """A box entry as ``(low, high)``: finite numbers with low < high.

    Raises
    ------
    ConfigurationError
        It is not a pair of numbers, or not finite with low < high.
    """
    try:
        lo, hi = (float(b) for b in value)  # type: ignore[attr-defined]
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(
            f"box[{key!r}]: expected a pair (low, high) of numbers, received {value!r}. Give e.g. (-0.1, 0.1)."
        ) from exc
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ConfigurationError(
            f"box[{key!r}]: expected finite bounds with low < high, received ({lo}, {hi}). Give e.g. (-0.1, 0.1)."
        )
    return lo, hi


def default_sample_count(dim: int) -> int:
    """Verification points for a box of ``dim`` dimensions (module docstring)."""
    n = 128 * max(int(dim), 1)
    return int(min(max(2 ** math.ceil(math.log2(n)), 1024), 8192))


def sobol_points(
    names: tuple[str, ...], ranges: Mapping[str, tuple[float, float]], n: int, seed: int
) -> np.ndarray:
    """Scrambled Sobol points of the box spanned by ``names``, shape (len(names), n)."""
    if not names:
        return np.zeros((0, n))
    from scipy.stats import qmc

    lo = np.array([ranges[k][0] for k in names], dtype=float)
    hi = np.array([ranges[k][1] for k in names], dtype=float)
    engine = qmc.Sobol(d=len(names), scramble=True, seed=seed)
    with warnings.catch_warnings():  # a count that is not a power of two is fine for checking
        warnings.simplefilter("ignore", UserWarning)
        unit = engine.random(n)
    return (lo[:, None] + (hi - lo)[:, None] * unit.T).astype(float)


def numerically_zero(values: np.ndarray, scale: np.ndarray, rtol: float) -> bool:
    """Whether every finite sampled value is at most ``rtol`` times the size of its terms.

    ``scale`` holds, per sample, the magnitude of the terms whose sum is the value (e.g.
    ``|dh/dx| |df/du|`` for a Lie derivative's input coefficient); a value of exactly zero is zero
    whatever its scale. Non-finite samples (outside the expression's domain) are ignored; when no
    sample is finite, the answer is False.
    """
    values = np.abs(np.asarray(values, dtype=float))
    scale = np.abs(np.asarray(scale, dtype=float))
    ok = np.isfinite(values) & np.isfinite(scale)
    if not np.any(ok):
        return False
    return bool(np.all(values[ok] <= rtol * scale[ok]))
