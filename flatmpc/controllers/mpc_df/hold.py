"""The input the prediction holds over each sample: the flat chain's v, or the plant's u.

Call contract
-------------
``hold_discretization(maps, Ts, hold, x_lin, dbar_lin, p, S, Dr)`` returns a
:class:`HoldDiscretization` ``(Ad, Bd, E, K, Kd)`` of the flat chain over one sample,

    z(k+1) = Ad z(k) + Bd v(k) + E[0] a1(k) + E[1] a2(k)                      (shapes below)

with v(k) the flat input at the sample's start t_k and ``dbar(t_k + tau Ts) - dbar(t_k) = tau a1(k)
+ tau^2 a2(k)`` the disturbance's move over the sample: the quadratic through three previewed
samples (k, k+1, k+2; at the horizon's last sample k-1, k, k+1; a line for Np = 1), exact for a
disturbance quadratic in time, error O(Ts^3 d^(3)). ``drift_prediction(Ad, E, Np)`` stacks the drift
over a horizon: ``Z = Phi z + Psi V + Pd [dbar_0; dbar_1; ...; dbar_Np]``.

=====  ===================  =======================================================
name   shape                meaning
=====  ===================  =======================================================
Ad     (nz, nz)             chain over Ts
Bd     (nz, nu)             [unit(z) / unit(v)]
E      (2, nz, n_dbar)      drift per unit a1, a2 (0 for "v")
K      (nu, nz)             dv/dz inside the sample, u held (0 for "v")
Kd     (nu, n_dbar)         dv/ddbar inside the sample, u held (0 for "v")
Pd     (Np*nz, (Np+1)*nb)   block (i, j): the effect of dbar_j on z(k+i+1)
=====  ===================  =======================================================

The two holds
-------------
``"v"`` (the paper's prediction): v held over [t_k, t_k+1), the exact zero-order hold of the
Brunovsky chain ``z' = A z + B v``; exact when the plant is driven by the input map evaluated
continuously with v held (``input_hold="inner_loop"``). ``E = 0``.

``"u"``: the plant holds u(k) = input_map(x_k, v_k, dbar_k) (``input_hold="zoh"``), so inside the
sample v(t) = flat_input(x(t), u(k), dbar(t)) moves with the state and the disturbance. Linearized
in the increments over the sample, with x = from_flat(z, dbar),

    v(t) ~ v_k + K (z(t) - z_k) + Kd (dbar(t) - dbar_k),
    K = dpsi/dx S,  Kd = dpsi/dx Dr + dpsi/ddbar   (psi = flat_input; S, Dr = dx/dz, dx/ddbar).

The chain then obeys ``e' = A z_k + B v_k + M e + B Kd (tau a1 + tau^2 a2)`` for ``e = z(t) - z_k``,
``M = A + B K``, whose exact solution over Ts gives ``Ad = I + Gamma A``, ``Bd = Gamma B`` and
``E[j] = Theta_j Kd`` with ``Gamma = int_0^Ts e^(M s) ds``, ``Theta_j = int_0^Ts e^(M (Ts - s)) B
(s / Ts)^(j+1) ds`` (one matrix exponential). v(k) keeps its meaning (the flat input at t_k, so
``u(k) = input_map(x_k, v_k, dbar_k)`` exactly), an equilibrium of the chain stays one, and for a
linear plant with a linear flat output the prediction is the plant's exact zero-order hold (tested).

K and Kd are evaluated once, at the controller's linearization point (x_lin, the input that holds
it with v = 0, dbar_lin), or per step at the measured state (``hold_update_tol``,
:mod:`.prediction`): the error is second order in the increments over one sample, where the v-held
chain's error is first order (measured in docs/limits.md).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError
from flatmpc.flatness.maps import FlatnessMaps

__all__ = ["HOLDS", "HoldDiscretization", "PredictionHold", "discretize_feedback", "drift_prediction", "feedback_at",
           "flat_input_jacobian", "hold_discretization", "hold_from_exponential", "hold_generator"]

PredictionHold = Literal["v", "u"]
HOLDS: tuple[str, ...] = ("v", "u")


@dataclass(frozen=True)
class HoldDiscretization:
    """One sample of the flat chain under a hold (module docstring; arrays of the shapes listed there)."""

    hold: str
    Ad: np.ndarray
    Bd: np.ndarray
    E: np.ndarray
    K: np.ndarray
    Kd: np.ndarray

    @property
    def has_drift(self) -> bool:
        """Whether a change of dbar over a sample moves the prediction (E != 0)."""
        return bool(self.E.size and np.any(self.E != 0.0))


def flat_input_jacobian(maps: FlatnessMaps) -> ca.Function:
    """``(x, u, dbar, p) -> (Jx, Jd)``: dpsi/dx (nu, nx) and dpsi/ddbar (nu, n_dbar) of psi = flat_input, the
    within-sample feedback's derivatives (module docstring; symbolic p, so one Function serves any p)."""
    s = maps.system
    xs, us, ds = ca.SX.sym("x", s.nx), ca.SX.sym("u", s.nu), ca.SX.sym("dbar", maps.n_dbar)
    v = maps.flat_input(xs, us, ds, s.p)
    return ca.Function("flat_input_jac", [xs, us, ds, s.p], [ca.jacobian(v, xs), ca.jacobian(v, ds)],
                       ["x", "u", "dbar", "p"], ["Jx", "Jd"])


