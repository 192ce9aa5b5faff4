"""Fallback laws of MPC-DF that stay stabilizing when its QP or its input map cannot be used.

Call contract
-------------
``fallback_laws(system, maps, Q, R, Ts, S, Ad, Bd, x_eq, p, u_lo, u_hi) -> FallbackLaws`` is computed
once in the controller's constructor (scipy's Riccati solver there, never per step). Per step,
only where the normal path failed:

=====================  ============  =========================================================
call                   returns       law
=====================  ============  =========================================================
``laws.flat_v(z, z_ref, v_ref, v_lo, v_hi, out)``
                       (nu,) [v]     ``v = v_ref - K_z (z - z_ref)``, clipped to the v bounds:
                                     the LQR of the flat chain (Ad, Bd) with the stage weight
                                     ``S' Q S`` on z and R on v. Used when the QP failed and
                                     there is no previous plan to shift.
``laws.physical_u(x, out)``
                       bool          ``u = u_eq - K_x (x - x_eq)`` into ``out``: the LQR of the
                                     plant linearized at the operating point (x_eq, u_eq) and
                                     discretized with a zero-order hold, with Bryson's weights
                                     (1 / half-width^2 of each state's range and of each
                                     input's limits, else its range). Used where the input
                                     map is singular (the decoupling vanishes, e.g. a coil at
                                     zero current), where ``u = input_map(x, v)`` does not exist
                                     and holding the last input would not move the state.
                                     False (``out`` untouched) when the linearization has no
                                     stabilizing LQR.
=====================  ============  =========================================================

Shapes: z, z_ref (nz,), v_ref (nu,), x (nx,), u (nu,). The applied u is clipped to the input
limits afterwards by the controller's input guard, as every other u.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.system import FlatSystem

__all__ = ["FallbackLaws", "fallback_laws"]


@dataclass(frozen=True, eq=False)
class FallbackLaws:
    """The two stabilizing fallback laws of one MPC-DF controller (module docstring).

    Attributes
    ----------
    K_z : numpy.ndarray or None, shape (nu, nz)
        Flat-chain LQR gain [unit(v) per unit(z)]; None when the Riccati equation has no solution.
    K_x : numpy.ndarray or None, shape (nu, nx)
        Plant LQR gain at the operating point [unit(u) per unit(x)]; None when it has none.
    x_eq, u_eq : numpy.ndarray
        The operating point of the plant law (nx,), (nu,).
    """

    K_z: np.ndarray | None
    K_x: np.ndarray | None
    x_eq: np.ndarray
    u_eq: np.ndarray

    def flat_v(self, z: np.ndarray, z_ref: np.ndarray, v_ref: np.ndarray, v_lo: np.ndarray, v_hi: np.ndarray,
               out: np.ndarray) -> bool:
        """``out = clip(v_ref - K_z (z - z_ref), v_lo, v_hi)``; False when there is no flat law or z is not finite."""
        if self.K_z is None or not np.all(np.isfinite(z)):
            return False
        np.clip(v_ref - self.K_z @ (z - z_ref), v_lo, v_hi, out=out)
        return bool(np.all(np.isfinite(out)))

    def physical_u(self, x: np.ndarray, out: np.ndarray) -> bool:
        """``out = u_eq - K_x (x - x_eq)``; False (out untouched) when there is no plant law or x is not finite."""
        if self.K_x is None or not np.all(np.isfinite(x)):
            return False
        u = self.u_eq - self.K_x @ (x - self.x_eq)
        if not np.all(np.isfinite(u)):
            return False
        out[:] = u
        return True


def _lqr_gain(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray | None:
    """The discrete LQR gain of (Ad, Bd, Q, R), Q regularized to be positive definite; None if none exists."""
    from flatmpc.controllers.baselines import dlqr

    n = Ad.shape[0]
    Qs = 0.5 * (Q + Q.T)
    Qs = Qs + (1e-9 * max(float(np.trace(Qs)) / n, 1e-12)) * np.eye(n)  # detectability of every state
    try:
        K, _ = dlqr(Ad, Bd, Qs, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(K)) or np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))) >= 1.0:
        return None
    return K


def _bryson(signals: object, lo: np.ndarray | None = None, hi: np.ndarray | None = None) -> np.ndarray:
    """1 / half-width^2 per signal: of [lo, hi] where both are finite, else of its verification range."""
    out = []
    for i, sig in enumerate(signals):  # type: ignore[arg-type]
        a, b = sig.range
        if lo is not None and hi is not None and np.isfinite(lo[i]) and np.isfinite(hi[i]):
            a, b = lo[i], hi[i]
        half = 0.5 * (float(b) - float(a))
        out.append(1.0 / half**2 if np.isfinite(half) and half > 0 else 1.0)
    return np.array(out)


def fallback_laws(system: FlatSystem, maps: FlatnessMaps, Q: np.ndarray, R: np.ndarray, Ts: float, S: np.ndarray,
                  Ad: np.ndarray, Bd: np.ndarray, x_eq: np.ndarray, p: np.ndarray, u_lo: np.ndarray | None = None,
                  u_hi: np.ndarray | None = None) -> FallbackLaws:
    """Both fallback laws of a controller (module docstring).

    Parameters
    ----------
    system, maps
        The plant model and its flatness maps.
    Q, R : numpy.ndarray
        The controller's state (nx, nx) and v (nu, nu) weights (the flat law's).
    Ts : float
        Sample time [s].
    S : numpy.ndarray, shape (nx, nz)
        ``dx/dz`` of the state map at the operating point.
    Ad, Bd : numpy.ndarray
        The flat chain over one sample (the controller's prediction model).
    x_eq : numpy.ndarray, shape (nx,)
        The operating point: the reference's state at t = 0, else the state at the flat origin.
    p : numpy.ndarray
        Parameters.
    u_lo, u_hi : numpy.ndarray, optional
        The input limits (nu,) [unit(u)]: the plant law's input weights.
    """
    from flatmpc.controllers.baselines import discretize, linearize

    nu = system.nu
    K_z = None
    if np.all(np.isfinite(S)):
        K_z = _lqr_gain(np.asarray(Ad, dtype=float), np.asarray(Bd, dtype=float), S.T @ Q @ S, R)
    x_eq = np.asarray(x_eq, dtype=float).copy()
    u_eq = np.zeros(nu)
    K_x = None
    try:
        u0 = np.asarray(maps.input_map(x_eq, np.zeros(nu), np.zeros(maps.n_dbar), p), dtype=float).reshape(nu)
    except RuntimeError:  # the map's own NaN guard, or an evaluation error: no plant law at this point
        u0 = np.full(nu, np.nan)
    if np.all(np.isfinite(u0)) and np.all(np.isfinite(x_eq)):
        u_eq = u0
        A, B, _ = linearize(system, p, x_eq, u_eq)
        if np.all(np.isfinite(A)) and np.all(np.isfinite(B)):
            Adx, Bdx = discretize(A, B, Ts)
            K_x = _lqr_gain(Adx, Bdx, np.diag(_bryson(system.states)),
                              np.diag(_bryson(system.inputs, u_lo, u_hi)))
    return FallbackLaws(K_z, K_x, x_eq, u_eq)
