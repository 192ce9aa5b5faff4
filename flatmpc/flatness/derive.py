"""Automatic derivation of the flatness maps of a :class:`~flatmpc.system.FlatSystem`.

Call contract
-------------
``derive_flatness(system, *, box=None, n_samples=None, seed=0, tol=1e-8, singular_tol=1e-6,
singular_starts=8, cancel_tol=1e-9, dynamic_extension=None) -> FlatnessMaps`` (shapes of z, v,
dbar and the maps: :mod:`flatmpc.flatness.maps`).

Method
------
1. The outputs' derivative chains and relative degrees (:mod:`flatmpc.flatness.chain`): u counts
   as present in a derivative by its value on the box, so input terms that cancel algebraically
   (momentum outputs, combinations of states) do not end the chain early.
2. Static-feedback flatness through y requires ``sum(r_i) == nx`` and a decoupling matrix
   ``dy^(r)/du`` of full structural rank, nonsingular at some sample; otherwise
   :class:`~flatmpc.errors.NotFlatError`.
3. ``z`` stacks ``y_i, ..., y_i^(r_i - 1)`` per output; ``v_i = y_i^(r_i)``; ``dbar`` stacks
   ``d, d', ..., d^(m)`` (derivative-major) with m the highest order that appears in z or v.
4. ``from_flat`` inverts ``to_flat``: exactly when dz/dx does not depend on x (``"linear"``:
   ``x = S(p) z + Dr(p) dbar + x0(p)``, x0 a constant offset such as an ambient temperature's;
   ``"affine"``: coefficients depending on dbar), otherwise
   (``"nonlinear"``) block by block in block-triangular order (:mod:`flatmpc.flatness.inverse`:
   linear blocks exactly, scalar blocks by a bracketed Newton written as SX, other blocks by
   Newton along a homotopy from the box's centre). ``input_map`` solves ``y^(r)(x, u, dbar) = v``
   for u: exactly for control-affine systems (``"affine"``), otherwise the same way.
5. Verification (:mod:`flatmpc.flatness.verify`) at scrambled Sobol points of the box, as many as
   :func:`~flatmpc.flatness.sampling.default_sample_count` gives for its dimension unless
   ``n_samples`` says otherwise: round trips (no solution, another branch), a local search for the
   worst point, the decoupling matrix's rank and its singular set.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, NameClashError, NotFlatError
from flatmpc.flatness.chain import output_chain
from flatmpc.flatness.inverse import solve_equations
from flatmpc.flatness.maps import FlatnessMaps, MapKind
from flatmpc.flatness.sampling import box_ranges, default_sample_count, sobol_points
from flatmpc.flatness.verify import MapFunctions, verify_maps
from flatmpc.system import FlatSystem

__all__ = ["derive_flatness"]


def _col(syms: list[ca.SX]) -> ca.SX:
    return ca.vertcat(*syms) if syms else ca.SX(0, 1)


def _not_flat_message(system: FlatSystem, rel: list[int] | tuple[int, ...]) -> str:
    nx = system.nx
    parts = []
    for name, r in zip(system.output_names, rel, strict=True):
        if r < 0:
            parts.append(f"output {name!r} never depends on the input within nx = {nx} derivatives")
        else:
            parts.append(f"output {name!r} has relative degree {r}")
    head = ", ".join(parts)
    total = sum(r for r in rel if r > 0)
    if len(rel) == 1 and rel[0] > 0:
        head += f" but the system has {nx} states"
    return (
        f"{head}: not flat through this output with static feedback (sum of relative degrees {total} != "
        f"nx = {nx}; input terms that cancel algebraically were recognised on the box). Choose an output whose "
        "relative degree equals nx (sum over outputs for several inputs): flatmpc.analyze(system) "
        "(or `flatmpc analyze MODEL`) tells whether the system is static feedback linearizable and computes a flat "
        "output of its linearization; a flat output has nx - 1 (one input) derivatives free of the input, e.g. for "
        "two masses coupled by springs their momentum-weighted position m1*x1 + m2*x2."
    )


def derive_flatness(
    system: FlatSystem,
    *,
    box: Mapping[str, tuple[float, float]] | None = None,
    n_samples: int | None = None,
    seed: int = 0,
    tol: float = 1e-8,
    singular_tol: float = 1e-6,
    singular_starts: int = 8,
    cancel_tol: float = 1e-9,
    dynamic_extension: Mapping[str, int] | None = None,
) -> FlatnessMaps:
    """Derive the flatness maps of ``system`` through its flat output.

    Parameters
    ----------
    system : FlatSystem
        The system and its candidate flat output (ny == nu).
    box : mapping of name to (low, high), optional
        Sampling box for the numerical tests and checks, overriding ``Signal.range`` for states,
        inputs, disturbances and dbar derivative names (``zr_d1``; default: the disturbance's own
        range), in the signals' units (per s^j for the j-th derivative).
    n_samples : int, optional
        Number of Sobol verification points (default: 128 per box dimension, a power of two
        between 1024 and 8192).
    seed : int
        Seed of the sampling.
    tol : float
        Relative round-trip tolerance for ``Verification.passed``.
    singular_tol : float
        The box contains a singular point of the decoupling matrix when the smallest ``|det|``
        (one input; several: smallest singular value) found in it is at most this fraction of
        the largest sampled value (``Verification.singular_point``; verification then fails).
    singular_starts : int
        Number of starts of the nlpsol search for the singular set.
    cancel_tol : float
        An input coefficient of an output derivative at most this fraction of the size of its
        terms at every test point counts as cancelled (:mod:`flatmpc.flatness.chain`).
    dynamic_extension : mapping of input name to int, optional
        Prolong these inputs so many times first (each becomes a state; its derivative the new
        input): the maps are those of the extended system
        (:func:`flatmpc.flatness.extension.extend_system`, suggested by ``flatmpc.analyze``).

    Returns
    -------
    FlatnessMaps

    Raises
    ------
    NotFlatError
        An output never depends on u within nx derivatives, the relative degrees do not sum to
        nx, or the decoupling matrix is structurally singular or singular at every sample.
    NameClashError
        A generated derivative name (``<d>_d1``) is already used by a symbol of the system.
    UnknownOptionError
        ``box`` names a signal that does not exist.
    ConfigurationError
        ``n_samples``, ``tol``, ``cancel_tol`` or a box entry is invalid.
    """
    t_start = time.perf_counter()
    if not isinstance(system, FlatSystem):
        raise ConfigurationError(
            f"derive_flatness: expected a flatmpc.FlatSystem, received {type(system).__name__}. "
            "Build one with FlatSystem(...) or load_model(...).system."
        )
    if n_samples is not None and (isinstance(n_samples, bool) or int(n_samples) != n_samples or n_samples < 1):
        raise ConfigurationError(
            f"derive_flatness: n_samples must be a positive integer or None (the default count), received {n_samples}."
        )
    if not (np.isfinite(tol) and tol > 0):
        raise ConfigurationError(f"derive_flatness: tol must be finite and > 0, received {tol}.")
    if not (np.isfinite(cancel_tol) and 0 < cancel_tol < 1):
        raise ConfigurationError(f"derive_flatness: cancel_tol must be in (0, 1), received {cancel_tol}.")
    if dynamic_extension:
        from flatmpc.flatness.extension import extend_system

        system = extend_system(system, dynamic_extension)
    nx, nu = system.nx, system.nu
    x, u, p = system.x, system.u, system.p

    # 1. chains and relative degrees
    chain = output_chain(system, box, seed=seed, cancel_tol=cancel_tol)
    rel = list(chain.relative_degrees)
    if any(r < 0 for r in rel) or sum(rel) != nx:
        raise NotFlatError(_not_flat_message(system, rel), tuple(rel), nx)
    z_expr = ca.vertcat(*[e for c in chain.chains for e in c])
    v_expr = chain.v_expr
    dbar, dbar_names, n_orders = chain.dbar, chain.dbar_names, chain.n_dbar_orders
    used = set(system.state_names + system.input_names + system.parameter_names + tuple(system.output_names))
    for n in dbar_names[system.nd:]:
        if n in used:
            raise NameClashError(
                f"the disturbance derivative {n!r} (generated name) is already used by a symbol of "
                f"{system.name!r}; rename that symbol (names ending in _d<k> are reserved for derivatives)."
            )
    z_names = tuple(
        (name if j == 0 else f"{name}_d{j}") for name, r in zip(system.output_names, rel, strict=True) for j in range(r)
    )
    v_names = tuple(f"{name}_d{r}" for name, r in zip(system.output_names, rel, strict=True))

    # 2. decoupling matrix, structurally (numerically in the verification)
    Bdec = chain.decoupling
    if ca.sprank(Bdec.sparsity()) < nu:
        raise NotFlatError(
            f"the decoupling matrix dy^(r)/du (outputs {list(system.output_names)} x inputs "
            f"{list(system.input_names)}) is structurally singular (structural rank "
            f"{ca.sprank(Bdec.sparsity())} < nu = {nu}): the inputs do not act independently on the outputs' "
            "highest derivatives. Choose outputs whose highest derivatives depend on different inputs, or a dynamic "
            "extension (flatmpc.analyze(system) suggests one).",
            tuple(rel),
            nx,
        )
    f_dec = ca.Function(f"{system.name}_decoupling", [x, u, dbar, p], [Bdec], ["x", "u", "dbar", "p"], ["Bdec"])

    # 3. functions
    ranges = box_ranges(system, dbar_names, box)
    z_sym = _col([ca.SX.sym(n) for n in z_names])
    v_sym = _col([ca.SX.sym(n) for n in v_names])
    to_flat = ca.Function(f"{system.name}_to_flat", [x, dbar, p], [z_expr], ["x", "dbar", "p"], ["z"])
    flat_input = ca.Function(f"{system.name}_flat_input", [x, u, dbar, p], [v_expr], ["x", "u", "dbar", "p"], ["v"])
    state = _state_map(system, z_expr, z_sym, dbar, dbar_names, ranges)
    state_kind, from_flat, linear_state_map, state_note, state_explicit = state
    input_kind, input_map, input_note, input_explicit = _input_map(system, v_expr, v_sym, dbar, dbar_names, ranges)

    # the implicit function's derivatives, dx/dz = (dz/dx)^-1 at x = from_flat(z): exact for every kind of
    # inverse, and not finite where dz/dx is singular
    zm, dm, pm = ca.MX.sym("z", nx), ca.MX.sym("dbar", dbar.numel()), ca.MX.sym("p", system.n_p)
    xm = from_flat(zm, dm, pm)
    jac_fun = ca.Function("to_flat_jacobians", [x, dbar, p], [ca.jacobian(z_expr, x), ca.jacobian(z_expr, dbar)])
    Jx_m, Jd_m = jac_fun(xm, dm, pm)
    S_m = ca.solve(Jx_m, ca.MX.eye(nx))
    from_flat_lin = ca.Function(
        f"{system.name}_from_flat_linearization",
        [zm, dm, pm],
        [xm, S_m, -ca.mtimes(S_m, Jd_m)],
        ["z", "dbar", "p"],
        ["x", "S", "Dr"],
    )

    # Brunovsky chains
    A = np.zeros((nx, nx))
    B = np.zeros((nx, nu))
    start = 0
    for i, r in enumerate(rel):
        for j in range(r - 1):
            A[start + j, start + j + 1] = 1.0
        B[start + r - 1, i] = 1.0
        start += r

    # 5. verification
    dim = nx + nu + len(dbar_names)
    n_points = default_sample_count(dim) if n_samples is None else int(n_samples)
    verification = verify_maps(
        MapFunctions(to_flat, from_flat, flat_input, input_map, f_dec, Bdec, dbar),
        system, ranges, dbar_names, n_points, int(seed), float(tol), float(singular_tol), int(singular_starts),
        tuple(rel),
    )
    return FlatnessMaps(
        system=system,
        relative_degrees=tuple(rel),
        n_dbar_orders=n_orders,
        dbar_names=dbar_names,
        z_names=z_names,
        v_names=v_names,
        dbar=dbar,
        z_expr=z_expr,
        v_expr=v_expr,
        to_flat=to_flat,
        from_flat=from_flat,
        input_map=input_map,
        flat_input=flat_input,
        state_map_kind=state_kind,
        input_map_kind=input_kind,
        A=A,
        B=B,
        verification=verification,
        decoupling=f_dec,
        linear_state_map=linear_state_map,
        from_flat_linearization=from_flat_lin,
        state_map_note=state_note,
        input_map_note=input_note,
        derivation_seconds=time.perf_counter() - t_start,
        state_map_explicit=state_explicit,
        input_map_explicit=input_explicit,
        cancellations=chain.cancellations,
    )


def _free_by_value(
    M: ca.SX, syms: ca.SX, system: FlatSystem, dbar: ca.SX, dbar_names: tuple[str, ...],
    ranges: Mapping[str, tuple[float, float]], seed: int = 0, rtol: float = 1e-9, n: int = 256,
) -> bool:
    """Whether ``M`` does not depend on ``syms`` by value on the box (it may still do so symbolically).

    M is evaluated at Sobol points of (x, u, dbar) and again with ``syms`` at the box's centre; the
    two agree to ``rtol`` times M's largest entry when the dependence cancels algebraically (cubic
    spring terms of two bodies cancelling in a momentum output's derivatives).
    """
    if not ca.depends_on(M, syms):
        return True
    names = system.state_names + system.input_names + dbar_names
    w = ca.vertcat(system.x, system.u, dbar)
    W = sobol_points(names, ranges, n, seed)
    centre = _box(names, ranges)[2]
    mask = np.array([bool(ca.depends_on(syms, w[i])) for i in range(w.numel())])
    Wc = np.where(mask[:, None], centre[:, None], W)
    f = ca.Function("by_value", [w, system.p], [ca.vec(M)]).map(n)
    P = np.tile(system.p_default[:, None], (1, n))
    a, b = np.asarray(f(W, P), dtype=float), np.asarray(f(Wc, P), dtype=float)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return False
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))), 1e-300)
    return bool(np.max(np.abs(a - b)) <= rtol * scale)


def _at_centre(M: ca.SX, syms: ca.SX, names: tuple[str, ...], ranges: Mapping[str, tuple[float, float]]) -> ca.SX:
    return ca.substitute(M, syms, ca.DM(_box(names, ranges)[2]))


def _zero_by_value(e: ca.SX, system: FlatSystem) -> bool:
    """Whether ``e(p)`` is zero: symbolically, or at the default parameters to rounding."""
    e = ca.simplify(e)
    if all(e[i].is_zero() for i in range(e.numel())):
        return True
    if ca.depends_on(e, ca.vertcat(system.x, system.u)):
        return False
    val = np.asarray(ca.Function("g0", [system.p], [e])(system.p_default), dtype=float)
    return bool(np.all(np.abs(val) <= 1e-12))


def _box(names: tuple[str, ...], ranges: Mapping[str, tuple[float, float]]) -> tuple[np.ndarray, ...]:
    lo = np.array([ranges[n][0] for n in names], dtype=float)
    hi = np.array([ranges[n][1] for n in names], dtype=float)
    return lo, hi, 0.5 * (lo + hi)


def _offset_text(x0: ca.SX, system: FlatSystem) -> str:
    """The state map's offset x0(p) at the default parameters, as a comma-separated list."""
    val = np.asarray(ca.Function("x0", [system.p], [ca.densify(x0)])(system.p_default), dtype=float).ravel()
    return ", ".join(f"{v:.4g}" for v in val)


