"""Condensed prediction and cost of MPC-DF (paper eqs. 8-14), generic over SISO and MIMO chains.

Call contract
-------------
=========  ========================  ===================================================
symbol     shape                     meaning
=========  ========================  ===================================================
z          (nz,) nz == nx            flat (Brunovsky) coordinates at t_k
V          (Np*nu,)                  [v(k), ..., v(k+Np-1)], unit of v (y^(r))
Z          (Np*nz,)                  [z(k+1), ..., z(k+Np)] = Phi z + Psi V      (eq. 10)
Phi        (Np*nz, nz)               [Ad; Ad^2; ...; Ad^Np]
Psi        (Np*nz, Np*nu)            block (i, j) = Ad^(i-j) Bd for j <= i, else 0
x_i        (nx,)                     predicted physical state x(k+i) = S Z_i + c_i
Qbar       (Np*nx, Np*nx)            blockdiag(Q, ..., Q, Q + Q_terminal)
Rbar       (Np*nu, Np*nu)            blockdiag(R, ..., R)
=========  ========================  ===================================================

With ``W = blockdiag(S, ..., S) Psi`` and ``e = blockdiag(S, ..., S) Phi z + c`` the cost of
eq. 13 ``J = sum_i x_i' Q x_i + V' Rbar V`` equals ``2 (0.5 V' H V + g' V) + const`` with::

    H = W' Qbar W + Rbar          [1/unit(v)^2 ... as Q and R]
    g = W' Qbar e

For a state map with constant S and c_i = Dr dbar_i this is ``g = F z + G dbar_pred`` with
``F = W' Qbar sigma Phi`` and ``G = W' Qbar blockdiag(Dr, ..., Dr)`` precomputed.

Weighted named quantities (:func:`quantity_prediction`): a quantity that is linear in the flat
coordinates, ``q_k = Cz z_k + Cv v_k + Cd dbar_k + q0`` at stage k = 0 .. Np-1 (z_k at t_k,
v_k held over [t_k, t_k+1), dbar_k at t_k, z_0 = z), stacks as ``Wq V + Eq z + ...`` and adds
``Wq' Wbar Wq`` to H and ``Wq' Wbar (Eq z + ...)`` to g, ``Wbar = blockdiag(W, ..., W)``.

Decision scaling (:func:`decision_scaling`): ``V = Dv Vs`` and the cost divided by ``c``, so
the solver sees ``Hs = Dv H Dv / c``, ``gs = Dv g / c`` and bounds ``v / Dv``: unit diagonal
scale instead of entries near 1e-15 (quarter car, SI units).
"""

from __future__ import annotations

import numpy as np

from flatmpc.errors import DimensionError

__all__ = ["condensed_hessian", "condensed_prediction", "decision_scaling", "quantity_prediction", "stage_weights",
           "toeplitz_blocks", "varying_prediction"]


def condensed_prediction(Ad: np.ndarray, Bd: np.ndarray, Np: int) -> tuple[np.ndarray, np.ndarray]:
    """Phi and Psi of ``Z = Phi z + Psi V`` over Np steps (module docstring).

    Parameters
    ----------
    Ad : numpy.ndarray, shape (nz, nz)
        Discrete chain matrix (exact ZOH over Ts).
    Bd : numpy.ndarray, shape (nz, nu)
        Discrete input matrix.
    Np : int
        Horizon [steps].

    Returns
    -------
    Phi : numpy.ndarray, shape (Np*nz, nz)
    Psi : numpy.ndarray, shape (Np*nz, Np*nu)
    """
    Ad, Bd = np.asarray(Ad, dtype=float), np.asarray(Bd, dtype=float)
    nz = Bd.shape[0]
    if Ad.shape != (nz, nz):
        raise DimensionError(
            f"condensed_prediction: Ad must be ({nz}, {nz}) to match Bd {Bd.shape}, received {Ad.shape}."
        )
    powers = np.empty((Np + 1, nz, nz))
    powers[0] = np.eye(nz)
    for i in range(Np):
        np.matmul(Ad, powers[i], out=powers[i + 1])
    Phi = powers[1:].reshape(Np * nz, nz)
    return Phi.copy(), toeplitz_blocks(powers[:Np] @ Bd)


