"""RK4's stability on a system's box: the substeps a sample needs, and where fewer diverge.

Call contract
-------------
RK4 with step h multiplies a mode of eigenvalue lambda of ``df/dx`` by
``R(h lambda) = 1 + z + z^2/2 + z^3/6 + z^4/24`` (z = h lambda) per step. A decaying mode
(Re lambda < 0) whose ``|R(z)| > 1`` grows instead: on the real axis beyond z = -2.785. Tanh
friction at rest is the common case (a 2 kg slider with 15 N over 1 mm/s: lambda = -7500 1/s;
at Ts = 2 ms and 4 substeps z = -3.75, ``|R| = 1.98``: rounding grows 200 times per sample, the
plant creeps in a limit cycle that is not physics, and two implementations of the same step
equal to rounding drift apart).

``stiff_mode(system, points, u, d, p) -> StiffMode`` is the decaying eigenvalue of ``df/dx`` with
the largest magnitude over ``points`` (n, nx) at the inputs ``u`` and disturbances ``d``;
``mode.fastest_growing(h) -> (lambda, x)`` the decaying eigenvalue RK4 with step h amplifies most (a lightly
damped oscillation grows beyond ``|h Im lambda|`` of about 2.83) and the state where it was found;
``stable_substeps(mode, Ts, base) -> int`` the fewest substeps, ``base`` doubled up to
:data:`MAX_SUBSTEPS`, at which RK4 keeps that mode decaying (``base`` itself when it does);
``box_points(system, extra)`` the points where the box is checked: its centre, each state at its
ends and at 0 (where friction is steepest) with the others at the centre, 32 fixed random points, and
``extra`` (a start, an operating point); ``box_mode(system, p, extra)`` both, at the inputs' range centre and
d = 0. ``accurate_substeps(mode, Ts, tol, cap)`` the fewest substeps (1, 2, 4, ... up to ``cap``) at which RK4
is stable there and its sample multiplies every mode found (growing ones too) by ``e^(lambda Ts)`` to a
relative ``tol``: a slow plant needs one RK4 step per sample where a stiff one needs many. One CasADi
Jacobian evaluated there (about a millisecond): at construction, never per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.system import FlatSystem

__all__ = ["MAX_SUBSTEPS", "StiffMode", "accurate_substeps", "box_mode", "box_points", "rk4_growth", "rk4_sample_error",
           "stable_substeps", "stiff_mode"]

MAX_SUBSTEPS = 256
"""The most substeps :func:`stable_substeps` gives (a mode stiffer than that is left to the caller's warning)."""
_N_RANDOM = 32


def rk4_growth(z: np.ndarray | complex) -> np.ndarray:
    """``|R(z)|``, RK4's growth factor per step of a mode with z = h lambda."""
    z = np.asarray(z, dtype=complex)
    return np.abs(1.0 + z + z**2 / 2.0 + z**3 / 6.0 + z**4 / 24.0)


def rk4_sample_error(lam: np.ndarray, Ts: float, n: int) -> float:
    """The largest relative error ``|R(lambda Ts / n)^n - e^(lambda Ts)| / |e^(lambda Ts)|`` of a sample Ts [s]
    in n RK4 steps over the eigenvalues ``lam`` [1/s] (0 without any)."""
    lam = np.asarray(lam, dtype=complex).reshape(-1)
    if lam.size == 0:
        return 0.0
    z = lam * (float(Ts) / n)
    exact = np.exp(lam * float(Ts))
    R = (1.0 + z + z**2 / 2.0 + z**3 / 6.0 + z**4 / 24.0) ** n
    return float(np.max(np.abs(R - exact) / np.maximum(np.abs(exact), 1e-300)))


@dataclass(frozen=True)
class StiffMode:
    """The decaying eigenvalue of ``df/dx`` with the largest magnitude over the points checked.

    Attributes
    ----------
    eigenvalues : numpy.ndarray
        Every decaying eigenvalue found (Re < 0) [1/s], at every point checked (complex, 1-D).
    largest : complex
        The one of largest magnitude [1/s] (0 when none decays).
    at : numpy.ndarray
        The state where it was found (nx,) [units of x].
    where : numpy.ndarray or None
        The state where each of ``eigenvalues`` was found (len(eigenvalues), nx) [units of x]; None: not kept.
    modes : numpy.ndarray or None
        Every eigenvalue found, growing and marginal ones too [1/s] (complex, 1-D); None: not kept (then
        :attr:`eigenvalues` stands for them).
    """

    eigenvalues: np.ndarray
    largest: complex
    at: np.ndarray
    where: np.ndarray | None = None
    modes: np.ndarray | None = None

    def growth(self, h: float) -> float:
        """The largest RK4 growth factor per step of length h [s] over the decaying modes."""
        return float(np.max(rk4_growth(h * self.eigenvalues), initial=0.0))

    def fastest_growing(self, h: float) -> tuple[complex, np.ndarray]:
        """The decaying eigenvalue [1/s] RK4 with step h [s] amplifies most, and the state where it was found.

        Not always :attr:`largest`: a lightly damped oscillation grows once ``|h Im lambda|`` passes about
        2.83, where a faster real mode of smaller ``|h lambda|`` than 2.785 still decays.
        """
        if self.eigenvalues.size == 0:
            return self.largest, self.at
        k = int(np.argmax(rk4_growth(h * self.eigenvalues)))
        at = self.where[k] if self.where is not None else self.at
        return complex(self.eigenvalues[k]), np.array(at, copy=True)


def box_points(system: FlatSystem, extra: list[np.ndarray] | tuple[np.ndarray, ...] = ()) -> np.ndarray:
    """The states where :func:`stiff_mode` looks (module docstring), shape (n, nx)."""
    lo = np.array([s.range[0] for s in system.states], dtype=float)
    hi = np.array([s.range[1] for s in system.states], dtype=float)
    centre = 0.5 * (lo + hi)
    pts = [centre]
    for i in range(system.nx):
        for value in (lo[i], hi[i], 0.0 if lo[i] < 0.0 < hi[i] else None):
            if value is not None:
                q = centre.copy()
                q[i] = value
                pts.append(q)
    pts.append(np.clip(np.zeros(system.nx), lo, hi))
    rng = np.random.default_rng(12345)  # fixed: the same points on every build
    pts.extend(lo + (hi - lo) * rng.random((_N_RANDOM, system.nx)))
    for x in extra:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape == (system.nx,) and np.all(np.isfinite(x)):
            pts.append(x)
    return np.array(pts)


def stiff_mode(system: FlatSystem, points: np.ndarray, u: np.ndarray, d: np.ndarray, p: np.ndarray) -> StiffMode:
    """The decaying eigenvalues of ``df/dx`` at ``points`` (n, nx) with u (nu,), d (nd,) and p held
    (module docstring); points where the Jacobian is not finite are skipped."""
    x, uu, dd, pp = (ca.SX.sym(n, k) for n, k in (("x", system.nx), ("u", system.nu), ("d", system.nd),
                                                   ("p", system.n_p)))
    f = system.f(x, uu, dd, pp)
    jac = ca.Function("stiffness_jac", [x, uu, dd, pp], [ca.jacobian(f, x)]).map(len(points))
    n = len(points)
    J = np.array(jac(points.T, np.tile(np.reshape(u, (-1, 1)), n), np.tile(np.reshape(d, (-1, 1)), n),
                     np.tile(np.reshape(p, (-1, 1)), n))).reshape(system.nx, n, system.nx)
    lams, where, every, best, at = [], [], [], 0j, points[0]
    for k in range(n):
        Jk = J[:, k, :]
        if not np.all(np.isfinite(Jk)):
            continue
        ev = np.linalg.eigvals(Jk)
        every.append(ev)
        ev = ev[ev.real < 0.0]
        if ev.size:
            lams.append(ev)
            where.append(np.tile(points[k], (ev.size, 1)))
            j = int(np.argmax(np.abs(ev)))
            if abs(ev[j]) > abs(best):
                best, at = complex(ev[j]), points[k]
    modes = np.concatenate(every) if every else np.zeros(0, dtype=complex)
    if not lams:
        return StiffMode(np.zeros(0, dtype=complex), best, np.array(at, copy=True), np.zeros((0, system.nx)), modes)
    return StiffMode(np.concatenate(lams), best, np.array(at, copy=True), np.concatenate(where), modes)


def box_mode(system: FlatSystem, p: np.ndarray, extra: list[np.ndarray] | tuple[np.ndarray, ...] = ()) -> StiffMode:
    """:func:`stiff_mode` over :func:`box_points` (with ``extra``), the inputs at their ranges' centre and the
    disturbances at 0: the check the controllers' samples and the simulator make."""
    u = np.array([0.5 * (s.range[0] + s.range[1]) for s in system.inputs], dtype=float)
    return stiff_mode(system, box_points(system, extra), u, np.zeros(system.nd), np.asarray(p, dtype=float))


def stable_substeps(mode: StiffMode, Ts: float, base: int) -> int:
    """The fewest RK4 substeps of a sample Ts [s], ``base`` doubled, keeping every decaying mode decaying
    (``|R(Ts/n lambda)| <= 1``), at most :data:`MAX_SUBSTEPS` (``base`` when it already does)."""
    n = int(base)
    while n < MAX_SUBSTEPS and mode.growth(Ts / n) > 1.0 + 1e-9:
        n *= 2
    return min(n, max(int(base), MAX_SUBSTEPS))


def accurate_substeps(mode: StiffMode, Ts: float, tol: float, cap: int) -> int:
    """The fewest substeps n in 1, 2, 4, ... (at most ``cap``) at which RK4 keeps every decaying mode decaying
    and :func:`rk4_sample_error` of every mode (:attr:`StiffMode.modes`) is at most ``tol``; ``cap`` when none
    below it is."""
    lam = mode.modes if mode.modes is not None else mode.eigenvalues
    n = 1
    while n < cap:
        if mode.growth(Ts / n) <= 1.0 + 1e-9 and rk4_sample_error(lam, Ts, n) <= tol:
            return n
        n *= 2
    return int(cap)
