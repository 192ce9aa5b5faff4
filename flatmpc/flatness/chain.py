"""The flat output's derivatives along the dynamics, with relative degrees decided by value.

Call contract
-------------
``output_chain(system, box=None, *, n_points=256, seed=0, cancel_tol=1e-9) -> OutputChain``

Each output ``y_i`` is differentiated along ``x' = f(x, u, d, p)``: the time derivative of
``e(x, dbar, p)`` is ``de/dx f + sum_j de/d(d^(j)) d^(j+1)``, the derivatives ``d^(j)`` of the
disturbance being SX symbols named ``<d>_d<j>``. The relative degree ``r_i`` is the first order
whose derivative depends on u **by value**: the input coefficient

    c = d(y_i^(k))/du = d(y_i^(k-1))/dx  df/du

is evaluated at scrambled Sobol points of the box (states, inputs, dbar; parameters at their
defaults) and compared with the size of the terms it sums, ``|d(y_i^(k-1))/dx| |df/du|``. When
``|c| <= cancel_tol`` times that size at every point, the input terms cancel algebraically (a
momentum output, a combination of states of a MIMO mechanism) even though u still appears in the
expression; the chain then continues with ``y_i^(k)`` at a fixed u (the box's centre), after
checking at the same points that this changes no value. Input columns that cancel in the highest
derivative are removed from it the same way, so the decoupling matrix has exact zeros there.
States whose coefficient cancels the same way (a motor current whose torque acts on two bodies
and cancels in their momentum) are removed from each derivative before the input test, with the
sizes of the terms of ``d/dx (d y_i^(k-1)/dt)`` as the reference.

The search stops at order nx (``relative_degrees[i] == -1`` when u never appears). The dbar
stack ``d, d', ..., d^(m)`` has m the highest order appearing in the chain or in v.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.flatness.sampling import box_ranges, numerically_zero, sobol_points
from flatmpc.system import FlatSystem

__all__ = ["OutputChain", "output_chain"]


def _col(syms: list[ca.SX]) -> ca.SX:
    return ca.vertcat(*syms) if syms else ca.SX(0, 1)


@dataclass(frozen=True, eq=False)
class OutputChain:
    """The derivative chains of the outputs and their highest derivatives.

    Attributes
    ----------
    relative_degrees : tuple of int
        r_i per output; -1 where u does not appear within nx derivatives.
    chains : tuple of tuple of casadi.SX
        Per output, ``y_i, y_i', ..., y_i^(r_i - 1)`` as u-free expressions of (x, dbar, p) (all
        nx + 1 derivatives computed when r_i == -1).
    v_expr : casadi.SX
        ``y_i^(r_i)`` of the outputs with r_i > 0, shape (number of those outputs, 1).
    decoupling : casadi.SX
        ``d v_expr / du``.
    dbar : casadi.SX
        The disturbance and its derivatives that appear, derivative-major, shape (n_dbar, 1).
    dbar_names : tuple of str
        Their names (``zr, zr_d1, ...``).
    n_dbar_orders : int
        m + 1 (0 without disturbances).
    cancellations : tuple of (str, int, tuple of str)
        Where terms cancel by value: output name, derivative order, the states and inputs whose
        coefficients vanish there although they appear in the expression.
    """

    relative_degrees: tuple[int, ...]
    chains: tuple[tuple[ca.SX, ...], ...]
    v_expr: ca.SX
    decoupling: ca.SX
    dbar: ca.SX
    dbar_names: tuple[str, ...]
    n_dbar_orders: int
    cancellations: tuple[tuple[str, int, tuple[str, ...]], ...]


class _Differentiator:
    """Time derivatives along ``x' = f`` with lazily created disturbance-derivative symbols."""

    def __init__(self, system: FlatSystem) -> None:
        self.system = system
        self.orders: list[ca.SX] = [system.d] if system.nd else []

    def order(self, j: int) -> ca.SX:
        """The symbols of d^(j), shape (nd, 1), created on first use."""
        while len(self.orders) <= j:
            k = len(self.orders)
            self.orders.append(_col([ca.SX.sym(f"{n}_d{k}") for n in self.system.disturbance_names]))
        return self.orders[j]

    def names(self) -> tuple[str, ...]:
        return tuple(
            (n if j == 0 else f"{n}_d{j}") for j in range(len(self.orders)) for n in self.system.disturbance_names
        )

    def ddt(self, e: ca.SX) -> ca.SX:
        """d/dt e(x, dbar, p) along the dynamics (may depend on u)."""
        out = ca.jtimes(e, self.system.x, self.system.f_expr)
        for j in range(len(self.orders)):
            if ca.depends_on(e, self.orders[j]):
                out = out + ca.jtimes(e, self.orders[j], self.order(j + 1))
        return ca.simplify(out)


