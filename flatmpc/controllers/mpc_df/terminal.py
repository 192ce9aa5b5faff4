"""MPC-DF's terminal weights: the cost-to-go of the chain beyond the horizon.

Call contract
-------------
``dare_cost_to_go(Ad, Bd, Qz, Rz, Nz) -> P`` solves the discrete Riccati equation of the chain
(Ad, Bd) with the stage cost ``z' Qz z + 2 z' Nz v + v' Rz v`` (flat coordinates), or raises
ConfigurationError when it has no stabilizing solution.

``horizon_law_radius(Ad, Bd, Qz, Rz, Nz, PN, Np) -> float``: the spectral radius of the
unconstrained finite-horizon law's closed loop (``terminal_cost="auto"`` adds ``"bounded_dare"``
only where it is >= 1).

``bounded_cost_to_go(Ad, Bd, Qz, Rz, Nz, rows, v_half, starts) -> (P, rho)``: the cost-to-go for
``terminal_cost="bounded_dare"``. ``rows`` (m, nz) and ``weights`` (m,) are the soft rows'
quadratic penalty in flat coordinates (``weights[j] (rows[j] z)^2``, the l2 part of the exact
penalty as if the row were beyond its limit), added to Qz; ``v_half`` (nu,) is the v box's half
width (inf: no bound); ``starts`` (nz, m) are the flat-coordinate deviations at which each soft
row is one limit width beyond its limit. P is the DARE's with the input weight ``rho Rz``, rho the
smallest power of 10 (10^0 .. 10^:data:`RHO_MAX_EXP`) for which the tail law ``v = -K z`` of that
Riccati equation keeps every v inside the box from every start (the peak of ``|K Acl^k z0|`` over
the tail; when none passes, the factor after which the peak stops falling by 1 % per decade, or the
largest whose Riccati equation is still solvable). Constructor only (scipy).

Why: with the paper's cost (no terminal weight) a chain of integrators with a v box is steered
by a horizon that cannot see what a saturated plan winds up in the higher derivatives. On the
quarter car under the inner loop, with the 3 mm travel limit, the unconstrained law's
closed-loop eigenvalues are already outside the unit circle (|lambda| 1.0049 / 1.0086 / 1.0074 at
Np = 10 / 20 / 50), and with the soft rows active (their l2 part a weight l2 / width^2 on the
travel) 1.020 / 1.028 / 0.993; the DARE of the stage cost alone (``"dare"``) makes the
unconstrained law stable (0.984) but not the active one at Np = 10 and 20 (1.021, 1.005), and
its tail law asks for 3e6 where the box allows 3000, so it prices a wound-up chain as cheap.
With the soft rows' weight in the Riccati equation and the tail law kept inside the box the
closed loop is bounded at every Np (docs/limits.md has the numbers).
"""

from __future__ import annotations

import math

import numpy as np

from flatmpc.errors import ConfigurationError

RHO_MAX_EXP = 16
"""The largest input-weight factor tried is 10**RHO_MAX_EXP (then the tail law is nearly free drift)."""
_TAIL_DECAY = 1e-6
"""The tail is followed until the state's largest component decays to this share of its start."""
_TAIL_MAX_STEPS = 200_000
_STALL = 0.99
"""The factor stops growing when the tail's peak falls by less than 1 % per decade."""


def dare_cost_to_go(Ad: np.ndarray, Bd: np.ndarray, Qz: np.ndarray, Rz: np.ndarray, Nz: np.ndarray) -> np.ndarray:
    """P of the discrete Riccati equation of (Ad, Bd) with stage weights (Qz, Rz, Nz) (module docstring)."""
    from scipy.linalg import solve_discrete_are

    try:
        P = solve_discrete_are(Ad, Bd, Qz, Rz, s=Nz)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigurationError(
            f"MPCDFOptions.terminal_cost: the Riccati equation has no stabilizing solution ({exc}). "
            "Give Q weight on the states the flat output needs, or use terminal_cost='none'."
        ) from exc
    return 0.5 * (P + P.T)


def horizon_law_radius(Ad: np.ndarray, Bd: np.ndarray, Qz: np.ndarray, Rz: np.ndarray, Nz: np.ndarray,
                       PN: np.ndarray, Np: int) -> float:
    """Spectral radius of the unconstrained MPC law's closed loop ``Ad - Bd K_0`` (finite-horizon Riccati).

    The horizon's cost in flat coordinates: ``z_k' Qz z_k`` (k = 1 .. Np-1), ``PN`` at k = Np,
    ``2 z_k' Nz v_k + v_k' Rz v_k`` (k = 0 .. Np-1); the backward recursion gives the first move's
    gain K_0. >= 1: the horizon alone does not stabilize the chain, whatever the rows.
    """
    P = PN
    for _ in range(Np):
        K = np.linalg.solve(Rz + Bd.T @ P @ Bd, Bd.T @ P @ Ad + Nz.T)
        P_next = Qz + Ad.T @ P @ Ad - (Ad.T @ P @ Bd + Nz) @ K
        P = 0.5 * (P_next + P_next.T)
    return float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K)), initial=0.0))


