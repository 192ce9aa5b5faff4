"""Exact actuator rows for an input map that is a monotone function of one affine combination.

An input limit u_min <= u_j <= u_max becomes a QP row through the input map u = alpha(x, v, dbar),
linearized along the plan and re-linearized while the plan moves. Where alpha_j depends on (x, v,
dbar) only through one affine combination ell_j = c_j' (x, v, dbar) and is monotone in it,

    u_j = G_j(ell_j),   G_j monotone   =>   u_min_j <= u_j <= u_max_j  <=>  ell_lo_j <= ell_j <= ell_hi_j,

the limit is that affine row exactly, along any plan (the prediction is affine in V on a linear
state map). Such maps are common where an actuator's law is inverted: an equal-percentage valve,
s = 1 + ln(Q / Qmax) / ln(Rv), with the flow Q affine in the levels and the chain's input; a
resistor heater's voltage, V = sqrt(R P), with the power P affine in the temperatures and v. Their
tangent rows were wrong far from the plan (the valve's plans asked for flows it cannot give, the
inputs chattered between the limits) and undefined at the heater's V = 0.

Call contract
-------------
``monotone_rows(maps, p, u_min, u_max, x_lo, x_hi, Np, regular=None, seed=0) -> MonotoneRows | None``: the
structure, found by value. ``N_SAMPLES`` points with x uniform in the maps' box, u uniform inside
the limits and dbar drawn around zero, v = flat_input(x, u, dbar) (so that alpha is finite and within
its limits there); for each input the gradient of alpha_j over (x, v, dbar) must have one direction
at every sample (to :data:`DIRECTION_RTOL`, in each variable's share of ell) and its v_m component (the largest) one
sign. ell_j is scaled so that its v_m coefficient is 1 (ell_j in unit(v_m)). Its limits are found by
bisection along v_m from one sample: the largest interval around it on which alpha_j is finite and
within [u_min_j, u_max_j] and, with ``regular`` (the controller's singularity guard), regular (a side
without a boundary within 2^60 of the samples' spread: infinite). A limit where the decoupling vanishes (a
heater's V = sqrt(R P) at V = 0, a diode's P(V) at V = 0) is moved inward to where the guard takes the map
as regular, and :data:`SINGULAR_MARGIN` of the row's width further: a plan on the row is then applied as
planned, not replaced by the guard's fallback (nor by it on one side of rounding only).
None when an input lacks the structure, or the box is not finite, or too few samples are finite.

``MonotoneRows.function``: ``(X (nx, Np), V (nu, Np), D (n_dbar, Np), p) -> U (nu, Np), Jx (nu, nx Np),
Jv (nu, nu Np)`` with U the ell values (the layout of the rows' input-map linearization, which it
replaces), ``lo``, ``hi`` (nu,) the rows' limits on ell [unit(v_m)].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.flatness import FlatnessMaps

__all__ = ["DIRECTION_RTOL", "N_SAMPLES", "SINGULAR_MARGIN", "MonotoneRows", "Regular", "monotone_rows"]

Regular = Callable[[np.ndarray, np.ndarray, np.ndarray], bool]
"""``regular(x, u, dbar)``: whether the input map is regular there (the controller's singularity guard)."""

N_SAMPLES = 48
"""Sample points of the structure test."""

DIRECTION_RTOL = 1e-8
"""The gradient's direction at every sample equal to the first's to this: each variable's coefficient's change
times that variable's range over the samples, against the combination's range (units-free)."""

SINGULAR_MARGIN = 1e-6
"""A limit moved inward from the map's singular end is moved by this much more of the row's width: a plan on the
row is then regular beyond rounding (on the heater, V = 0.024 V where the guard's threshold is 1e-4 V)."""

_MIN_FINITE = 16
"""Fewest samples with a finite gradient for a verdict."""


@dataclass(frozen=True)
class MonotoneRows:
    """The affine row combinations and their limits (module docstring).

    Attributes
    ----------
    c_x, c_v, c_d : numpy.ndarray
        ell = c_x x + c_v v + c_d dbar, shapes (nu, nx), (nu, nu), (nu, n_dbar).
    lo, hi : numpy.ndarray
        (nu,) the rows' limits on ell [unit(v_m)]; -inf / inf where the limit has no boundary.
    increasing : tuple of bool
        Whether u_j grows with ell_j.
    function : casadi.Function
        The stages' ell and its (constant) Jacobians.
    """

    c_x: np.ndarray
    c_v: np.ndarray
    c_d: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    increasing: tuple[bool, ...]
    function: ca.Function

    def describe(self, input_names: tuple[str, ...], v_names: tuple[str, ...]) -> str:
        """One line per input: the row's combination and limits."""
        out = []
        for j, name in enumerate(input_names):
            unit = v_names[int(np.argmax(np.abs(self.c_v[j])))]
            way = "increasing" if self.increasing[j] else "decreasing"
            out.append(f"{name}: exact row {self.lo[j]:.6g} <= ell <= {self.hi[j]:.6g} (ell in the unit of {unit}, "
                       f"{name} {way} in it)")
        return "; ".join(out)


def _bound(phi: ca.Function, base: np.ndarray, j: int, m: int, lo: float, hi: float, step: float, sign: float,
           regular: Regular | None, nx: int, nu: int) -> float:
    """The farthest t (in the direction ``sign``) with u = phi(base + t e_m) finite, u_j within [lo, hi] and
    ``regular(x, u, dbar)`` there: doubling then bisection; +-inf when none within 2^60 steps."""
    def inside(t: float) -> bool:
        pt = base.copy()
        pt[m] += sign * t
        u = np.asarray(phi(pt), dtype=float).reshape(-1)
        if not (np.all(np.isfinite(u)) and lo <= u[j] <= hi):
            return False
        return regular is None or regular(pt[:nx], u, pt[nx + nu:])

    a, b = 0.0, step
    for _ in range(60):
        if not inside(b):
            break
        a, b = b, 2.0 * b
    else:
        return sign * np.inf
    for _ in range(200):
        mid = 0.5 * (a + b)
        if mid <= a or mid >= b:
            break
        if inside(mid):
            a = mid
        else:
            b = mid
    return sign * a


def monotone_rows(maps: FlatnessMaps, p: np.ndarray, u_min: np.ndarray, u_max: np.ndarray, x_lo: np.ndarray,
                  x_hi: np.ndarray, Np: int, regular: Regular | None = None, seed: int = 0) -> MonotoneRows | None:
    """The exact rows of the input limits, or None (module docstring)."""
    s = maps.system
    nx, nu, nd = s.nx, s.nu, maps.n_dbar
    if not (maps.input_map_explicit and np.all(np.isfinite(x_lo)) and np.all(np.isfinite(x_hi))):
        return None
    rng = np.random.default_rng(seed)
    x, v, d = ca.SX.sym("x", nx), ca.SX.sym("v", nu), ca.SX.sym("d", nd)
    w = ca.vertcat(x, v, d)
    alpha = maps.input_map(x, v, d, ca.DM(p))
    grad = ca.Function("grad", [w], [alpha, ca.jacobian(alpha, w)])
    phi = ca.Function("phi", [w], [alpha])  # the bounds' bisection: the map without its Jacobian
    u_lo = np.where(np.isfinite(u_min), u_min, -1.0)
    u_hi = np.where(np.isfinite(u_max), u_max, u_lo + 2.0)
    pts, grads = [], []
    for _ in range(N_SAMPLES):
        xs = x_lo + (x_hi - x_lo) * rng.uniform(0.02, 0.98, nx)
        us = u_lo + (u_hi - u_lo) * rng.uniform(0.05, 0.95, nu)
        ds = 0.1 * rng.standard_normal(nd)
        vs = np.asarray(maps.flat_input(xs, us, ds, p), dtype=float).reshape(-1)
        pt = np.concatenate([xs, vs, ds])
        a, g = (np.asarray(o, dtype=float) for o in grad(pt))
        if np.all(np.isfinite(a)) and np.all(np.isfinite(g)) and np.allclose(a.reshape(-1), us, rtol=1e-8,
                                                                              atol=1e-10 * (1 + np.abs(us)).max()):
            pts.append(pt)
            grads.append(g.reshape(nu, nx + nu + nd))
    if len(pts) < _MIN_FINITE:
        return None
    G = np.array(grads)  # (n, nu, nx + nu + nd)
    W = np.array(pts)
    spread = W.max(axis=0) - W.min(axis=0)  # each variable's range over the samples [its unit]
    C = np.zeros((nu, nx + nu + nd))
    lo, hi, inc = np.zeros(nu), np.zeros(nu), []
    for j in range(nu):
        gv = np.abs(G[0, j, nx:nx + nu])
        m = nx + int(np.argmax(gv))
        if gv.max() == 0.0 or np.any(G[:, j, m] == 0.0):
            return None
        r = G[:, j, :] / G[:, j, m][:, None]
        # unit-free: each variable's share of ell over the samples' ranges, against ell's range
        if np.max(np.abs(r - r[0]) * spread) > DIRECTION_RTOL * float(np.abs(r[0]) @ spread):
            return None
        sgn = np.sign(G[:, j, m])
        if np.any(sgn != sgn[0]):
            return None
        C[j] = r[0]
        ell = W @ r[0]
        step = max(1e-3 * float(np.max(ell) - np.min(ell)), 1e-9 * (1.0 + float(np.max(np.abs(ell)))))
        base = pts[0]
        lim = (phi, base, j, m, float(u_min[j]), float(u_max[j]), step)
        up, down = _bound(*lim, 1.0, None, nx, nu), _bound(*lim, -1.0, None, nx, nu)
        if regular is not None:  # a limit where the map is singular: inward, to where it is regular, and a margin
            width = up - down if np.isfinite(up - down) else float(np.max(ell) - np.min(ell))
            up_r, down_r = _bound(*lim, 1.0, regular, nx, nu), _bound(*lim, -1.0, regular, nx, nu)
            up = up_r - SINGULAR_MARGIN * width if up_r < up else up
            down = down_r + SINGULAR_MARGIN * width if down_r > down else down
        lo[j], hi[j] = ell[0] + down, ell[0] + up
        inc.append(bool(sgn[0] > 0))
    c_x, c_v, c_d = C[:, :nx], C[:, nx:nx + nu], C[:, nx + nu:]
    X = ca.MX.sym("X", nx, Np)
    V = ca.MX.sym("V", nu, Np)
    D = ca.MX.sym("D", nd, Np)
    P = ca.MX.sym("p", s.n_p)
    U = ca.mtimes(ca.DM(c_x), X) + ca.mtimes(ca.DM(c_v), V) + (ca.mtimes(ca.DM(c_d), D) if nd else 0)
    Jx = ca.MX(ca.repmat(ca.DM(c_x), 1, Np))
    Jv = ca.MX(ca.repmat(ca.DM(c_v), 1, Np))
    f = ca.Function("mpcdf_alpha_lin_map", [X, V, D, P], [U, Jx, Jv], ["X", "V", "D", "p"], ["U", "Jx", "Jv"])
    return MonotoneRows(c_x, c_v, c_d, lo, hi, tuple(inc), f)