class _Sampler:
    """Sobol points of (x, u, dbar) for the value tests, grown as derivative symbols appear."""

    def __init__(self, system: FlatSystem, diff: _Differentiator, box: Mapping | None, n: int, seed: int) -> None:
        self.system, self.diff, self.box, self.n, self.seed = system, diff, box, n, seed
        self._names: tuple[str, ...] = ()
        self._points = np.zeros((0, n))

    def arguments(self) -> tuple[ca.SX, np.ndarray]:
        """The symbols w = (x, u, dbar so far, p) and their sample values, shape (len(w), n)."""
        s = self.system
        dnames = self.diff.names()
        names = s.state_names + s.input_names + dnames
        if names != self._names:
            known = set(names) | set(s.disturbance_names)
            ranges = box_ranges(s, dnames, {k: v for k, v in (self.box or {}).items() if k in known})
            self._names = names
            self._points = sobol_points(names, ranges, self.n, self.seed)
        w = ca.vertcat(s.x, s.u, *self.diff.orders, s.p)
        P = np.tile(s.p_default[:, None], (1, self.n))
        return w, np.vstack([self._points, P])

    def centre(self, names: tuple[str, ...]) -> ca.DM:
        """The box's centre in the named states or inputs."""
        known = set(names)
        ranges = box_ranges(self.system, (), {k: v for k, v in (self.box or {}).items() if k in known})
        return ca.DM([0.5 * (ranges[n][0] + ranges[n][1]) for n in names])

    def evaluate(self, *exprs: ca.SX) -> list[np.ndarray]:
        """Each expression at every point, as arrays of shape (numel, n)."""
        w, W = self.arguments()
        fun = ca.Function("chain_values", [w], [ca.vec(e) for e in exprs])
        out = fun.map(self.n)(W)
        out = out if isinstance(out, tuple) else (out,)
        return [np.asarray(o, dtype=float) for o in out]


def _term_scale(prev: ca.SX, w: ca.SX, system: FlatSystem, diff: _Differentiator) -> ca.SX:
    """Size of the terms whose sum is ``d/dw (d prev / dt)``, shape (1, numel(w)).

    ``d prev/dt = dprev/dx f + sum_j dprev/dd_j d_(j+1)``, so its derivative with respect to w sums
    ``dprev/dx df/dw``, ``f' d2prev/dxdw`` and ``d_(j+1)' d2prev/dd_j dw``; the absolute values of
    those products, summed, are what a cancellation is measured against.
    """
    x, f = system.x, system.f_expr
    gx = ca.jacobian(prev, x)
    scale = ca.mtimes(ca.fabs(gx), ca.fabs(ca.jacobian(f, w)))
    scale += ca.mtimes(ca.fabs(f).T, ca.fabs(ca.jacobian(gx.T, w)))
    for j in range(len(diff.orders) - 1):
        if ca.depends_on(prev, diff.orders[j]):
            gd = ca.jacobian(prev, diff.orders[j])
            scale += ca.mtimes(ca.fabs(diff.orders[j + 1]).T, ca.fabs(ca.jacobian(gd.T, w)))
    return scale


def _vanishing(
    e: ca.SX, prev: ca.SX, w: ca.SX, system: FlatSystem, diff: _Differentiator, sampler: _Sampler, rtol: float
) -> tuple[list[int], list[int]]:
    """Entries of w on which ``e = d(prev)/dt`` depends symbolically, split into (present, vanishing by value)."""
    structural = [j for j in range(w.numel()) if ca.depends_on(e, w[j])]
    if not structural:
        return [], []
    J = ca.jacobian(e, w)
    Jv, Sv = sampler.evaluate(J, _term_scale(prev, w, system, diff))
    present, vanishing = [], []
    for j in structural:
        (vanishing if numerically_zero(Jv[j], Sv[j], rtol) else present).append(j)
    return present, vanishing