def hold_discretization(maps: FlatnessMaps, Ts: float, hold: str, x_lin: np.ndarray, dbar_lin: np.ndarray,
                        p: np.ndarray, S: np.ndarray, Dr: np.ndarray) -> HoldDiscretization:
    """The chain over one sample under ``hold`` (module docstring).

    Parameters
    ----------
    maps : FlatnessMaps
        The derived maps (their A, B, flat_input and input_map).
    Ts : float
        Sample time [s].
    hold : {"v", "u"}
        The input held over the sample.
    x_lin : numpy.ndarray, shape (nx,)
        Where K and Kd are evaluated (the controller's linearization point).
    dbar_lin : numpy.ndarray, shape (n_dbar,)
        The disturbance there.
    p : numpy.ndarray, shape (n_p,)
        Parameters.
    S, Dr : numpy.ndarray, shapes (nx, nz), (nx, n_dbar)
        The state map's Jacobians dx/dz, dx/ddbar at x_lin.

    Raises
    ------
    UnknownOptionError
        ``hold`` is not one of :data:`HOLDS` (MPCDFOptions validates it first).
    ConfigurationError
        The within-sample feedback is not finite at x_lin (a singular point).
    """
    B = np.asarray(maps.B, dtype=float)
    nz, nu = B.shape
    nb = maps.n_dbar
    if hold == "v":
        Ad, Bd = maps.brunovsky_discrete(Ts)
        return HoldDiscretization("v", Ad, Bd, np.zeros((2, nz, nb)), np.zeros((nu, nz)), np.zeros((nu, nb)))
    if hold != "u":
        from flatmpc.errors import UnknownOptionError

        raise UnknownOptionError("prediction hold", str(hold), HOLDS)
    x_lin = np.asarray(x_lin, dtype=float).reshape(-1)
    dbar_lin = np.asarray(dbar_lin, dtype=float).reshape(-1)
    if S.shape != (x_lin.size, nz) or Dr.shape != (x_lin.size, nb):
        raise DimensionError(f"hold_discretization: S {S.shape} and Dr {Dr.shape} do not match nx = {x_lin.size}, "
                             f"nz = {nz}, n_dbar = {nb}.")
    u_lin = np.array(maps.input_map(x_lin, np.zeros(nu), dbar_lin, p), dtype=float).reshape(nu)
    K, Kd = feedback_at(maps, x_lin, u_lin, dbar_lin, p, S, Dr)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(Kd)) and np.all(np.isfinite(u_lin))):
        raise ConfigurationError(
            f"MPCDFOptions.prediction_hold='u': the flat input's Jacobian is not finite at the linearization point "
            f"x = {x_lin.tolist()} (a singular point of the maps). Linearize elsewhere (reference=Setpoint(...)) "
            "or use prediction_hold='v'."
        )
    return discretize_feedback(maps, Ts, K, Kd)


