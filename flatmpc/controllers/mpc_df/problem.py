"""What MPC-DF computes once from its :class:`~.ocp.FlatOCP`: the :class:`CondensedProblem`.

Call contract
-------------
``build_problem(ocp) -> CondensedProblem`` linearizes the state map at the operating point
``ocp.x_lin`` (:func:`state_map_linearization`), discretizes the chain over one sample under the
options' hold (:mod:`.hold`), decides and computes the terminal weight (:mod:`.terminal`), and
condenses the horizon (:func:`condense`): the prediction ``Z = Phi z + Psi V`` (+ the drift of a
u-held prediction), the cost ``0.5 V' H V + g' V`` with ``g = F z + G dbar_pred + Gd dbar + g0``,
the decision scaling ``V = Dv Vs`` with the cost scale c and the scaled terms the QP sees
(``Hs = Dv H Dv / c``, ...). Nothing is compiled and no QP backend is made: the record is the
problem as numbers, frozen and inspectable, and every controller built from the same OCP holds
the same one. The running controller starts from it, re-condenses from it (:func:`condense` on a
re-discretized hold) and returns to it on ``reset()``.

Shapes (NU = Np nu, nz = nx): ``S`` (nx, nz), ``Dr`` (nx, n_dbar); ``M`` (nz, nx), ``N`` (nz,
n_dbar), ``z_offset`` (nz,) for a linear state map (None otherwise); ``Qbar`` (Np nx, Np nx), ``Q3``
(Np, nx, nx) its diagonal blocks; in :class:`CondensedTerms`: ``Phi`` (Np nz, nz), ``Psi`` (Np nz,
NU), ``W = blockdiag(S) Psi`` (Np nx, NU), ``H`` (NU, NU), ``F`` (NU, nz), ``G`` (NU, Np n_dbar),
``Gd`` (NU, n_dbar), ``g0`` (NU,), ``WQS = W' Qbar blockdiag(S)`` (NU, Np nz), ``Gr`` (NU, Np nz)
or None, ``Dv`` (NU,), the scaled ``Hs``, ``Fs``, ``Gs``, ``Gds``, ``g0s``.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import casadi as ca
import numpy as np

from flatmpc.controllers.mpc_df.condensing import (
    condensed_prediction,
    decision_scaling,
    stage_weights,
    varying_prediction,
)
from flatmpc.controllers.mpc_df.hold import HoldDiscretization, drift_prediction, hold_discretization
from flatmpc.controllers.mpc_df.ocp import FlatOCP
from flatmpc.controllers.mpc_df.terminal import bounded_cost_to_go, dare_cost_to_go, horizon_law_radius
from flatmpc.errors import ConfigurationError
from flatmpc.limits import Limits

__all__ = ["CondensedProblem", "CondensedTerms", "build_problem", "condense", "feedback_varies",
           "state_map_linearization", "to_flat_jacobian_function"]


@dataclasses.dataclass(frozen=True, eq=False)
class CondensedTerms:
    """The condensed prediction and cost of one hold (module docstring for the shapes).

    ``Ad``, ``Bd`` are the chain's one-sample matrices when the hold is one for the horizon, None
    when it varies stage by stage; ``Pd`` the drift of a u-held prediction under the preview
    model (None otherwise).
    """

    Ad: np.ndarray | None
    Bd: np.ndarray | None
    Phi: np.ndarray
    Psi: np.ndarray
    Phi3: np.ndarray
    Psi3: np.ndarray
    Pd: np.ndarray | None
    W: np.ndarray
    H: np.ndarray
    F: np.ndarray
    G: np.ndarray
    Gd: np.ndarray
    g0: np.ndarray
    WQS: np.ndarray
    Gr: np.ndarray | None
    Dv: np.ndarray
    cost_scale: float
    Hs: np.ndarray
    Fs: np.ndarray
    Gs: np.ndarray
    Gds: np.ndarray
    g0s: np.ndarray


def cost_disturbance_map(ocp: FlatOCP, Dr: np.ndarray) -> np.ndarray:
    """The Dr the cost's states see: zero for a linear state map with a reference under the preview model, else Dr.

    There x_i = S Z_i + Dr dbar_i and x_ref_i = from_flat(z_ref_i, dbar_i) = S z_ref_i + Dr dbar_i see the same
    previewed dbar_i, so the error is S (Z_i - z_ref_i) and Dr cancels (the reference's terms,
    :class:`~.references.ReferenceTracker`, take S z_ref_i alone). Kept, it pulled the states toward S z_ref_i: a
    van of ours at rest on its gap setpoint with a road grade braked at its -300 N m limit for 1.5 s."""
    if ocp.linear and ocp.reference is not None and ocp.preview_model:
        return np.zeros_like(Dr)
    return Dr


def condense(ocp: FlatOCP, hold: HoldDiscretization, S: np.ndarray, Dr: np.ndarray, Q3: np.ndarray,
             scale: tuple[np.ndarray, float] | None, residual: bool) -> CondensedTerms:
    """The condensed terms of ``hold`` (one for the horizon, or per stage: ``hold.Ad.ndim == 3``).

    ``scale`` is the decision scaling ``(Dv, c)`` to keep; None decides it from this H (the
    constructed problem: :func:`~.condensing.decision_scaling` with ``options.scaling``, else 1).
    ``residual``: the steps add the plant's sample along the plan, whose gradient matrix ``Gr`` is
    then computed (module docstring).
    """
    o, nx, Np, NU, nb = ocp.options, ocp.nx, ocp.Np, ocp.NU, ocp.n_dbar
    h = hold
    if h.Ad.ndim == 3:
        Ad = Bd = None
        Phi, Psi = varying_prediction(h.Ad, h.Bd)
    else:
        Ad, Bd = h.Ad, h.Bd
        Phi, Psi = condensed_prediction(Ad, Bd, Np)
    Psi3 = Psi.reshape(Np, nx, NU)
    Phi3 = Phi.reshape(Np, nx, nx)
    # the disturbance's change over each sample moves a u-held prediction (only the preview knows it)
    Pd = drift_prediction(h.Ad, h.E, Np) if ocp.preview_model and h.has_drift else None
    # the block-diagonal products stage by stage (kron(I, S) and friends cost ~1 ms at Np = 20)
    W3 = np.matmul(S, Psi3)  # x_i's sensitivity to V, (Np, nx, NU)
    W = W3.reshape(Np * nx, NU)
    WQ = np.matmul(Q3, W3).reshape(Np * nx, NU).T  # W' Qbar (Qbar block-diagonal, symmetric)
    H = WQ @ W + ocp.Rbar
    F = WQ @ np.matmul(S, Phi3).reshape(Np * nx, nx)
    WQ3 = WQ.reshape(NU, Np, nx)
    G = np.matmul(WQ3, cost_disturbance_map(ocp, Dr)).reshape(NU, Np * nb)  # W' Qbar blockdiag(Dr)
    Gd = np.zeros((NU, nb))  # coefficient of the current dbar (quantities, "preview", the drift)
    g0 = np.zeros(NU)  # constant part (quantities with an offset q0, a linear state map's offset x0)
    if Pd is not None:  # x_i += S (Pd [dbar; preview])_i
        GP = WQ @ np.matmul(S, Pd.reshape(Np, nx, -1)).reshape(Np * nx, -1)
        Gd += GP[:, :nb]
        G += GP[:, nb:]
    nq = ocp.Wq.shape[0]
    WtW = None
    if nq:
        # q_k = Cz z_k + Cv v_k (+ Cd dbar_k + q0), z_0 = z: Wq_stack V + Eq z (condensing.quantity_prediction)
        Psi0 = np.concatenate([np.zeros((1, nx, NU)), Psi3[:-1]])  # z_0 .. z_{Np-1}
        Phi0 = np.concatenate([np.eye(nx)[None], Phi3[:-1]])
        Wq3 = np.matmul(ocp.Cz, Psi0)  # (Np, nq, NU)
        Wq3.reshape(Np, nq, Np, ocp.nu)[np.arange(Np), :, np.arange(Np), :] += ocp.Cv
        WtW3 = np.matmul(ocp.Wq, Wq3)  # Wbar Wq_stack, stage by stage; its transpose is WtW
        WtW = WtW3.reshape(Np * nq, NU).T
        H = H + WtW @ Wq3.reshape(Np * nq, NU)
        F = F + WtW @ np.matmul(ocp.Cz, Phi0).reshape(Np * nq, nx)
        if nb and ocp.preview_model:  # dbar_0 = dbar, dbar_k = preview[k-1]; the last row enters no q_k
            Gq = np.zeros((NU, (Np + 1) * nb))
            Gq[:, : Np * nb] = np.matmul(WtW.reshape(NU, Np, nq), ocp.Cd).reshape(NU, Np * nb)
            if Pd is not None:  # z_k (k = 1..Np-1) moved by the drift: Cz (Pd [dbar; preview])_k
                Pd3 = Pd.reshape(Np, nx, -1)
                Gq += WtW[:, nq:] @ np.matmul(ocp.Cz, Pd3[:-1]).reshape((Np - 1) * nq, -1)
            Gd += Gq[:, :nb]
            G += Gq[:, nb:]
        g0 = WtW @ np.tile(ocp.q0, Np)
    if np.any(ocp.cost_offset != 0.0):  # x_i = S z_i + Dr dbar_i + x0 in x_i' Q x_i: its linear term
        g0 = g0 + WQ @ np.tile(ocp.cost_offset, Np)
    H = 0.5 * (H + H.T)
    WQS = np.matmul(WQ3, S).reshape(NU, Np * nx)  # W' Qbar blockdiag(S): references, the residual
    if scale is None:  # the decision scaling: once, at construction
        dv, c = decision_scaling(H, ocp.v_min, ocp.v_max, Np) if o.scaling else (np.ones(NU), 1.0)
    else:
        dv, c = scale
    Gr = None
    if residual:  # the gradient of the residual offsets Zr (Np, nz): gs += Gr Zr
        Gr = WQS.copy()
        if WtW is not None:  # q_k = Cz z_k + ..., z_k = Zr[k-1] for k = 1..Np-1
            Gr[:, : (Np - 1) * nx] += np.matmul(WtW.reshape(NU, Np, nq)[:, 1:], ocp.Cz).reshape(NU, -1)
        Gr = dv[:, None] * Gr / c
    return CondensedTerms(
        Ad=Ad, Bd=Bd, Phi=Phi, Psi=Psi, Phi3=Phi3, Psi3=Psi3, Pd=Pd, W=W, H=H, F=F, G=G, Gd=Gd, g0=g0, WQS=WQS,
        Gr=Gr, Dv=dv, cost_scale=c, Hs=dv[:, None] * H * dv[None, :] / c, Fs=dv[:, None] * F / c,
        Gs=dv[:, None] * G / c, Gds=dv[:, None] * Gd / c, g0s=dv * g0 / c,
    )


def to_flat_jacobian_function(ocp: FlatOCP) -> ca.Function:
    """``mpcdf_flat_lin(x, dbar, p) -> (z, Jx, Jd)``: ``to_flat`` and its Jacobians in x and dbar."""
    m, s = ocp.maps, ocp.system
    z = m.z_expr
    return ca.Function("mpcdf_flat_lin", [s.x, m.dbar, s.p], [z, ca.jacobian(z, s.x), ca.jacobian(z, m.dbar)],
                       ["x", "dbar", "p"], ["z", "Jx", "Jd"])


def state_map_linearization(ocp: FlatOCP) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...] | None]:
    """``(S, Dr, linear)``: the inverse state map's Jacobians at the operating point, and for a linear
    state map ``(M, N, z_offset)`` of ``z = M x + N dbar + z_offset``, checked against
    ``maps.state_map_matrices`` (None for a nonlinear map).

    Raises ConfigurationError where the state map is singular at the operating point, or where the
    linear map's two descriptions disagree.
    """
    nx, nb, p = ocp.nx, ocp.n_dbar, ocp.p
    f = to_flat_jacobian_function(ocp)
    if ocp.linear:
        S, Dr = ocp.maps.state_map_matrices(p)
        S, Dr = np.asarray(S, dtype=float), np.asarray(Dr, dtype=float).reshape(nx, nb)
        x0 = ocp.maps.state_map_offset(p)
        # z = M x + N dbar + z0, the inverse of x = S z + Dr dbar + x0 (z0 = -M x0: exactly 0 without an offset);
        # M and N are to_flat's Jacobians at the box's centre, where a map linear by value on the box only (a
        # saturated friction law) has them, and are checked against S and Dr, z0 against to_flat there
        xc = np.where(np.isfinite(ocp.x_lo + ocp.x_hi), 0.5 * (ocp.x_lo + ocp.x_hi), 0.0)
        zc, Jx, Jd = (np.asarray(v, dtype=float) for v in f(xc, np.zeros(nb), p))
        M, N = Jx.reshape(nx, nx), Jd.reshape(nx, nb)
        z0 = -M @ x0
        err = np.max(np.abs(M @ S - np.eye(nx)))
        err_d = np.max(np.abs(M @ Dr + N), initial=0.0)
        err_z = np.max(np.abs(M @ xc + z0 - zc.reshape(nx))) / max(1.0, float(np.max(np.abs(M @ xc))))
        if not (err <= 1e-8 and err_d <= 1e-8 * max(1.0, np.max(np.abs(N), initial=0.0)) and err_z <= 1e-8):
            raise ConfigurationError(
                f"MPCDFController: maps.state_map_matrices() and state_map_offset() are not the inverse of to_flat "
                f"at the box's centre (|dz/dx S - I| = {err:.2e}, |dz/dx Dr + dz/ddbar| = {err_d:.2e}, relative "
                f"|M x + z0 - z| = {err_z:.2e}); the maps are inconsistent. Re-derive them."
            )
        return S, Dr, (M, N, z0)
    x_lin = ocp.x_lin
    _, Jx, Jd = (np.asarray(v, dtype=float) for v in f(x_lin, np.zeros(nb), p))
    with np.errstate(all="ignore"):
        try:
            S = np.linalg.inv(Jx.reshape(nx, nx))
        except np.linalg.LinAlgError:
            S = np.full((nx, nx), np.nan)
        Dr = -S @ Jd.reshape(nx, nb) if nb else np.zeros((nx, 0))
    if not (np.all(np.isfinite(x_lin)) and np.all(np.isfinite(S)) and np.all(np.isfinite(Dr))):
        at = ", ".join(f"{n}={v:.4g}" for n, v in zip(ocp.system.state_names, x_lin, strict=True))
        where = "the flat origin (x = 0)" if ocp.reference is None else f"the reference at t = 0 ({at})"
        raise ConfigurationError(
            f"MPCDFController: the state map of {ocp.system.name!r} is singular at {where}: its Jacobian "
            "dz/dx cannot be inverted there, so the flat chain cannot be linearized. "
            + ("Give the operating point as reference=Setpoint({...}) (flatmpc.references)."
               if ocp.reference is None
               else "Choose a reference inside the region where the maps are regular.")
        )
    return S, Dr, None


def feedback_varies(ocp: FlatOCP) -> bool:
    """Whether dv/dx = d flat_input / dx depends on (x, u), decided symbolically: with a linear state map
    the within-sample feedback K is constant otherwise, and there is nothing to re-discretize."""
    s, m = ocp.system, ocp.maps
    x, u, d = ca.SX.sym("x", s.nx), ca.SX.sym("u", s.nu), ca.SX.sym("dbar", m.n_dbar)
    return bool(ca.depends_on(ca.jacobian(m.flat_input(x, u, d, s.p), x), ca.vertcat(x, u)))


def plans_residual(ocp: FlatOCP, varies: bool) -> bool:
    """Whether the steps add the plant's sample along the plan: ``hold_update_along="plan"``
    re-discretizing a linear state map whose feedback varies, with the disturbance known over the
    horizon (none, or the preview with d in dbar)."""
    o = ocp.options
    return (o.hold_update_tol is not None and o.hold_update_along == "plan" and ocp.linear
            and (ocp.system.nd == 0 or (ocp.preview_model and ocp.maps.n_dbar_orders >= 1)) and varies)


def _stage_weights_flat(ocp: FlatOCP, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stage cost in flat coordinates: ``Qz = S' Q S + Cz' W Cz``, ``Rz = R + Cv' W Cv``, ``Nz = Cz' W Cv``."""
    return (S.T @ ocp.Q @ S + ocp.Cz.T @ ocp.Wq @ ocp.Cz, ocp.R + ocp.Cv.T @ ocp.Wq @ ocp.Cv,
            ocp.Cz.T @ ocp.Wq @ ocp.Cv)