def _fix(e: ca.SX, w: ca.SX, cols: list[int], values: ca.DM, system: FlatSystem, sampler: _Sampler,
         rtol: float) -> ca.SX | None:
    """``e`` with the entries ``cols`` of w fixed at ``values``, if that changes no sampled value."""
    if not cols:
        return e
    w_fix = ca.vertcat(*[(values[j] if j in cols else w[j]) for j in range(w.numel())])
    e_fix = ca.simplify(ca.substitute(e, w, w_fix))
    terms = ca.mtimes(ca.fabs(ca.jacobian(e, system.x)), ca.fabs(system.f_expr)) + ca.fabs(e)
    d, s = sampler.evaluate(e - e_fix, terms)
    return e_fix if numerically_zero(d, s + 1e-300, 1e3 * rtol) else None


def _clean(
    e: ca.SX, prev: ca.SX, w: ca.SX, values: ca.DM, system: FlatSystem, diff: _Differentiator, sampler: _Sampler,
    rtol: float,
) -> tuple[ca.SX, list[int], list[int]]:
    """``e`` without the entries of w it depends on only symbolically: (e, present, removed)."""
    present, vanishing = _vanishing(e, prev, w, system, diff, sampler, rtol)
    if not vanishing:
        return e, present, []
    e_fixed = _fix(e, w, vanishing, values, system, sampler, rtol)
    if e_fixed is None:  # the fixed expression differs somewhere: keep them
        return e, sorted(present + vanishing), []
    return e_fixed, present, vanishing


def output_chain(
    system: FlatSystem,
    box: Mapping[str, tuple[float, float]] | None = None,
    *,
    n_points: int = 256,
    seed: int = 0,
    cancel_tol: float = 1e-9,
) -> OutputChain:
    """The outputs' derivative chains, relative degrees by value (module docstring).

    Parameters
    ----------
    system : FlatSystem
        The system and its candidate flat output.
    box : mapping of name to (low, high), optional
        Where the value tests sample (as :func:`~flatmpc.flatness.derive_flatness`'s box).
    n_points : int
        Sobol points of the value tests.
    seed : int
        Seed of the scrambling.
    cancel_tol : float
        Relative size below which an input coefficient counts as cancelled.
    """
    diff = _Differentiator(system)
    sampler = _Sampler(system, diff, box, int(n_points), int(seed))
    chains: list[tuple[ca.SX, ...]] = []
    v_list: list[ca.SX] = []
    rel: list[int] = []
    cancellations: list[tuple[str, int, tuple[str, ...]]] = []
    x_centre, u_centre = sampler.centre(system.state_names), sampler.centre(system.input_names)
    for i, name in enumerate(system.output_names):
        chain = [ca.simplify(system.y_expr[i])]
        r = -1
        for k in range(1, system.nx + 1):
            e = diff.ddt(chain[-1])
            e, _, gone = _clean(e, chain[-1], system.x, x_centre, system, diff, sampler, cancel_tol)
            e_fixed, present, cancelled = _clean(e, chain[-1], system.u, u_centre, system, diff, sampler, cancel_tol)
            names = tuple(system.state_names[j] for j in gone) + tuple(system.input_names[j] for j in cancelled)
            if names:
                cancellations.append((name, k, names))
            if present:
                r = k
                v_list.append(e_fixed)
                break
            chain.append(e_fixed)
        rel.append(r)
        chains.append(tuple(chain))

    v_expr = _col(v_list)
    z_all = ca.vertcat(*[e for c in chains for e in c]) if chains else ca.SX(0, 1)
    m = 0
    for j in range(len(diff.orders)):
        if ca.depends_on(ca.vertcat(z_all, v_expr), diff.orders[j]):
            m = j
    n_orders = m + 1 if system.nd else 0
    dbar = ca.vertcat(*diff.orders[:n_orders]) if n_orders else ca.SX(0, 1)
    dbar_names = tuple(
        (n if j == 0 else f"{n}_d{j}") for j in range(n_orders) for n in system.disturbance_names
    )
    return OutputChain(
        relative_degrees=tuple(rel),
        chains=tuple(chains),
        v_expr=v_expr,
        decoupling=ca.jacobian(v_expr, system.u),
        dbar=dbar,
        dbar_names=dbar_names,
        n_dbar_orders=n_orders,
        cancellations=tuple(cancellations),
    )