def feedback_at(maps: FlatnessMaps, x: np.ndarray, u: np.ndarray, dbar: np.ndarray, p: np.ndarray,
                S: np.ndarray, Dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, Kd) of the module docstring at (x, u, dbar): ``dpsi/dx S`` and ``dpsi/dx Dr + dpsi/ddbar``."""
    s = maps.system
    jx, jd = flat_input_jacobian(maps)(np.asarray(x, dtype=float), np.asarray(u, dtype=float),
                                       np.asarray(dbar, dtype=float), p)
    jx = np.array(jx, dtype=float).reshape(s.nu, s.nx)
    return jx @ S, jx @ Dr + np.array(jd, dtype=float).reshape(s.nu, maps.n_dbar)


def discretize_feedback(maps: FlatnessMaps, Ts: float, K: np.ndarray, Kd: np.ndarray) -> HoldDiscretization:
    """The u-held chain over Ts for a within-sample feedback (K, Kd) (module docstring): one expm (scipy; the
    constructor's, and the reference of :class:`~.hold_expm.HoldExponential`, which evaluates the same exponential
    per step as generated code).

    Parameters
    ----------
    maps : FlatnessMaps
        Their chain (A, B).
    Ts : float
        Sample time [s].
    K : numpy.ndarray, shape (nu, nz) or (Np, nu, nz)
        dv/dz inside the sample [unit(v) / unit(z)]; a stack: one per stage (then every array of the
        result has that leading stage axis: Ad (Np, nz, nz), Bd (Np, nz, nu), E (Np, 2, nz, nb)).
    Kd : numpy.ndarray, shape (nu, n_dbar) or (Np, nu, n_dbar)
        dv/ddbar inside the sample.
    """
    from scipy.linalg import expm

    A, B = np.asarray(maps.A, dtype=float), np.asarray(maps.B, dtype=float)
    K, Kd = np.asarray(K, dtype=float), np.asarray(Kd, dtype=float)
    nz, nu = B.shape
    G = np.broadcast_to(hold_generator(A, B, Ts), (*K.shape[:-2], 2 * nz + 3 * nu, 2 * nz + 3 * nu)).copy()
    G[..., :nz, :nz] = A + B @ K
    return hold_from_exponential(expm(G * float(Ts)), K, Kd, nz, nu)  # stacked: one exponential per stage


def hold_generator(A: np.ndarray, B: np.ndarray, Ts: float) -> np.ndarray:
    """The generator G of the u-held sample with its (0, 0) block M = A + B K left zero, (2 nz + 3 nu) square.

    G moves the state ``[e; w; c0; c1; c2]`` (sizes nz, nz, nu, nu, nu): ``e' = M e + A w + B c0``, ``w' = 0``,
    ``c0' = c1 / Ts``, ``c1' = 2 c2 / Ts``, ``c2' = 0``. Started at w = z_k, c0 = v_k, c1 = a1, c2 = a2 it gives
    ``c0(s) = v_k + (s / Ts) a1 + (s / Ts)^2 a2`` (the within-sample v of the module docstring, Kd folded in
    later), so the top rows of ``expm(G Ts)`` are ``[e^(M Ts), Gamma A, Gamma B, Theta_1, Theta_2]``.
    """
    nz, nu = B.shape
    n, rate = 2 * nz + 3 * nu, 1.0 / float(Ts)
    c0, c1, c2 = (slice(2 * nz + j * nu, 2 * nz + (j + 1) * nu) for j in range(3))
    G = np.zeros((n, n))
    G[:nz, nz : 2 * nz] = A
    G[:nz, c0] = B
    G[c0, c1] = rate * np.eye(nu)
    G[c1, c2] = 2.0 * rate * np.eye(nu)
    return G


def hold_from_exponential(Ef: np.ndarray, K: np.ndarray, Kd: np.ndarray, nz: int, nu: int) -> HoldDiscretization:
    """(Ad, Bd, E) from ``Ef = expm(G Ts)`` (..., n, n) of :func:`hold_generator`'s G with M = A + B K in its
    (0, 0) block, for the feedback (K, Kd) it was built with (same leading axes)."""
    c0, c1, c2 = (2 * nz + j * nu for j in range(3))
    Ad = np.eye(nz) + Ef[..., :nz, nz : 2 * nz]
    Bd = Ef[..., :nz, c0 : c0 + nu].copy()
    E = np.stack([Ef[..., :nz, c1 : c1 + nu] @ Kd, Ef[..., :nz, c2 : c2 + nu] @ Kd], axis=-3)  # Theta_j Kd
    return HoldDiscretization("u", Ad, Bd, E, np.array(K, dtype=float), np.array(Kd, dtype=float))


def _window(i: int, Np: int) -> tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
    """Samples and weights of a1, a2 (module docstring) for stage i of Np: ``a = sum_j w_j dbar_j``."""
    if Np == 1:
        return (0, 1), (-1.0, 1.0), (0.0, 0.0)
    if i <= Np - 2:  # forward: i, i+1, i+2
        return (i, i + 1, i + 2), (-1.5, 2.0, -0.5), (0.5, -1.0, 0.5)
    return (i - 1, i, i + 1), (-0.5, 0.0, 0.5), (0.5, -1.0, 0.5)  # the last stage: centred on i


@functools.lru_cache(maxsize=32)
def _window_weights(Np: int) -> tuple[np.ndarray, np.ndarray]:
    """W1, W2 (Np, Np + 1): ``a1_i = sum_j W1[i, j] dbar_j`` (and a2 with W2) for every stage (:func:`_window`)."""
    W1, W2 = np.zeros((Np, Np + 1)), np.zeros((Np, Np + 1))
    for i in range(Np):
        idx, w1, w2 = _window(i, Np)
        W1[i, list(idx)], W2[i, list(idx)] = w1, w2
    W1.setflags(write=False)
    W2.setflags(write=False)
    return W1, W2


def drift_prediction(Ad: np.ndarray, E: np.ndarray, Np: int) -> np.ndarray:
    """Pd (Np*nz, (Np+1)*nb): ``Z_drift = Pd [dbar_0; ...; dbar_Np]`` (module docstring).

    Stage i adds ``c_i = E[0] a1_i + E[1] a2_i`` and z(k+i+1) collects ``Ad^(i-m) c_m``, m = 0..i.
    ``Ad`` (nz, nz) and ``E`` (2, nz, nb) may also be stacks per stage, (Np, nz, nz) and (Np, 2, nz, nb):
    then z(k+i+1) = Ad_i z(k+i) + c_i.
    """
    nz, nb = E.shape[-2:]
    W1, W2 = _window_weights(Np)
    E = np.broadcast_to(E, (Np, 2, nz, nb))
    # c_i over [dbar_0; ...; dbar_Np] for every stage at once: (Np, nz, Np + 1, nb)
    C = (W1[:, None, :, None] * E[:, 0, :, None, :] + W2[:, None, :, None] * E[:, 1, :, None, :]).reshape(Np, nz, -1)
    Pd = np.empty((Np, nz, (Np + 1) * nb))
    Pd[0] = C[0]
    if Ad.ndim == 3:
        for i in range(1, Np):
            np.matmul(Ad[i], Pd[i - 1], out=Pd[i])
            Pd[i] += C[i]
    else:
        for i in range(1, Np):
            np.matmul(Ad, Pd[i - 1], out=Pd[i])
            Pd[i] += C[i]
    return Pd.reshape(Np * nz, -1)