def varying_prediction(Ad: np.ndarray, Bd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Phi and Psi of ``Z = Phi z + Psi V`` for a chain that varies over the horizon, z(k+i+1) = Ad_i z(k+i) +
    Bd_i v(k+i) (the u-held prediction re-discretized along the plan, :mod:`.prediction`).

    Parameters
    ----------
    Ad : numpy.ndarray, shape (Np, nz, nz)
    Bd : numpy.ndarray, shape (Np, nz, nu)

    Returns
    -------
    Phi : numpy.ndarray, shape (Np*nz, nz)
    Psi : numpy.ndarray, shape (Np*nz, Np*nu)
    """
    Np, nz, nu = Bd.shape
    Phi = np.empty((Np, nz, nz))
    Psi = np.zeros((Np, nz, Np * nu))
    P = np.eye(nz)
    for i in range(Np):
        P = Ad[i] @ P
        Phi[i] = P
        if i:
            np.matmul(Ad[i], Psi[i - 1], out=Psi[i])
        Psi[i, :, i * nu : (i + 1) * nu] += Bd[i]
    return Phi.reshape(Np * nz, nz), Psi.reshape(Np * nz, Np * nu)


def toeplitz_blocks(blocks: np.ndarray) -> np.ndarray:
    """The block lower-triangular Toeplitz matrix with block (i, j) = ``blocks[i - j]`` for j <= i.

    Parameters
    ----------
    blocks : numpy.ndarray, shape (Np, n, m)

    Returns
    -------
    numpy.ndarray, shape (Np*n, Np*m)
    """
    Np, n, m = blocks.shape
    i, j = np.indices((Np, Np))
    T = np.where((j <= i)[:, :, None, None], blocks[np.maximum(i - j, 0)], 0.0)  # (Np, Np, n, m)
    return np.ascontiguousarray(T.transpose(0, 2, 1, 3)).reshape(Np * n, Np * m)


def stage_weights(Q: np.ndarray, Q_terminal: np.ndarray, Np: int) -> np.ndarray:
    """Qbar = blockdiag(Q, ..., Q, Q + Q_terminal), shape (Np*nx, Np*nx)."""
    Qbar = np.kron(np.eye(Np), Q)
    nx = Q.shape[0]
    Qbar[-nx:, -nx:] += Q_terminal
    return Qbar


def condensed_hessian(
    S: np.ndarray, Psi: np.ndarray, Qbar: np.ndarray, Rbar: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``H = W' Qbar W + Rbar`` and ``W = blockdiag(S) Psi`` (module docstring).

    Returns
    -------
    H : numpy.ndarray, shape (Np*nu, Np*nu)
    W : numpy.ndarray, shape (Np*nx, Np*nu)
        Sensitivity of the predicted physical states to V [unit(x)/unit(v)].
    """
    nx = S.shape[0]
    Np = Psi.shape[0] // nx
    W = np.kron(np.eye(Np), S) @ Psi
    H = W.T @ Qbar @ W + Rbar
    return 0.5 * (H + H.T), W


def decision_scaling(
    H: np.ndarray, v_min: np.ndarray, v_max: np.ndarray, Np: int
) -> tuple[np.ndarray, float]:
    """Variable scale Dv (Np*nu,) [unit(v)] and cost scale c for ``V = Dv Vs``, ``J / c``.

    Dv_j is the larger bound magnitude ``max(|v_min|, |v_max|)`` of that input where it is finite
    (so the scaled box is within [-1, 1]), else ``1 / sqrt(H_jj)``. The cost scale c is the
    largest diagonal entry of ``Dv H Dv``, so the scaled Hessian has unit largest diagonal.
    """
    nu = v_min.size
    bound = np.maximum(np.abs(v_min), np.abs(v_max))
    d = np.tile(bound, Np)
    diag = np.diag(H)
    free = ~np.isfinite(d) | (d <= 0)
    d[free] = 1.0 / np.sqrt(diag[free])
    Hs = d[:, None] * H * d[None, :]
    c = float(np.max(np.diag(Hs)))
    if nu == 0 or not np.isfinite(c) or c <= 0:
        raise DimensionError("decision_scaling: the Hessian diagonal must be positive; check R > 0.")
    return d, c


def quantity_prediction(
    Cz: np.ndarray, Cv: np.ndarray, Phi: np.ndarray, Psi: np.ndarray, Np: int
) -> tuple[np.ndarray, np.ndarray]:
    """Wq, Eq of the stacked stage quantities ``[q_0; ...; q_{Np-1}] = Wq V + Eq z (+ disturbance)``.

    ``q_k = Cz z_k + Cv v_k`` with z_0 = z (the current flat state) and z_k = Z_k from
    :func:`condensed_prediction` (the part of q that does not depend on dbar).

    Parameters
    ----------
    Cz : numpy.ndarray, shape (nq, nz)
    Cv : numpy.ndarray, shape (nq, nu)
    Phi, Psi : numpy.ndarray
        From :func:`condensed_prediction` with the same Np.
    Np : int
        Horizon [steps].

    Returns
    -------
    Wq : numpy.ndarray, shape (Np*nq, Np*nu)
    Eq : numpy.ndarray, shape (Np*nq, nz)
    """
    nq, nz = Cz.shape
    NU = Psi.shape[1]
    if Cv.shape != (nq, NU // Np) or Phi.shape != (Np * nz, nz):
        raise DimensionError(
            f"quantity_prediction: Cz {Cz.shape}, Cv {Cv.shape}, Phi {Phi.shape} and Psi {Psi.shape} do not "
            f"describe one chain over Np = {Np}."
        )
    Phi0 = np.vstack([np.eye(nz), Phi[: (Np - 1) * nz]])  # z_0 .. z_{Np-1}
    Psi0 = np.vstack([np.zeros((nz, NU)), Psi[: (Np - 1) * nz]])
    Cz_bar = np.kron(np.eye(Np), Cz)
    Wq = Cz_bar @ Psi0 + np.kron(np.eye(Np), Cv)
    return Wq, Cz_bar @ Phi0