def _soft_rows_flat(ocp: FlatOCP, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The soft rows in flat coordinates: rows a' S (m, nz), l2 / width^2 (m,), one-width starts (nz, m).

    A row's start is the smallest state deviation (each state in units of its range's magnitude)
    that puts the row one limit width beyond its limit: ``x = width D^2 a / (a' D^2 a)``, mapped to
    flat coordinates with S^-1.
    """
    ns = ocp.n_soft_rows
    l2 = float(ocp.options.soft_penalty[1])
    d2 = np.array([max(abs(lo), abs(hi)) if math.isfinite(max(abs(lo), abs(hi))) else 1.0
                   for lo, hi in (sig.range for sig in ocp.system.states)], dtype=float) ** 2
    a = ocp.row_a[:ns]
    width = np.array([Limits.soft_scale(lo, hi) for lo, hi in zip(ocp.row_lo[:ns], ocp.row_hi[:ns], strict=True)],
                     dtype=float)
    x_start = (a * d2).T * (width / np.maximum(np.einsum("ij,ij->i", a * d2, a), 1e-300))
    return a @ S, l2 / width**2, np.linalg.solve(S, x_start)


def _terminal(ocp: FlatOCP, S: np.ndarray, Ad: np.ndarray, Bd: np.ndarray) -> tuple[str, float | None, float,
                                                                                  np.ndarray]:
    """``(terminal_cost, horizon_radius, terminal_rho, Qf)``: ``"auto"`` decided, and the terminal weight.

    ``"auto"`` is ``"bounded_dare"`` where soft rows meet a finite v box and the unconstrained
    horizon law does not stabilize the chain (spectral radius >= 1, :mod:`.terminal`), else
    ``"none"``. A DARE terminal cost adds ``S^-T P S^-1 - Q`` to the given terminal weight: P
    solves the Riccati equation of (Ad, Bd) with the stage cost in flat coordinates
    ``z' Qz z + 2 z' Nz v + v' Rz v`` (the quantities' dbar part is a disturbance and left out), so
    that x_Np's weight is the infinite-horizon cost-to-go (the state cost runs over x_1 .. x_Np).
    ``"bounded_dare"`` puts the soft rows' quadratic penalty in Qz and scales the input weight until
    the tail law stays inside the v box (the factor is ``terminal_rho``).
    """
    o = ocp.options
    radius = None
    cost = o.terminal_cost
    if cost == "auto":
        boxed = bool(np.any(np.isfinite(ocp.v_min)) or np.any(np.isfinite(ocp.v_max)))
        if not (o.soft_constraints and boxed):
            cost = "none"
        else:
            Qz, Rz, Nz = _stage_weights_flat(ocp, S)
            PN = S.T @ (ocp.Q + ocp.Qf) @ S
            radius = horizon_law_radius(Ad, Bd, Qz, Rz, Nz, PN, ocp.Np)
            cost = "bounded_dare" if radius >= 1.0 else "none"
    if cost == "none":
        return cost, radius, 1.0, np.array(ocp.Qf)
    Qz, Rz, Nz = _stage_weights_flat(ocp, S)
    try:
        Si = np.linalg.inv(S)
    except np.linalg.LinAlgError as exc:
        raise ConfigurationError(
            f"MPCDFOptions.terminal_cost={cost!r}: the state map's Jacobian S is singular "
            f"at the operating point ({exc}). Use terminal_cost='none', or a reference where the maps are regular."
        ) from exc
    rho = 1.0
    if cost == "bounded_dare":
        rows, weights, starts = _soft_rows_flat(ocp, S)
        v_half = 0.5 * (ocp.v_max - ocp.v_min)  # inf where a side is unbounded
        P, rho = bounded_cost_to_go(Ad, Bd, Qz, Rz, Nz, rows, weights, v_half, starts)
    else:
        P = dare_cost_to_go(Ad, Bd, Qz, Rz, Nz)
    P = Si.T @ P @ Si - ocp.Q
    return cost, radius, rho, ocp.Qf + 0.5 * (P + P.T)


def _frozen(*arrays: np.ndarray | None) -> None:
    for a in arrays:
        if isinstance(a, np.ndarray):
            a.setflags(write=False)


@dataclasses.dataclass(frozen=True, eq=False)
class CondensedProblem:
    """The constructed problem of an MPC-DF controller (module docstring); frozen, arrays read-only.

    Attributes
    ----------
    ocp : FlatOCP
        What was asked.
    S, Dr : numpy.ndarray
        The inverse state map's Jacobians at ``ocp.x_lin`` (constant for a linear state map).
    M, N, z_offset : numpy.ndarray or None
        ``z = M x + N dbar + z_offset`` for a linear state map; None otherwise (``x_off``: its inverse's
        offset, derived).
    hold : HoldDiscretization
        The chain over one sample at the operating point.
    terminal_cost, horizon_radius, terminal_rho, Qf : str, float or None, float, numpy.ndarray
        The terminal cost in use (``"auto"`` decided), the unconstrained horizon law's spectral
        radius when ``"auto"`` had to decide, the tail law's input-weight factor, and the terminal
        state weight [1/unit(x)^2] including the cost-to-go.
    Qbar, Q3 : numpy.ndarray
        The horizon's state weights (stages 1..Np) and their diagonal blocks.
    varies, residual : bool
        The within-sample feedback depends on (x, u); the steps add the plant's sample along the plan.
    terms : CondensedTerms
        The condensed prediction and cost, scaled.
    lbs, ubs : numpy.ndarray, shape (NU,)
        The scaled v box.
    """

    ocp: FlatOCP
    S: np.ndarray
    Dr: np.ndarray
    M: np.ndarray | None
    N: np.ndarray | None
    z_offset: np.ndarray | None
    hold: HoldDiscretization
    terminal_cost: str
    horizon_radius: float | None
    terminal_rho: float
    Qf: np.ndarray
    Qbar: np.ndarray
    Q3: np.ndarray
    varies: bool
    residual: bool
    terms: CondensedTerms
    lbs: np.ndarray
    ubs: np.ndarray

    def __post_init__(self) -> None:
        _frozen(self.S, self.Dr, self.M, self.N, self.z_offset, self.Qf, self.Qbar, self.Q3, self.lbs, self.ubs,
                *(getattr(self.terms, f.name) for f in dataclasses.fields(CondensedTerms)))

    @functools.cached_property
    def x_off(self) -> np.ndarray | None:
        """A linear state map's offset x0 = -S z_offset (nx,) [unit(x)]: ``x = S z + Dr dbar + x0``, the state at
        z = 0, dbar = 0 (read-only); None for a nonlinear map."""
        if self.M is None:
            return None
        x0 = -(self.S @ self.z_offset)
        x0.setflags(write=False)
        return x0

    @property
    def Dv(self) -> np.ndarray:
        """The decision scaling ``V = Dv Vs`` (NU,) [unit(v)]."""
        return self.terms.Dv

    @property
    def cost_scale(self) -> float:
        """The cost scale c: the QP's cost is ``J / (2 c)``."""
        return self.terms.cost_scale

    def condition_numbers(self) -> dict[str, float]:
        """2-norm condition numbers of the constructed H and its scaled form Hs."""
        return {"cond_H": float(np.linalg.cond(self.terms.H)), "cond_Hs": float(np.linalg.cond(self.terms.Hs))}

    def __repr__(self) -> str:
        c = self.condition_numbers()
        return (f"CondensedProblem({self.ocp.name!r} on {self.ocp.system.name!r}: NU={self.ocp.NU}, "
                f"{self.hold.hold!r}-held prediction, terminal cost {self.terminal_cost!r}, "
                f"cond(Hs) = {c['cond_Hs']:.3g})")


