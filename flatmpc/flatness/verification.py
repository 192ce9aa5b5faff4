"""The result of verifying derived flatness maps on sample points (:func:`flatmpc.flatness.verify.verify_maps`).

:class:`Verification` is a frozen record of the round-trip errors, the decoupling matrix's rank,
conditioning and smallest value found in the box, and where the maps fail; it is a field of
:class:`~flatmpc.flatness.maps.FlatnessMaps` (re-exported there).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["Verification"]


@dataclass(frozen=True)
class Verification:
    """Numerical verification of the derived maps at sample points.

    Attributes
    ----------
    n_samples : int
        Number of random sample points (x, u, dbar inside the signals' ranges).
    seed : int
        Seed of the sampling.
    round_trip_state : float
        max over samples of ``|from_flat(to_flat(x)) - x|_inf / (1 + |x|_inf)``.
    round_trip_input : float
        max over samples of ``|flat_input(x, input_map(x, v)) - v|_inf / (1 + |v|_inf)``.
    decoupling_rank_min : int
        Smallest numerical rank of the decoupling matrix dy^(r)/du over the samples.
    decoupling_cond_max : float
        Largest 2-norm condition number of the decoupling matrix over the samples.
    decoupling_singular_fraction : float
        Share of samples at which the decoupling matrix is numerically singular.
    passed : bool
        True when both round trips are below ``tolerance`` and the decoupling matrix has full
        rank at every sample.
    tolerance : float
        Round-trip tolerance used for ``passed``.
    decoupling_varies : bool
        Whether the decoupling matrix depends on (x, u, dbar) at all (False: constant, nothing
        to search and nothing to check at run time).
    decoupling_min : float
        Smallest conditioning measure found in the box: ``|det|`` of the decoupling matrix (one
        input: its absolute value) or, for several inputs, the smallest singular value; from the
        samples and from a CasADi ``nlpsol`` (IPOPT) minimisation of ``det^2`` started at the
        ``singular_starts`` samples where it is smallest.
    decoupling_box_max : float
        Largest value of the same measure over the samples (the reference for the ratio).
    decoupling_ratio : float
        ``decoupling_min / decoupling_box_max`` (1 for a constant decoupling matrix).
    singular_point : mapping of name to float or None
        Where ``decoupling_min`` was found (states, inputs, dbar by name), when it is within
        ``singular_tol`` of singular (or the sampled det changes sign); else None.
    singular_tol : float
        Relative tolerance: the box contains a singular point when ``decoupling_ratio <=
        singular_tol``; controllers treat points below ``singular_tol * decoupling_box_max`` as
        singular.
    message : str
        Why verification failed (empty when it passed).
    failed_fraction : float
        Share of samples at which a round trip failed (an inverse found no solution, or another).
    worst_error : float
        Largest relative round-trip error found (samples and the local search around the worst).
    worst_point : mapping of name to float or None
        Where it was found (states, inputs, dbar by name), when it is at least ``tolerance``.
    worst_map : str
        The map that fails there: ``"from_flat"`` or ``"input_map"`` (empty when none fails).
    worst_reason : str
        Why: no solution found, another branch, or the input not reproducing v.
    """

    n_samples: int
    seed: int
    round_trip_state: float
    round_trip_input: float
    decoupling_rank_min: int
    decoupling_cond_max: float
    decoupling_singular_fraction: float
    passed: bool
    tolerance: float
    decoupling_varies: bool = False
    decoupling_min: float = float("nan")
    decoupling_box_max: float = float("nan")
    decoupling_ratio: float = 1.0
    singular_point: Mapping[str, float] | None = None
    singular_tol: float = 1e-6
    message: str = ""
    failed_fraction: float = 0.0
    worst_error: float = 0.0
    worst_point: Mapping[str, float] | None = None
    worst_map: str = ""
    worst_reason: str = ""