def _state_map(
    system: FlatSystem, z_expr: ca.SX, z_sym: ca.SX, dbar: ca.SX, dbar_names: tuple[str, ...],
    ranges: Mapping[str, tuple[float, float]],
) -> tuple[MapKind, ca.Function, ca.Function | None, str, bool]:
    """Invert ``z = to_flat(x, dbar, p)`` for x: kind, from_flat, linear_state_map, note, explicit."""
    x, p = system.x, system.p
    xd = ca.vertcat(x, dbar)
    Jx = ca.jacobian(z_expr, x)
    Jd = ca.jacobian(z_expr, dbar)
    name = f"{system.name}_from_flat"
    if _free_by_value(Jx, x, system, dbar, dbar_names, ranges):
        Jx = _at_centre(Jx, x, system.state_names, ranges)  # the same values, without the cancelling x terms
        if ca.depends_on(Jd, xd) and _free_by_value(Jd, xd, system, dbar, dbar_names, ranges):
            Jd = _at_centre(Jd, xd, system.state_names + dbar_names, ranges)
        # z = Jx x + g(dbar, p), g taken at the box's centre: where dz/dx is constant only by value on the box
        # (a saturated tanh), the offset at x = 0 outside it would be another one; exact maps give the same g
        x_c = ca.DM(_box(system.state_names, ranges)[2])
        g = ca.simplify(ca.substitute(z_expr - ca.mtimes(Jx, x), x, x_c))
        x_expr = ca.simplify(ca.solve(Jx, z_sym - g))
        from_flat = ca.Function(name, [z_sym, dbar, p], [x_expr], ["z", "dbar", "p"], ["x"])
        g0 = ca.substitute(g, dbar, ca.SX.zeros(dbar.numel()))
        coefficients_vary = bool(ca.depends_on(ca.vertcat(ca.vec(Jx), ca.vec(Jd)), xd))
        if not coefficients_vary:
            S = ca.solve(Jx, ca.SX.eye(system.nx))
            # g0 is to_flat at the box's centre minus dz/dx there: its rounding is that of those terms, and an
            # entry within it is 0 (at every p: a parameter that is 0 by default may be dispersed)
            g0 = ca.if_else(ca.fabs(g0) <= 64.0 * float(np.finfo(float).eps) * ca.fabs(ca.mtimes(Jx, x_c)), 0.0, g0)
            no_offset = _zero_by_value(g0, system)
            x0 = ca.simplify(-ca.mtimes(S, g0))
            lin = ca.Function(f"{system.name}_linear_state_map", [p], [ca.simplify(S), ca.simplify(-S @ Jd), x0],
                              ["p"], ["S", "Dr", "x0"])
            if no_offset:
                return "linear", from_flat, lin, "exact: x = S z + Dr dbar with S = (dz/dx)^-1, Dr = -S dz/ddbar.", True
            return "linear", from_flat, lin, (
                "exact: x = S z + Dr dbar + x0 with S = (dz/dx)^-1, Dr = -S dz/ddbar and the constant offset "
                f"x0 = -S g(0, p) = [{_offset_text(x0, system)}] (a constant term of the dynamics, e.g. an ambient "
                "temperature: z = 0 is x = x0)."), True
        note = ("exact: dz/dx does not depend on x, x = (dz/dx)^-1 (z - g(dbar, p)), "
                "g = to_flat(x_c, dbar, p) - (dz/dx) x_c (x_c the box's centre), with coefficients that depend on "
                "dbar, not x = S z + Dr dbar + x0, so MPC-DF treats it as a nonlinear state map.")
        return "affine", from_flat, None, note, True
    lo, hi, nom = _box(system.state_names, ranges)
    d_c = _box(dbar_names, ranges)[2]
    z_c = np.asarray(ca.Function("z_c", [x, dbar, p], [z_expr])(nom, d_c, system.p_default), dtype=float)
    inv = solve_equations(z_expr - z_sym, x, [z_sym, dbar, p], ["z", "dbar", "p"], lo, hi, nom, name, "x",
                          arg_values=[z_c, d_c, system.p_default])
    note = f"{inv.method} of to_flat(x, dbar, p) = z; NaN where it finds no solution."
    return "nonlinear", inv.function, None, note, inv.explicit


