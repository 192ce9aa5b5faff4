"""Weighted named quantities of MPC-DF as affine maps of the flat coordinates.

Call contract
-------------
``Cz, Cv, Cd, q0 = flat_quantity_matrices(system, maps, names, p)`` composes each named
quantity q(x, u, d) with ``x = from_flat(z, dbar)`` and ``u = input_map(x, v, dbar)`` and
returns ``q = q0 + Cz z + Cv v + Cd dbar``, or raises ConfigurationError naming the quantity
that is not affine in (z, v, dbar) (no silent linearization). Called once, in the
controller's constructor.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError, reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.system import FlatSystem

__all__ = ["flat_quantity_matrices"]

def flat_quantity_matrices(
    system: FlatSystem,
    maps: FlatnessMaps,
    names: Sequence[str],
    p: np.ndarray | None = None,
    *,
    v_scale: np.ndarray | None = None,
    n_samples: int = 16,
    seed: int = 0,
    rtol: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Named quantities as affine functions of the flat coordinates: ``q = q0 + Cz z + Cv v + Cd dbar``.

    The quantity ``q(x, u, d)`` of the system is composed with ``x = from_flat(z, dbar)`` and
    ``u = input_map(x, v, dbar)`` (d = the first nd entries of dbar) and differentiated with
    respect to (z, v, dbar). The Jacobian is accepted as constant when it is so symbolically or,
    failing that (CasADi does not cancel e.g. the spring force that enters u and leaves the
    chassis acceleration), when it is constant at ``n_samples`` random points: x in the states'
    ranges, v in ``+-v_scale``, dbar in the disturbance's range, z = to_flat(x, dbar). A quantity
    is rejected when ``max_i |J_i - J_0| s <= rtol * |J_0| s`` fails, with s the columns' sampled
    magnitudes (each variable's contribution to q over the samples, so the test has the unit of q).

    Parameters
    ----------
    system : FlatSystem
        The system with the named quantities.
    maps : FlatnessMaps
        Its flatness maps; from_flat and input_map must accept CasADi symbols (explicit maps).
    names : sequence of str
        Quantity names, in the order of the returned rows.
    p : numpy.ndarray, optional
        Parameters (default ``system.p_default``).
    v_scale : numpy.ndarray, shape (nu,), optional
        Magnitude of v for the samples [unit(v)] (default 1).
    n_samples, seed : int
        Sample points of the constancy check and the seed of their generator.
    rtol : float
        Relative tolerance of the constancy check.

    Returns
    -------
    Cz : numpy.ndarray, shape (nq, nz)
        [unit(q)/unit(z)].
    Cv : numpy.ndarray, shape (nq, nu)
    Cd : numpy.ndarray, shape (nq, n_dbar)
    q0 : numpy.ndarray, shape (nq,)
        The quantities at z = 0, v = 0, dbar = 0 [unit(q)].

    Raises
    ------
    UnknownOptionError
        A name is not one of ``system.quantity_names``.
    ConfigurationError
        A quantity is not affine in (z, v, dbar) (the message names it and the measured
        variation), depends on d while dbar does not hold d, or the maps are not explicit.
    """
    qnames = system.quantity_names
    idx = []
    for k in names:
        if k not in qnames:
            raise UnknownOptionError("quantity", k, qnames)
        idx.append(qnames.index(k))
    nx, nu, nd, nb = system.nx, system.nu, system.nd, maps.n_dbar
    nq = len(idx)
    pv = system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
    if nq == 0:
        return np.zeros((0, nx)), np.zeros((0, nu)), np.zeros((0, nb)), np.zeros(0)
    z, v, d = ca.SX.sym("z", nx), ca.SX.sym("v", nu), ca.SX.sym("dbar", nb)
    try:
        x = maps.from_flat(z, d, ca.DM(pv))
        u = maps.input_map(x, v, d, ca.DM(pv))
    except (RuntimeError, NotImplementedError, TypeError) as exc:
        reraise_interrupt(exc)
        raise ConfigurationError(
            f"quantity weights need explicit state and input maps (the {maps.state_map_kind} state map and "
            f"{maps.input_map_kind} input map of {system.name!r} cannot take CasADi symbols: {exc}). "
            "Weight the states instead, or use NMPC."
        ) from exc
    d_sym = ca.SX.sym("d", nd)
    q = system.quantities_function(x, u, d_sym, ca.DM(pv))[idx]
    if nd:
        if nb >= nd:
            q = ca.substitute(q, d_sym, d[:nd])
        else:
            for r in range(nq):
                if ca.depends_on(q[r], d_sym):
                    raise ConfigurationError(
                        f"quantity {names[r]!r} depends on the disturbance, which the flat coordinates of "
                        f"{system.name!r} do not carry (n_dbar = 0). Drop its weight."
                    )
            q = ca.substitute(q, d_sym, ca.DM.zeros(nd))
    w = ca.vertcat(z, v, d)
    J = ca.jacobian(q, w)
    f = ca.Function("flat_quantities", [w], [q, J])
    q0, J0 = (np.array(a, dtype=float) for a in f(np.zeros(w.numel())))
    q0 = q0.reshape(-1)
    J0 = J0.reshape(nq, w.numel())
    sampled = [r for r in range(nq) if ca.depends_on(J[r, :], w)]
    if sampled:
        rng = np.random.default_rng(seed)
        lo = np.array([s_.range[0] for s_ in system.states])
        hi = np.array([s_.range[1] for s_ in system.states])
        dmag = np.array([max(abs(s_.range[0]), abs(s_.range[1])) for s_ in system.disturbances]) if nd else np.zeros(0)
        vmag = np.ones(nu) if v_scale is None else np.asarray(v_scale, dtype=float).reshape(nu)
        W = np.zeros((n_samples, w.numel()))
        for i in range(n_samples):
            xi = rng.uniform(lo, hi)
            di = rng.uniform(-1.0, 1.0, nb) * np.tile(dmag, nb // nd) if nb else np.zeros(0)
            zi = np.array(maps.to_flat(xi, di, pv), dtype=float).reshape(-1)
            W[i] = np.concatenate([zi, rng.uniform(-1.0, 1.0, nu) * vmag, di])
        scale = np.max(np.abs(W), axis=0)
        scale[scale == 0] = 1.0
        ref = np.abs(J0) @ scale
        for r in sampled:
            dev = max(float(np.max(np.abs(np.array(f(Wi)[1], dtype=float).reshape(nq, -1)[r] - J0[r]) * scale))
                      for Wi in W)
            if not dev <= rtol * ref[r]:
                raise ConfigurationError(
                    f"MPC-DF: quantity {names[r]!r} is not linear in the flat coordinates (z, v, dbar): its Jacobian "
                    f"varies by {dev:.3g} {system.quantities[idx[r]].unit} over the sampled range against "
                    f"{ref[r]:.3g} (relative tolerance {rtol:g}). The condensed QP weighs only quantities that are; "
                    "drop its weight, weigh it in NMPC, or express it through states."
                )
    return J0[:, :nx].copy(), J0[:, nx : nx + nu].copy(), J0[:, nx + nu :].copy(), q0
