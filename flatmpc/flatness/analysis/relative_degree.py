"""Relative degrees and the decoupling matrix of a candidate output, decided on the box.

The chain is the derivation's own, :func:`flatmpc.flatness.chain.output_chain` (relative degrees
by value: input terms that cancel algebraically, ``zs + (mu/ms) zu`` with numbers for the
masses, count as absent), so that the analysis and ``derive_flatness`` agree on it. The
decoupling matrix ``dv/du`` is then evaluated at the Sobol samples of the box (parameters at
their defaults): its numerical rank with the columns scaled by the inputs' half-widths and the
rows normalized, the sample closest to singular, and the inputs whose column is zero at every
sample (they do not appear in the highest derivatives).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.flatness.analysis.box import box_ranges, half_widths, sobol_samples
from flatmpc.flatness.analysis.fields import numeric_rank
from flatmpc.flatness.chain import output_chain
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


def candidate_chain(
    system: FlatSystem,
    box: Mapping[str, tuple[float, float]] | None = None,
    *,
    n_samples: int = 64,
    seed: int = 0,
    rtol: float = 1e-9,
) -> CandidateChain:
    """The chain of ``system``'s flat output on the box (module docstring)."""
    nu = system.nu
    chain = output_chain(system, box, seed=seed, cancel_tol=rtol)  # as derive_flatness calls it
    ranges = box_ranges(system, box)
    rel = tuple(chain.relative_degrees)
    rows = iter(chain.v_expr[i] for i in range(chain.v_expr.numel()))
    v_rows = [next(rows) if r > 0 else ca.SX(0) for r in rel]
    v_expr = ca.vertcat(*v_rows)
    D = ca.jacobian(v_expr, system.u)
    dbar_names = tuple(chain.dbar_names)
    names = system.state_names + system.input_names + dbar_names
    W = sobol_samples(system, ranges, names, n_samples, seed)
    N = W.shape[1]
    w = ca.vertcat(system.x, system.u, chain.dbar)
    u_scale = half_widths(system, ranges, system.input_names)
    sub = ca.substitute(D, system.p, ca.DM(system.p_default)) if system.n_p else D
    Dv = np.asarray(ca.Function("decoupling", [w], [sub]).map(N)(W), dtype=float).reshape(nu, N, nu)
    ranks = np.zeros(N, dtype=int)
    margin = np.zeros(N)
    col_max = np.zeros(nu)
    for k in range(N):  # Dv: (row, sample, column)
        Dk = Dv[:, k, :] * u_scale[None, :]
        col_max = np.maximum(col_max, np.max(np.abs(Dk), axis=0) if Dk.size else 0.0)
        norms = np.linalg.norm(Dk, axis=1, keepdims=True)
        Dk = np.where(norms > 0, Dk / np.where(norms > 0, norms, 1.0), 0.0)
        r, s = numeric_rank(Dk, rtol)
        ranks[k] = r
        margin[k] = float(s[-1] / s[0]) if s.size and s[0] > 0 else 0.0
    worst = int(np.lexsort((margin, ranks))[0])
    ref = float(np.max(col_max)) if col_max.size else 0.0
    zero_cols = tuple(nm for nm, c in zip(system.input_names, col_max, strict=True) if not c > rtol * ref)
    return CandidateChain(
        relative_degrees=tuple(rel),
        v_expr=v_expr,
        decoupling=D,
        dbar_names=dbar_names,
        rank_min=int(ranks.min()),
        rank_max=int(ranks.max()),
        margin_min=float(margin.min()),
        worst_point={nm: float(W[j, worst]) for j, nm in enumerate(names)},
        zero_columns=zero_cols,
        singular_fraction=float(np.mean(ranks < nu)),
    )