def build_problem(ocp: FlatOCP) -> CondensedProblem:
    """The constructed problem of ``ocp`` (module docstring); raises ConfigurationError where the state
    map is singular or inconsistent at the operating point."""
    o, nx, Np = ocp.options, ocp.nx, ocp.Np
    S, Dr, lin = state_map_linearization(ocp)
    M, N, z_offset = lin if lin is not None else (None, None, None)
    hold = hold_discretization(ocp.maps, o.Ts, o.prediction_hold, ocp.x_lin, np.zeros(ocp.n_dbar), ocp.p, S, Dr)
    terminal_cost, radius, rho, Qf = _terminal(ocp, S, hold.Ad, hold.Bd)
    Qbar = stage_weights(ocp.Q, Qf, Np)
    Q3 = np.stack([Qbar[i * nx : (i + 1) * nx, i * nx : (i + 1) * nx] for i in range(Np)])
    varies = feedback_varies(ocp) if o.hold_update_tol is not None else False
    residual = plans_residual(ocp, varies)
    terms = condense(ocp, hold, S, Dr, Q3, None, residual)
    dv = terms.Dv
    return CondensedProblem(
        ocp=ocp, S=S, Dr=Dr, M=M, N=N, z_offset=z_offset, hold=hold, terminal_cost=terminal_cost,
        horizon_radius=radius, terminal_rho=rho, Qf=Qf, Qbar=Qbar, Q3=Q3, varies=varies, residual=residual,
        terms=terms, lbs=np.tile(ocp.v_min, Np) / dv, ubs=np.tile(ocp.v_max, Np) / dv,
    )