def _input_map(
    system: FlatSystem, v_expr: ca.SX, v_sym: ca.SX, dbar: ca.SX, dbar_names: tuple[str, ...],
    ranges: Mapping[str, tuple[float, float]],
) -> tuple[MapKind, ca.Function, str, bool]:
    """Solve ``flat_input(x, u, dbar, p) = v`` for u: kind, input_map, note, explicit."""
    x, u, p = system.x, system.u, system.p
    Bdec = ca.jacobian(v_expr, u)
    name = f"{system.name}_input_map"
    if _free_by_value(Bdec, u, system, dbar, dbar_names, ranges):
        Bdec = _at_centre(Bdec, u, system.input_names, ranges)
        u_c = ca.DM(_box(system.input_names, ranges)[2])  # the offset at the box's centre, as the state map's
        a = ca.simplify(ca.substitute(v_expr - ca.mtimes(Bdec, u), u, u_c))
        u_expr = ca.simplify(ca.solve(Bdec, v_sym - a))
        fun = ca.Function(name, [x, v_sym, dbar, p], [u_expr], ["x", "v", "dbar", "p"], ["u"])
        note = ("exact (control-affine): u = Bdec(x, dbar)^-1 (v - a(x, dbar)), a = flat_input - Bdec u at the box's "
                "centre u_c.")
        return "affine", fun, note, True
    lo, hi, nom = _box(system.input_names, ranges)
    x_c, d_c = _box(system.state_names, ranges)[2], _box(dbar_names, ranges)[2]
    v_c = np.asarray(ca.Function("v_c", [x, u, dbar, p], [v_expr])(x_c, nom, d_c, system.p_default), dtype=float)
    inv = solve_equations(v_expr - v_sym, u, [x, v_sym, dbar, p], ["x", "v", "dbar", "p"], lo, hi, nom, name, "u",
                          arg_values=[x_c, v_c, d_c, system.p_default])
    return "nonlinear", inv.function, f"{inv.method} of flat_input(x, u, dbar, p) = v; NaN where none.", inv.explicit
