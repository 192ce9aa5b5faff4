"""The flat output of a linear system, or of a nonlinear system's linearization (Brunovsky form).

For ``x' = A x + B u`` (A: (n, n), B: (n, m)) the controllability indices ``kappa_i`` come from
Luenberger's selection: the columns ``b_1, ..., b_m, A b_1, ..., A b_m, A^2 b_1, ...`` are taken
in this order, each kept when it is independent of those kept before; once ``A^k b_i`` is
dependent, the higher powers of ``b_i`` are dropped too; ``kappa_i`` counts the kept columns of
input i. With the kept columns reordered input by input,
``C = [b_1, ..., A^(kappa_1 - 1) b_1, b_2, ..., A^(kappa_m - 1) b_m]`` is invertible and the flat
output is ``y_i = q_i x`` with ``q_i`` the row ``sigma_i = kappa_1 + ... + kappa_i`` of ``C^-1``:
its first ``kappa_i - 1`` derivatives are free of u, and the decoupling matrix is triangular with
a nonzero diagonal, so ``y_i`` has relative degree ``kappa_i`` and ``sum(kappa_i) == n``. Rows
with the same index are recombined into reduced row echelon form and each row is freed of the
pivot columns of the rows of higher index (still a flat output with the same indices, and the
simplest: ``q1, q2`` rather than two momenta).

The rank decisions are made in the box's scaled coordinates (state i divided by the box's
half-width), with each column normalized (which only rescales the rows of ``C^-1``). The rows
are then normalized for display: ``"max"`` (the largest |coefficient| is 1) or ``"first"``
(the first nonzero coefficient is 1); coefficients below ``rtol * n`` of the largest (in scaled
coordinates) are set to 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from flatmpc.flatness.analysis.fields import numeric_rank

__all__ = ["LinearFlatOutput", "Normalization", "brunovsky_output", "format_linear"]

Normalization = Literal["max", "first"]
NORMALIZATIONS: tuple[str, ...] = ("max", "first")


@dataclass(frozen=True, eq=False)
class LinearFlatOutput:
    """The Brunovsky analysis of ``(A, B)``.

    Attributes
    ----------
    A, B : numpy.ndarray
        Shapes (n, n), (n, m): the system's matrices (a nonlinear system's Jacobians at ``point``).
    point : dict of str to float
        The linearization point (states, inputs, disturbances); empty for a linear system.
    exact : bool
        True when the system is linear (A and B do not depend on x, u), so that the output is a flat
        output of the system itself, not only of its linearization.
    kalman_rank : int
        Rank of ``[B, AB, ..., A^(n-1) B]``.
    indices : tuple of int
        Controllability indices ``kappa_i``, in input order (0 for an input whose column depends on others).
    coefficients : numpy.ndarray or None
        Shape (m, n): the rows ``q_i`` after normalization (None when not controllable).
    normalization : {"max", "first"}
        How the rows are normalized (module docstring).
    text : tuple of str
        Each output as an expression in the state names, coefficients with 6 significant digits.
    exact_text : tuple of str
        The same with every digit (round-trips the coefficients; usable as ``--output``).
    flat_output : casadi.SX or None
        Shape (m, 1): ``q_i x`` in the system's state symbols, usable as ``flat_output=``.
    message : str
        Why there is no flat output (uncontrollable, dependent inputs), else empty.
    """

    A: np.ndarray
    B: np.ndarray
    point: dict[str, float]
    exact: bool
    kalman_rank: int
    indices: tuple[int, ...]
    coefficients: np.ndarray | None
    normalization: str
    text: tuple[str, ...]
    exact_text: tuple[str, ...]
    flat_output: ca.SX | None
    message: str

    @property
    def controllable(self) -> bool:
        """Kalman rank n."""
        return self.kalman_rank == self.A.shape[0]


def _fmt(c: float, digits: int | None) -> str:
    return repr(float(c)) if digits is None else f"{c:.{digits}g}"


def format_linear(coeffs: np.ndarray, names: Sequence[str], digits: int | None = 6) -> str:
    """``c_1*x_1 + c_2*x_2 ...`` (unit coefficients without the factor; None digits: exact repr)."""
    parts: list[str] = []
    for c, n in zip(coeffs, names, strict=True):
        if c == 0:
            continue
        mag = abs(float(c))
        term = n if mag == 1.0 else f"{_fmt(mag, digits)}*{n}"
        if not parts:
            parts.append(term if c > 0 else f"-{term}")
        else:
            parts.append(f"+ {term}" if c > 0 else f"- {term}")
    return " ".join(parts) if parts else "0"


def _unit(v: np.ndarray) -> np.ndarray:
    nv = float(np.linalg.norm(v))
    return v / nv if nv > 0 else v


def _rref(M: np.ndarray, rtol: float) -> np.ndarray:
    """The reduced row echelon form of ``M`` (full row rank), partial pivoting on the columns."""
    R = M.astype(float).copy()
    rows, cols = R.shape
    r = 0
    for c in range(cols):
        if r == rows:
            break
        piv = r + int(np.argmax(np.abs(R[r:, c])))
        if abs(R[piv, c]) <= rtol * cols * np.max(np.abs(M)):
            continue
        R[[r, piv]] = R[[piv, r]]
        R[r] /= R[r, c]
        for i in range(rows):
            if i != r:
                R[i] -= R[i, c] * R[r]
        r += 1
    return R


def _recombine(Q: np.ndarray, indices: Sequence[int], rtol: float) -> np.ndarray:
    """The simplest equivalent flat output: rows of equal index in reduced row echelon form, and
    each row free of the pivot columns of the rows of higher index.

    Both keep the output flat with the same indices: an invertible combination of outputs with
    the same index multiplies the decoupling matrix by an invertible block, and adding an output
    of higher index to one of lower index leaves the lower one's derivatives up to its index,
    hence its decoupling row, unchanged (the higher one's are free of u there). The result reads
    as positions where it can (``x1 + 0.75*s, x3`` rather than ``x1 + 0.75*s, x3 - 0.22*x1 - ...``).
    """
    Q = Q.copy()
    pivots: dict[int, int] = {}
    for k in sorted(set(indices), reverse=True):
        rows = [i for i, kk in enumerate(indices) if kk == k]
        for i in rows:  # free of the pivots of the higher-index rows, highest first
            for j, col in pivots.items():
                Q[i] -= Q[i, col] * Q[j]
        Q[rows] = _rref(Q[rows], rtol)
        scale = np.max(np.abs(Q[rows]))
        for i in rows:
            nz = np.flatnonzero(np.abs(Q[i]) > rtol * Q.shape[1] * scale)
            if nz.size:
                pivots[i] = int(nz[0])
    return Q


def brunovsky_output(
    A: np.ndarray,
    B: np.ndarray,
    state_symbols: ca.SX,
    state_names: Sequence[str],
    scale: np.ndarray,
    *,
    point: Mapping[str, float] | None = None,
    input_names: Sequence[str] | None = None,
    exact: bool = False,
    normalization: Normalization = "max",
    rtol: float = 1e-9,
) -> LinearFlatOutput:
    """The controllability indices and flat output of ``(A, B)`` (module docstring).

    Parameters
    ----------
    A, B : numpy.ndarray
        Shapes (n, n) and (n, m).
    state_symbols : casadi.SX
        Shape (n, 1): the states the output is written in.
    state_names : sequence of str
        Their names.
    scale : numpy.ndarray
        Shape (n,): the scale of each state (the box's half-width).
    input_names : sequence of str, optional
        The inputs' names, for the messages (default ``u0, u1, ...``).
    point, exact, normalization, rtol
        See :class:`LinearFlatOutput` and the module docstring.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    S = np.asarray(scale, dtype=float)
    As = A * S[None, :] / S[:, None]  # the matrices in scaled coordinates x = S xs
    Bs = B / S[:, None]
    kal = [Bs[:, i] for i in range(m)]
    for _ in range(1, n):
        kal.extend(_unit(As @ v) for v in kal[-m:])
    kalman_rank, _ = numeric_rank(np.column_stack([_unit(v) for v in kal]), rtol) if n else (0, None)

    kept: list[np.ndarray] = []
    cols: dict[int, list[np.ndarray]] = {i: [] for i in range(m)}
    active = [True] * m
    current = [_unit(Bs[:, i]) for i in range(m)]
    for _ in range(n):
        for i in range(m):
            if not active[i]:
                continue
            v = current[i]
            r, _ = numeric_rank(np.column_stack([*kept, v]), rtol)
            if np.linalg.norm(v) > 0 and r == len(kept) + 1:
                kept.append(v)
                cols[i].append(v)
                current[i] = _unit(As @ v)
            else:
                active[i] = False
        if not any(active) or len(kept) == n:
            break
    indices = tuple(len(cols[i]) for i in range(m))
    pt = dict(point or {})
    base = dict(A=A, B=B, point=pt, exact=bool(exact), kalman_rank=int(kalman_rank), indices=indices,
                normalization=normalization)
    if sum(indices) < n:
        msg = (f"the {'system' if exact else 'linearization'} is not controllable (Kalman rank {kalman_rank} < "
               f"n = {n}): no flat output with {m} components exists for it")
        return LinearFlatOutput(**base, coefficients=None, text=(), exact_text=(), flat_output=None, message=msg)
    if min(indices) == 0:
        names_u = list(input_names) if input_names is not None else [f"u{i}" for i in range(m)]
        dep = ", ".join(names_u[i] for i in range(m) if indices[i] == 0)
        msg = (f"the column(s) of B of input(s) {dep} depend on the others: the system is controllable with fewer "
               f"inputs, and a flat output with {m} independent components does not exist (drop or combine those "
               "inputs)")
        return LinearFlatOutput(**base, coefficients=None, text=(), exact_text=(), flat_output=None, message=msg)
    C = np.column_stack([v for i in range(m) for v in cols[i]])
    Cinv = np.linalg.inv(C)
    sigma = np.cumsum(indices) - 1
    Qs = _recombine(Cinv[sigma, :], indices, rtol)  # rows in scaled coordinates: y_i = Qs_i xs
    Q = Qs / S[None, :]  # in the user's coordinates: xs = x / S
    tiny = np.abs(Qs) <= rtol * n * np.max(np.abs(Qs), axis=1, keepdims=True)
    Q = np.where(tiny, 0.0, Q)
    for i in range(m):
        nz = np.flatnonzero(Q[i])
        ref = Q[i, nz[0]] if normalization == "first" else Q[i, nz[np.argmax(np.abs(Q[i, nz]))]]
        Q[i] = Q[i] / ref
    names = list(state_names)
    text = tuple(format_linear(Q[i], names, 6) for i in range(m))
    exact_text = tuple(format_linear(Q[i], names, None) for i in range(m))
    rows = []
    for i in range(m):
        nz = np.flatnonzero(Q[i])
        terms = [state_symbols[j] if Q[i, j] == 1.0 else float(Q[i, j]) * state_symbols[j] for j in nz]
        rows.append(sum(terms[1:], terms[0]))
    expr = ca.vertcat(*rows)
    return LinearFlatOutput(**base, coefficients=Q, text=text, exact_text=exact_text, flat_output=expr, message="")
