"""Relative degrees and the decoupling matrix of a candidate output, decided on the box.

Each output ``y_i(x, d, p)`` is differentiated along the dynamics (``d/dt e = de/dx f +
sum_j de/d(d^(j)) d^(j+1)``, the disturbance derivatives ``<d>_d<k>`` as new symbols, the
parameters at their defaults). The relative degree ``r_i`` is the first order whose derivative
depends on u numerically: ``max |d y_i^(k)/du| * (half-width of u)`` over the samples above
``rtol`` times ``max |y_i^(k)|``; input terms that cancel algebraically (``zs + (mu/ms) zu`` with
numbers for the masses) thus count as absent, and are removed (u set to the box's centre) before
differentiating further. The search stops at order n.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.flatness.analysis.box import half_widths, nominal, sobol_samples
from flatmpc.flatness.analysis.fields import numeric_rank
from flatmpc.system import FlatSystem

__all__ = ["CandidateChain", "candidate_chain"]


@dataclass(frozen=True, eq=False)
class CandidateChain:
    """The output chain of a candidate output, decided at the samples.

    Attributes
    ----------
    relative_degrees : tuple of int
        Per output; -1 where the input never appears within n derivatives.
    v_expr : casadi.SX
        Shape (ny, 1): ``y_i^(r_i)`` (rows of outputs without a relative degree are 0).
    decoupling : casadi.SX
        Shape (ny, nu): ``d v / du``.
    dbar_names : tuple of str
        The disturbance derivatives that appear (``zr``, ``zr_d1``, ...).
    rank_min, rank_max : int
        Numerical rank of the decoupling matrix over the samples (columns scaled by the inputs'
        half-widths, rows normalized).
    margin_min : float
        Smallest ``s_min / s_max`` of the decoupling matrix over the samples.
    worst_point : dict of str to float
        The sample with the smallest rank, then the smallest margin.
    zero_columns : tuple of str
        Inputs whose column of the decoupling matrix is zero at every sample.
    singular_fraction : float
        Share of the samples where the decoupling matrix has rank < nu.
    """

    relative_degrees: tuple[int, ...]
    v_expr: ca.SX
    decoupling: ca.SX
    dbar_names: tuple[str, ...]
    rank_min: int
    rank_max: int
    margin_min: float
    worst_point: dict[str, float]
    zero_columns: tuple[str, ...]
    singular_fraction: float


class _Differentiator:
    """Time derivatives along ``x' = f`` with the disturbance derivatives created on first use."""

    def __init__(self, system: FlatSystem, f: ca.SX) -> None:
        self.system = system
        self.f = f
        self.orders: list[ca.SX] = [system.d] if system.nd else []

    def order(self, j: int) -> ca.SX:
        while len(self.orders) <= j:
            k = len(self.orders)
            self.orders.append(ca.vertcat(*[ca.SX.sym(f"{n}_d{k}") for n in self.system.disturbance_names]))
        return self.orders[j]

    def ddt(self, e: ca.SX) -> ca.SX:
        out = ca.jtimes(e, self.system.x, self.f)
        for j in range(len(self.orders)):
            if ca.depends_on(e, self.orders[j]):
                out = out + ca.jtimes(e, self.orders[j], self.order(j + 1))
        return ca.simplify(out)

    def dbar(self) -> tuple[ca.SX, tuple[str, ...]]:
        if not self.orders:
            return ca.SX(0, 1), ()
        names = tuple(n if j == 0 else f"{n}_d{j}" for j in range(len(self.orders))
                      for n in self.system.disturbance_names)
        return ca.vertcat(*self.orders), names


def candidate_chain(
    system: FlatSystem,
    ranges: Mapping[str, tuple[float, float]],
    *,
    n_samples: int = 64,
    seed: int = 0,
    rtol: float = 1e-9,
) -> CandidateChain:
    """The chain of ``system``'s flat output on the box ``ranges`` (module docstring)."""
    n, nu = system.nx, system.nu
    sub = (lambda e: ca.substitute(e, system.p, ca.DM(system.p_default))) if system.n_p else (lambda e: e)
    f = sub(system.f_expr)
    diff = _Differentiator(system, f)
    diff.order(n + 1)  # every derivative order the chain can use, so that the samples are drawn once
    dbar, dbar_names = diff.dbar()
    names = system.state_names + system.input_names + dbar_names
    W = sobol_samples(system, ranges, names, n_samples, seed)
    N = W.shape[1]
    w = ca.vertcat(system.x, system.u, dbar)
    u_scale = half_widths(system, ranges, system.input_names)
    u_nom = nominal(system, ranges, system.input_names)

    def evaluate(exprs: list[ca.SX]) -> list[np.ndarray]:
        out = ca.Function("chain_eval", [w], exprs).map(N)(W)
        out = out if isinstance(out, tuple) else (out,)
        return [np.asarray(o, dtype=float) for o in out]

    rel: list[int] = []
    v_rows: list[ca.SX] = []
    for i in range(nu):
        e = ca.simplify(sub(system.y_expr[i]))
        r = -1
        for k in range(1, n + 1):
            e = diff.ddt(e)
            if ca.depends_on(e, system.u):
                J = ca.jacobian(e, system.u)
                val, jac = evaluate([e, J])
                term = float(np.max(np.abs(jac.reshape(nu, N).T * u_scale))) if jac.size else 0.0
                size = float(np.max(np.abs(val))) if val.size else 0.0
                if np.isfinite(term) and term > rtol * max(size, term * rtol, np.finfo(float).tiny):
                    r = k
                    break
                e = ca.simplify(ca.substitute(e, system.u, ca.DM(u_nom)))
        rel.append(r)
        v_rows.append(e if r > 0 else ca.SX(0))
    v_expr = ca.vertcat(*v_rows)
    D = ca.jacobian(v_expr, system.u)
    Dv = evaluate([D])[0].reshape(nu, N, nu) if nu else np.zeros((0, N, 0))  # (row, sample, column)
    ranks = np.zeros(N, dtype=int)
    margin = np.zeros(N)
    col_max = np.zeros(nu)
    for k in range(N):
        Dk = Dv[:, k, :] * u_scale[None, :]
        col_max = np.maximum(col_max, np.max(np.abs(Dk), axis=0) if Dk.size else 0.0)
        norms = np.linalg.norm(Dk, axis=1, keepdims=True)
        Dk = np.where(norms > 0, Dk / np.where(norms > 0, norms, 1.0), 0.0)
        r, s = numeric_rank(Dk, rtol)
        ranks[k] = r
        margin[k] = float(s[-1] / s[0]) if s.size and s[0] > 0 else 0.0
    worst = int(np.lexsort((margin, ranks))[0])
    used = ca.vertcat(v_expr, ca.vec(D))
    shown = [j for j, nm in enumerate(names) if j < n + nu or ca.depends_on(used, w[j])]
    dbar_used = tuple(names[j] for j in shown if j >= n + nu)
    ref = float(np.max(col_max)) if col_max.size else 0.0
    zero_cols = tuple(nm for nm, c in zip(system.input_names, col_max, strict=True) if not c > rtol * ref)
    return CandidateChain(
        relative_degrees=tuple(rel),
        v_expr=v_expr,
        decoupling=D,
        dbar_names=dbar_used,
        rank_min=int(ranks.min()),
        rank_max=int(ranks.max()),
        margin_min=float(margin.min()),
        worst_point={names[j]: float(W[j, worst]) for j in shown},
        zero_columns=zero_cols,
        singular_fraction=float(np.mean(ranks < nu)),
    )
