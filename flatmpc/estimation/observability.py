"""Which entries of the estimate the sensors do not observe: the linearized augmented model's unobservable subspace.

Call contract
-------------
``unobservable_directions(model, p, points) -> list[dict[str, float]]``: ``model`` an
:class:`~flatmpc.estimation.model.AugmentedModel`, ``p`` (np,) its parameters, ``points`` a sequence of
``(s (ns,), w (nw,))`` at which F and H are linearized. Where at every point the observable subspace of
``(A, C) = (dF/ds, dH/ds)`` (spanned by C' and its images under A' up to ns - 1 times, in the coordinates where
every entry is scaled by its prior standard deviation and every sensor by its noise, the ranks decided by the
singular values above :data:`RANK_TOL` of the largest) leaves some direction out: the directions it leaves at the
last point (a direction that turns with the state is unobserved all the same), each as entry -> coefficient in
the entries' units. ``direction_text(d) -> str`` writes one as a combination (``"zs + zu + zr"``).

A sensor set that sees only relative motion leaves the common offset of the positions so: the estimator then drifts
there with its process noise, whatever the plant (the quarter car's suspension-travel and acceleration sensors:
``zs + zu + zr`` and ``vs + vu + zr_d1``).
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from flatmpc.estimation.model import AugmentedModel

__all__ = ["RANK_TOL", "direction_text", "observable_basis", "unobservable_directions"]

RANK_TOL = 1e-9
"""Singular values of the scaled observability directions below this share of the largest count as zero."""


def observable_basis(A: np.ndarray, C: np.ndarray, tol: float = RANK_TOL) -> np.ndarray:
    """An orthonormal basis (ns, r) of the observable subspace of (A, C): span{C', A'C', ..., A'^(ns-1) C'}."""
    n = A.shape[0]
    if C.size == 0:
        return np.zeros((n, 0))

    def orth(M: np.ndarray) -> np.ndarray:
        U, sv, _ = np.linalg.svd(M, full_matrices=False)
        if sv.size == 0 or sv[0] == 0.0:
            return np.zeros((n, 0))
        return U[:, sv > tol * sv[0]]

    V = orth(C.T)
    big = np.linalg.norm(C)
    for _ in range(n):
        if V.shape[1] == n:
            break
        grown = orth(np.hstack([V * big, A.T @ V * big]))
        if grown.shape[1] == V.shape[1]:
            break
        V = grown
    return V


def unobservable_directions(model: AugmentedModel, p: np.ndarray, points: Sequence[tuple[np.ndarray, np.ndarray]]
                            ) -> list[dict[str, float]]:
    """The directions of the estimate the sensors do not observe, where at every one of ``points`` some direction is
    unobserved: those at the last point, one mapping entry name -> coefficient per direction (in the entries' units,
    the largest 1, entries below 1e-3 of it left out), each with an entry of its own that the others do not hold
    (a reduced basis). Empty: at some point every direction is observed (or no point has finite Jacobians)."""
    s, w, pp = model.s_sym, model.w_sym, model.p_sym
    jac = ca.Function("obs_jac", [s, w, pp], [ca.jacobian(model.f_expr, s), ca.jacobian(model.h_expr, s)])
    scale = np.sqrt(np.maximum(np.asarray(model.P0_diag, dtype=float), 0.0))
    scale[scale == 0.0] = 1.0
    noise = np.sqrt(np.maximum(np.diag(model.R), 0.0))
    noise[noise == 0.0] = 1.0
    N = np.zeros((model.ns, 0))
    for sv, wv in points:  # unobserved at every point (the direction may turn with the state): the last point's
        A, C = (np.asarray(m, dtype=float) for m in jac(sv, wv, p))
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(C))):
            return []
        V = observable_basis(A * scale[None, :] / scale[:, None], C * scale[None, :] / noise[:, None])
        if V.shape[1] == model.ns:
            return []
        U, _, _ = np.linalg.svd(V, full_matrices=True)
        N = U[:, V.shape[1]:]  # the orthonormal complement of the observable subspace (scaled entries)
    if N.shape[1] == 0:
        return []
    from scipy.linalg import qr

    _, _, piv = qr(N.T, pivoting=True)  # the entries that carry the directions most, one each
    P = N[piv[: N.shape[1]], :]
    B = N @ np.linalg.solve(P, np.eye(N.shape[1]))  # 1 at its own pivot entry, 0 at the others'
    out = []
    for j in range(B.shape[1]):
        d = B[:, j] * scale
        d = d / np.max(np.abs(d))
        out.append({n: float(c) for n, c in zip(model.names, d, strict=True) if abs(c) >= 1e-3})
    return out


def direction_text(d: dict[str, float]) -> str:
    """A direction as a combination of its entries: ``{"zs": 1, "zu": 1, "zr": 1}`` -> ``"zs + zu + zr"``."""
    terms = []
    for i, (n, c) in enumerate(d.items()):
        mag = abs(c)
        body = n if abs(mag - 1.0) < 1e-6 else f"{mag:.3g} {n}"
        terms.append((("-" if c < 0 else "") if i == 0 else (" - " if c < 0 else " + ")) + body)
    return "".join(terms)
