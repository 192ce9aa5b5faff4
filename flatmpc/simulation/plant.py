"""The plant's one-step CasADi Functions used by the simulator (built once per run).

Call contract
-------------
``make_plant(system, Ts, options)`` returns a :class:`PlantStep` whose ``function`` has the
named inputs below (M = substeps, K = number of derivative orders in the Hermite data, n_dbar
= maps.n_dbar):

=======================  =====================================================  ============
integrator / input_hold  inputs                                                 outputs
=======================  =====================================================  ============
rk4 / zoh                x (nx), u (nu), d_stages (nd, 2M+1), p                 x_next
rk4 / inner_loop         x (nx), v (nu), dbar_stages (n_dbar, 2M+1), p,         x_next, u0,
                         u_hold (nu)                                            held
cvodes / zoh             x (nx), u (nu), d_hermite (nd, 2K), p                  x_next
cvodes / inner_loop      x (nx), v (nu), d_hermite (nd, 2K), p, u_hold (nu)     x_next, u0,
                                                                                held
=======================  =====================================================  ============

``d_stages`` / ``dbar_stages`` hold the disturbance (and, for the inner loop, its derivatives
stacked as ``maps.dbar_names``) at the RK4 stage times t_k + j h/2, j = 0..2M
(:func:`~flatmpc.simulation.integrator.stage_offsets`). ``d_hermite`` holds, per channel, the
derivatives ``d, d', ..., d^(K-1)`` at t_k followed by the same at t_k + Ts; inside the step the
disturbance is the unique polynomial of degree 2K - 1 through them. ``u0`` is the input the
inner loop applies at t_k (logged as the step's input).

The inner loop's singularity guard: wherever the inner loop evaluates ``u = input_map(x, v,
dbar)`` (every RK4 stage, every CVODES right-hand side), a point where the decoupling matrix is
within the controllers' singular tolerance (:class:`~flatmpc.controllers.input_guard.
InputGuard`'s criterion: ``|B|``, or ``|det B| / ||B||_F^(nu-1)`` for several inputs, at or
below ``singular_tol * decoupling_box_max``) or where u is not finite applies ``u_hold``
instead (the simulator passes the controller's own, guarded, input of that sample), before the
actuator limits: the inner loop never applies an infinite input. ``held`` is 1 when ``u0`` is
that hold (the sample itself is singular), else 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial
from typing import Literal

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.simulation.integrator import make_rk4, rk4_symbolic, stage_offsets
from flatmpc.simulation.options import SimulationOptions
from flatmpc.system import FlatSystem

__all__ = ["PlantStep", "hermite_matrix", "make_plant"]


@dataclass(frozen=True, eq=False)
class PlantStep:
    """A compiled plant step and what the simulator must feed it.

    Attributes
    ----------
    function : casadi.Function
        See the module docstring.
    disturbance_input : {"d_stages", "dbar_stages", "d_hermite"}
        Name of the input that carries the disturbance.
    input_name : {"u", "v"}
        Name of the input that carries the controller's output.
    stage_offsets : numpy.ndarray or None
        Times after t_k [s] of the stages (RK4 only).
    hermite_orders : int
        K, the derivative orders per end of the step in ``d_hermite`` (CVODES only, else 0).
    stage_orders : int
        Derivative orders evaluated at the stage times (1 for zoh, maps.n_dbar_orders for the
        inner loop; RK4 only, else 0).
    """

    function: ca.Function
    disturbance_input: Literal["d_stages", "dbar_stages", "d_hermite"]
    input_name: Literal["u", "v"]
    stage_offsets: np.ndarray | None
    hermite_orders: int
    stage_orders: int


def hermite_matrix(K: int) -> np.ndarray:
    """Map from end-point data to polynomial coefficients on the normalised step s in [0, 1].

    With ``a_i = Ts^i d^(i)(t_k)`` and ``b_i = Ts^i d^(i)(t_k + Ts)``, i < K, the coefficients
    ``c = H @ [a; b]`` give ``d(t_k + s Ts) = sum_j c_j s^j``, j < 2K. Shape (2K, 2K).
    """
    n = 2 * K
    A = np.zeros((n, n))
    for i in range(K):
        for j in range(i, n):
            coef = factorial(j) / factorial(j - i)
            A[i, j] = coef * (1.0 if j == i else 0.0)  # at s = 0 only the s^i term survives
            A[K + i, j] = coef  # at s = 1
    return np.linalg.inv(A)


def _hermite_signals(dh: ca.SX | ca.MX, s: ca.SX | ca.MX, Ts: float, K: int, n_orders: int) -> list[ca.SX | ca.MX]:
    """d^(j)(t_k + s Ts) for j < n_orders as (nd, 1) expressions from d_hermite (nd, 2K) (SX or MX)."""
    sym = type(dh)
    H = ca.DM(hermite_matrix(K))
    nd = dh.shape[0]
    scale = ca.DM([Ts**i for i in range(K)] * 2).T  # (1, 2K)
    data = dh * ca.repmat(scale, nd, 1)  # (nd, 2K): a_i, b_i per channel
    coeffs = ca.mtimes(data, H.T)  # (nd, 2K): c_j per channel
    out = []
    n = 2 * K
    for order in range(n_orders):
        powers = []
        for j in range(n):
            if j < order:
                powers.append(0.0)
            else:
                powers.append((factorial(j) / factorial(j - order)) * s ** (j - order))
        basis = ca.vertcat(*[sym(pw) if isinstance(pw, float) else pw for pw in powers])
        out.append(ca.mtimes(coeffs, basis) / Ts**order)
    return out


def _call(fn: ca.Function, args: list[ca.SX | ca.MX]) -> ca.SX | ca.MX:
    res = fn(*args)
    return res[0] if isinstance(res, (tuple, list)) else res


def _saturate(u: ca.SX | ca.MX, limits: tuple[tuple[float, ...], tuple[float, ...]] | None) -> ca.SX | ca.MX:
    """u clipped to the actuator limits inside the step (a NaN stays NaN: the simulator flags it)."""
    if limits is None:
        return u
    lo, hi = ca.DM(list(limits[0])), ca.DM(list(limits[1]))
    return ca.if_else(u != u, u, ca.fmin(ca.fmax(u, lo), hi))


def _guarded_input(
    maps: FlatnessMaps, x: ca.SX | ca.MX, v: ca.SX | ca.MX, dbar: ca.SX | ca.MX, p: ca.SX | ca.MX,
    u_hold: ca.SX | ca.MX, limits: tuple[tuple[float, ...], tuple[float, ...]] | None,
) -> tuple[ca.SX | ca.MX, ca.SX | ca.MX]:
    """``(u, held)``: the input map at (x, v, dbar), or ``u_hold`` where it is singular or not finite,
    saturated (module docstring, the inner loop's singularity guard)."""
    u_map = _call(maps.input_map, [x, v, dbar, p])
    ok = u_map[0] == u_map[0]
    for i in range(int(u_map.numel())):  # every entry a number (not nan) and finite
        ok = ca.logic_and(ok, ca.logic_and(u_map[i] == u_map[i], ca.fabs(u_map[i]) < np.inf))
    ver = maps.verification
    if maps.decoupling is not None and ver is not None and ver.decoupling_varies:
        nb = int(maps.decoupling.size1_in(2))
        B = _call(maps.decoupling, [x, u_map, dbar[:nb], p])
        nu = int(B.size1())
        screen = ca.fabs(B) if nu == 1 else ca.fabs(ca.det(B)) / ca.norm_fro(B) ** (nu - 1)
        ok = ca.logic_and(ok, screen > float(ver.singular_tol * ver.decoupling_box_max))
    u = ca.if_else(ok, u_map, u_hold)
    return _saturate(u, limits), ca.if_else(ok, 0.0, 1.0)


def _inner_rhs(
    system: FlatSystem, maps: FlatnessMaps, limits: tuple[tuple[float, ...], tuple[float, ...]] | None = None
) -> tuple[ca.Function, ca.Function, type]:
    """``f_inner(x, w, dbar, p) -> xdot`` and ``u(x, w, dbar, p) -> (u, held)`` with ``w = [v; u_hold]``
    (u = the guarded input map, module docstring).

    SX when the maps allow it (affine input maps), else MX (e.g. a rootfinder-based input map).
    Also returns the symbol class used.
    """
    nd, nu = system.nd, system.nu
    for sym in (ca.SX, ca.MX):
        try:
            x = sym.sym("x", system.nx)
            w = sym.sym("w", 2 * nu)
            dbar = sym.sym("dbar", maps.n_dbar)
            p = sym.sym("p", system.n_p)
            u, held = _guarded_input(maps, x, w[:nu], dbar, p, w[nu:], limits)
            d = dbar[:nd] if nd else sym(0, 1)
            xdot = _call(system.f, [x, u, d, p])
        except (RuntimeError, NotImplementedError, TypeError) as exc:
            reraise_interrupt(exc)
            if sym is ca.MX:
                raise
            continue
        names = ["x", "w", "dbar", "p"]
        return (
            ca.Function(f"{system.name}_f_inner", [x, w, dbar, p], [xdot], names, ["xdot"]),
            ca.Function(f"{system.name}_u_inner", [x, w, dbar, p], [u, held], names, ["u", "held"]),
            sym,
        )
    raise AssertionError("unreachable")  # pragma: no cover


def make_plant(system: FlatSystem, Ts: float, options: SimulationOptions) -> PlantStep:
    """Build the plant step for ``options.integrator`` and ``options.input_hold`` (module docstring).

    Raises
    ------
    ConfigurationError
        The maps do not belong to a system with the same dimensions.
    """
    maps = options.maps
    inner = options.input_hold == "inner_loop"
    if inner:
        assert maps is not None  # guaranteed by SimulationOptions
        if (maps.system.nx, maps.system.nu, maps.system.nd, maps.system.n_p) != (
            system.nx, system.nu, system.nd, system.n_p
        ):
            raise ConfigurationError(
                f"SimulationOptions.maps were derived for system {maps.system.name!r} "
                f"(nx, nu, nd, np = {maps.system.nx}, {maps.system.nu}, {maps.system.nd}, {maps.system.n_p}), "
                f"not for {system.name!r} ({system.nx}, {system.nu}, {system.nd}, {system.n_p}). "
                "Derive the maps of the simulated system."
            )
    if options.integrator == "rk4":
        M = options.substeps
        offs = stage_offsets(Ts, M)
        if not inner:
            return PlantStep(make_rk4(system, Ts, M), "d_stages", "u", offs, 0, 1)
        assert maps is not None
        f_x, f_u, sym = _inner_rhs(system, maps, options.input_limits)
        x = sym.sym("x", system.nx)
        v = sym.sym("v", system.nu)
        ds = sym.sym("dbar_stages", maps.n_dbar, 2 * M + 1)
        p = sym.sym("p", system.n_p)
        uh = sym.sym("u_hold", system.nu)
        w = ca.vertcat(v, uh)
        xn = rk4_symbolic(f_x, x, w, ds, p, Ts, M)
        u0, held = f_u(x, w, ds[:, 0], p)
        fn = ca.Function(
            f"{system.name}_plant_step_inner", [x, v, ds, p, uh], [xn, u0, held],
            ["x", "v", "dbar_stages", "p", "u_hold"], ["x_next", "u0", "held"],
        )
        return PlantStep(fn, "dbar_stages", "v", offs, 0, maps.n_dbar_orders)
    # --- CVODES with a Hermite disturbance inside the step
    K = max(3, maps.n_dbar_orders if (inner and maps is not None) else 1)
    nd = system.nd
    for sym in (ca.SX, ca.MX):
        try:
            x = sym.sym("x", system.nx)
            w = sym.sym("w", system.nu)  # u (zoh) or v (inner loop)
            uh = sym.sym("u_hold", system.nu if inner else 0)
            dh = sym.sym("d_hermite", nd, 2 * K)
            p = sym.sym("p", system.n_p)
            tau = sym.sym("t")
            s = tau / Ts
            n_orders = maps.n_dbar_orders if (inner and maps is not None) else 1
            sig = _hermite_signals(dh, s, Ts, K, n_orders) if nd else [sym(0, 1)] * max(n_orders, 1)
            d = sig[0]
            if inner:
                assert maps is not None
                dbar = ca.vertcat(*sig)
                u = _guarded_input(maps, x, w, dbar, p, uh, options.input_limits)[0]
            else:
                u = w
            ode = _call(system.f, [x, u, d, p])
            pp = ca.vertcat(w, ca.vec(dh), p, uh)
            integ = ca.integrator(
                f"{system.name}_cvodes", "cvodes", {"x": x, "p": pp, "t": tau, "ode": ode}, 0.0, Ts,
                {"abstol": options.atol, "reltol": options.rtol, "max_num_steps": 100000,
                 "show_eval_warnings": False},  # a non-finite state is the simulator's DivergenceError
            )
            break
        except (RuntimeError, NotImplementedError, TypeError) as exc:
            reraise_interrupt(exc)
            if sym is ca.MX:
                raise
    X = ca.MX.sym("x", system.nx)
    W = ca.MX.sym("v" if inner else "u", system.nu)
    DH = ca.MX.sym("d_hermite", nd, 2 * K)
    P = ca.MX.sym("p", system.n_p)
    UH = ca.MX.sym("u_hold", system.nu if inner else 0)
    xf = integ(x0=X, p=ca.vertcat(W, ca.vec(DH), P, UH))["xf"]
    outs, onames = [xf], ["x_next"]
    ins, inames = [X, W, DH, P], ["x", "v" if inner else "u", "d_hermite", "p"]
    if inner:
        assert maps is not None
        d0 = ca.vertcat(*[DH[:, j] for j in range(maps.n_dbar_orders)]) if nd else ca.MX(0, 1)
        outs += list(_guarded_input(maps, X, W, d0, P, UH, options.input_limits))
        onames += ["u0", "held"]
        ins.append(UH)
        inames.append("u_hold")
    fn = ca.Function(
        f"{system.name}_plant_step_cvodes", ins, outs, inames, onames
    )
    return PlantStep(fn, "d_hermite", "v" if inner else "u", None, K, 0)