def _tail_gain(Ad: np.ndarray, Bd: np.ndarray, P: np.ndarray, Rz: np.ndarray, Nz: np.ndarray) -> np.ndarray:
    """The LQR gain K (v = -K z) of the Riccati solution P."""
    return np.linalg.solve(Rz + Bd.T @ P @ Bd, Bd.T @ P @ Ad + Nz.T)


def tail_peak(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, starts: np.ndarray, v_half: np.ndarray) -> float:
    """Largest ``|v_i| / v_half_i`` along ``z_{k+1} = (Ad - Bd K) z_k`` from each column of ``starts``.

    Followed until every start decayed to ``_TAIL_DECAY`` of itself (at most ``_TAIL_MAX_STEPS``);
    inputs without a bound (inf) are not counted. inf when the tail law is not stable.
    """
    Acl = Ad - Bd @ K
    rad = float(np.max(np.abs(np.linalg.eigvals(Acl)), initial=0.0))
    if not math.isfinite(rad) or rad >= 1.0:
        return math.inf
    bounded = np.isfinite(v_half)
    if not bounded.any() or starts.size == 0:
        return 0.0
    Kb = K[bounded] / v_half[bounded, None]
    # about 3 time constants past the decay to _TAIL_DECAY: the peak of a stable tail lies before
    n = _TAIL_MAX_STEPS if rad == 0.0 else int(min(_TAIL_MAX_STEPS, 3 * math.log(_TAIL_DECAY) / math.log(rad) + 1))
    n = max(n, 1)
    z = np.array(starts, dtype=float, copy=True)
    z0 = np.max(np.abs(z), axis=0)
    peak = 0.0
    # in blocks: z_{k..k+b} from the block's first state with the stacked powers of Acl
    b = 64
    powers = [np.eye(Acl.shape[0])]
    for _ in range(b - 1):
        powers.append(Acl @ powers[-1])
    stacked = np.concatenate([Kb @ Pk for Pk in powers], axis=0)  # (b * n_bounded, nz)
    step_b = Acl @ powers[-1]
    for _ in range(0, n, b):
        peak = max(peak, float(np.max(np.abs(stacked @ z), initial=0.0)))
        z = step_b @ z
        if np.all(np.max(np.abs(z), axis=0) <= _TAIL_DECAY * z0):
            break
    return peak


def bounded_cost_to_go(Ad: np.ndarray, Bd: np.ndarray, Qz: np.ndarray, Rz: np.ndarray, Nz: np.ndarray,
                       rows: np.ndarray, weights: np.ndarray, v_half: np.ndarray,
                       starts: np.ndarray) -> tuple[np.ndarray, float]:
    """(P, rho) of ``terminal_cost="bounded_dare"`` (module docstring).

    Parameters
    ----------
    Ad, Bd : numpy.ndarray, shapes (nz, nz), (nz, nu)
        The chain over one sample.
    Qz, Rz, Nz : numpy.ndarray, shapes (nz, nz), (nu, nu), (nz, nu)
        The stage cost in flat coordinates [cost units].
    rows, weights : numpy.ndarray, shapes (m, nz), (m,)
        The soft rows in flat coordinates and their quadratic weight l2 / width^2 [cost / row unit^2].
    v_half : numpy.ndarray, shape (nu,)
        Half width of the v box [unit(v)] (inf: unbounded).
    starts : numpy.ndarray, shape (nz, m)
        Deviations one limit width beyond each soft row [flat units].

    Returns
    -------
    P : numpy.ndarray, shape (nz, nz)
        The Riccati solution with the input weight rho Rz.
    rho : float
        The input-weight factor (1 when no input is bounded or no soft row exists).
    """
    Qs = Qz + rows.T @ (weights[:, None] * rows)
    Qs = 0.5 * (Qs + Qs.T)
    if not np.any(np.isfinite(v_half)) or starts.size == 0:
        return dare_cost_to_go(Ad, Bd, Qs, Rz, Nz), 1.0

    P, rho, best = dare_cost_to_go(Ad, Bd, Qs, Rz, Nz), 1.0, math.inf
    for e in range(RHO_MAX_EXP + 1):  # the smallest factor that passes (module docstring)
        r = 10.0**e
        try:
            Pe = P if e == 0 else dare_cost_to_go(Ad, Bd, Qs, r * Rz, r * Nz)
        except ConfigurationError:
            if e == 0:
                raise
            break  # too ill-conditioned from here on: the last solvable factor
        peak = tail_peak(Ad, Bd, _tail_gain(Ad, Bd, Pe, r * Rz, r * Nz), starts, v_half)
        if peak > _STALL * best:
            break  # a larger factor no longer lowers the peak (the start itself needs that v): the last one
        P, rho, best = Pe, r, peak
        if peak <= 1.0:
            break
    return P, rho
