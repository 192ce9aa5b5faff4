"""Automatic derivation of the flatness maps of a :class:`~flatmpc.system.FlatSystem`.

Call contract
-------------
``derive_flatness(system, *, box=None, n_samples=64, seed=0, tol=1e-8) -> FlatnessMaps``
(shapes of z, v, dbar and the maps: :mod:`flatmpc.flatness.maps`).

Method
------
1. Each output ``y_i`` is differentiated along the dynamics. The time derivative of an
   expression ``e(x, dbar, p)`` is ``de/dx f(x, u, d, p) + sum_j de/d(d^(j)) d^(j+1)``; the
   derivatives ``d^(j)`` of the disturbance are new SX symbols named ``<d>_d1``, ``<d>_d2``, ...
   The relative degree ``r_i`` is the first order whose derivative depends (structurally,
   ``casadi.depends_on``) on u; the search stops at order nx.
2. Static-feedback flatness through y requires ``sum(r_i) == nx`` and a nonsingular decoupling
   matrix ``dy^(r)/du`` (structurally, and numerically at sample points); otherwise
   :class:`~flatmpc.errors.NotFlatError`.
3. ``z`` stacks ``y_i, ..., y_i^(r_i - 1)`` per output; ``v_i = y_i^(r_i)``; ``dbar`` stacks
   ``d, d', ..., d^(m)`` (derivative-major) with m the highest order that appears in z or v.
4. ``from_flat`` inverts ``to_flat``: exactly (``"linear"``: ``x = S(p) z + Dr(p) dbar``;
   ``"affine"``: dz/dx independent of x, coefficients depending on dbar) or with a CasADi Newton
   rootfinder seeded from the inverse of the linearization at the nominal state
   (``"nonlinear"``). ``input_map`` solves ``y^(r)(x, u, dbar) = v`` for u: exactly for
   control-affine systems (``"affine"``), otherwise with Newton seeded from the linearization at
   the nominal input.
5. Verification at ``n_samples`` uniform random points of the box: state and input round trips
   and the decoupling matrix's rank and condition number. When the decoupling matrix depends on
   (x, u, dbar), its singular set is searched for in the box: IPOPT (CasADi ``nlpsol``) minimises
   ``det^2`` over the box from the ``singular_starts`` samples where ``|det|`` is smallest (and,
   for one input, the sampled sign changes of det prove a zero inside a connected box). The
   smallest value found, its ratio to the largest sampled value and, when the ratio is at most
   ``singular_tol``, the point are reported (``Verification``); such a box fails verification.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, NameClashError, NotFlatError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps, MapKind, Verification
from flatmpc.system import FlatSystem

__all__ = ["derive_flatness"]

_NEWTON_OPTS = {"abstol": 1e-13, "abstolStep": 1e-13, "max_iter": 60, "error_on_fail": True}


def _col(syms: list[ca.SX]) -> ca.SX:
    return ca.vertcat(*syms) if syms else ca.SX(0, 1)


class _Differentiator:
    """Time derivatives along ``x' = f`` with lazily created disturbance-derivative symbols."""

    def __init__(self, system: FlatSystem) -> None:
        self.system = system
        self.orders: list[ca.SX] = [system.d] if system.nd else []

    def order(self, j: int) -> ca.SX:
        """The symbols of d^(j), shape (nd, 1), created on first use."""
        while len(self.orders) <= j:
            k = len(self.orders)
            self.orders.append(_col([ca.SX.sym(f"{n}_d{k}") for n in self.system.disturbance_names]))
        return self.orders[j]

    def ddt(self, e: ca.SX) -> ca.SX:
        """d/dt e(x, dbar, p) along the dynamics (may depend on u)."""
        out = ca.jtimes(e, self.system.x, self.system.f_expr)
        for j in range(len(self.orders)):
            if ca.depends_on(e, self.orders[j]):
                out = out + ca.jtimes(e, self.orders[j], self.order(j + 1))
        return ca.simplify(out)


def _box_arrays(
    system: FlatSystem, dbar_names: tuple[str, ...], box: Mapping[str, tuple[float, float]] | None
) -> dict[str, tuple[float, float]]:
    ranges: dict[str, tuple[float, float]] = {}
    for s in (*system.states, *system.inputs, *system.disturbances):
        ranges[s.name] = s.range
    base = {n: s.range for n, s in zip(system.disturbance_names, system.disturbances, strict=True)}
    for name in dbar_names:
        if name not in ranges:
            ranges[name] = base[name.rsplit("_d", 1)[0]]
    for key, value in (box or {}).items():
        if key not in ranges:
            raise UnknownOptionError(
                "signal in box", key, list(ranges), hint="box keys are state, input, disturbance and dbar names."
            )
        try:
            lo, hi = (float(b) for b in value)
        except (TypeError, ValueError) as exc:
            raise ConfigurationError(
                f"box[{key!r}]: expected a pair (low, high) of numbers, received {value!r}. Give e.g. (-0.1, 0.1)."
            ) from exc
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ConfigurationError(
                f"box[{key!r}]: expected finite bounds with low < high, received ({lo}, {hi}). Give e.g. (-0.1, 0.1)."
            )
        ranges[key] = (lo, hi)
    return ranges


def _uniform(
    rng: np.random.Generator, names: tuple[str, ...], ranges: dict[str, tuple[float, float]], n: int
) -> np.ndarray:
    """Samples of shape (len(names), n)."""
    if not names:
        return np.zeros((0, n))
    lo = np.array([ranges[k][0] for k in names])[:, None]
    hi = np.array([ranges[k][1] for k in names])[:, None]
    return lo + (hi - lo) * rng.random((len(names), n))


def _mapped(fun: ca.Function, n: int, *args: np.ndarray) -> list[np.ndarray]:
    """Evaluate ``fun`` at n points (inputs stacked as columns); returns its outputs."""
    out = fun.map(n)(*args)
    out = out if isinstance(out, tuple) else (out,)
    return [np.array(o, dtype=float) for o in out]


def _eval_columns(fun: ca.Function, n: int, *args: np.ndarray) -> np.ndarray:
    """``fun`` at n points; columns whose evaluation fails (e.g. Newton did not converge) are NaN."""
    try:
        return _mapped(fun, n, *args)[0]
    except RuntimeError:
        cols = []
        for k in range(n):
            try:
                cols.append(np.array(fun(*(a[:, k] for a in args)), dtype=float).reshape(-1))
            except RuntimeError:
                cols.append(np.full(fun.size1_out(0), np.nan))
        return np.column_stack(cols)


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    if a.size == 0:
        return 0.0
    err = np.max(np.abs(a - b), axis=0) / (1.0 + np.max(np.abs(b), axis=0))
    return float(np.max(np.where(np.isfinite(err), err, np.inf)))


def _not_flat_message(system: FlatSystem, rel: list[int]) -> str:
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
        f"nx = {nx}). Choose an output whose relative degree equals nx (sum over outputs for several inputs), "
        "e.g. a combination of positions whose first nx - 1 derivatives are free of the input (for two masses "
        "coupled by springs, their momentum-weighted position m1*x1 + m2*x2)."
    )


def derive_flatness(
    system: FlatSystem,
    *,
    box: Mapping[str, tuple[float, float]] | None = None,
    n_samples: int = 64,
    seed: int = 0,
    tol: float = 1e-8,
    singular_tol: float = 1e-6,
    singular_starts: int = 8,
) -> FlatnessMaps:
    """Derive the flatness maps of ``system`` through its flat output.

    Parameters
    ----------
    system : FlatSystem
        The system and its candidate flat output (ny == nu).
    box : mapping of name to (low, high), optional
        Sampling box for the numerical checks, overriding ``Signal.range`` for states, inputs,
        disturbances and dbar derivative names (``zr_d1``; default: the disturbance's own range),
        in the signals' units (per s^j for the j-th derivative).
    n_samples : int
        Number of random sample points for the checks.
    seed : int
        Seed of the sampling.
    tol : float
        Relative round-trip tolerance for ``Verification.passed``.
    singular_tol : float
        The box contains a singular point of the decoupling matrix when the smallest ``|det|``
        (one input; several: smallest singular value) found in it is at most this fraction of
        the largest sampled value (``Verification.singular_point``; verification then fails).
    singular_starts : int
        Number of starts of the nlpsol search for the singular set (module docstring, step 5).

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
        ``n_samples``, ``tol`` or a box entry is invalid.
    """
    t_start = time.perf_counter()
    if not isinstance(system, FlatSystem):
        raise ConfigurationError(
            f"derive_flatness: expected a flatmpc.FlatSystem, received {type(system).__name__}. "
            "Build one with FlatSystem(...) or load_model(...).system."
        )
    if int(n_samples) != n_samples or n_samples < 1:
        raise ConfigurationError(f"derive_flatness: n_samples must be a positive integer, received {n_samples}.")
    if not (np.isfinite(tol) and tol > 0):
        raise ConfigurationError(f"derive_flatness: tol must be finite and > 0, received {tol}.")
    n_samples = int(n_samples)
    nx, nu, nd = system.nx, system.nu, system.nd
    x, u, p = system.x, system.u, system.p

    # 1. relative degrees
    diff = _Differentiator(system)
    chains: list[list[ca.SX]] = []
    v_list: list[ca.SX] = []
    rel: list[int] = []
    for i in range(nu):
        chain = [ca.simplify(system.y_expr[i])]
        r = -1
        for k in range(1, nx + 1):
            e = diff.ddt(chain[-1])
            if ca.depends_on(e, u):
                r = k
                v_list.append(e)
                break
            chain.append(e)
        rel.append(r)
        chains.append(chain)
    if any(r < 0 for r in rel) or sum(rel) != nx:
        raise NotFlatError(_not_flat_message(system, rel), tuple(rel), nx)

    z_expr = ca.vertcat(*[e for chain in chains for e in chain])
    v_expr = ca.vertcat(*v_list)

    # dbar: orders 0..m, m the highest order appearing in z or v
    m = 0
    for j in range(len(diff.orders)):
        if ca.depends_on(ca.vertcat(z_expr, v_expr), diff.orders[j]):
            m = j
    n_orders = m + 1 if nd else 0
    dbar = ca.vertcat(*diff.orders[:n_orders]) if n_orders else ca.SX(0, 1)
    dbar_names = tuple(
        (n if j == 0 else f"{n}_d{j}") for j in range(n_orders) for n in system.disturbance_names
    )
    used = set(system.state_names + system.input_names + system.parameter_names + tuple(system.output_names))
    for n in dbar_names[nd:]:
        if n in used:
            raise NameClashError(
                f"the disturbance derivative {n!r} (generated name) is already used by a symbol of "
                f"{system.name!r}; rename that symbol (names ending in _d<k> are reserved for derivatives)."
            )

    z_names = tuple(
        (name if j == 0 else f"{name}_d{j}") for name, r in zip(system.output_names, rel, strict=True) for j in range(r)
    )
    v_names = tuple(f"{name}_d{r}" for name, r in zip(system.output_names, rel, strict=True))

    # 2. decoupling matrix: structural, then numeric at the samples
    Bdec = ca.jacobian(v_expr, u)
    if ca.sprank(Bdec.sparsity()) < nu:
        raise NotFlatError(
            f"the decoupling matrix dy^(r)/du (outputs {list(system.output_names)} x inputs "
            f"{list(system.input_names)}) is structurally singular (structural rank "
            f"{ca.sprank(Bdec.sparsity())} < nu = {nu}): the inputs do not act independently on the outputs' "
            "highest derivatives. Choose outputs whose highest derivatives depend on different inputs.",
            tuple(rel),
            nx,
        )
    f_dec = ca.Function(
        f"{system.name}_decoupling", [x, u, dbar, p], [Bdec], ["x", "u", "dbar", "p"], ["Bdec"]
    )

    ranges = _box_arrays(system, dbar_names, box)
    rng = np.random.default_rng(seed)
    X = _uniform(rng, system.state_names, ranges, n_samples)
    U = _uniform(rng, system.input_names, ranges, n_samples)
    DB = _uniform(rng, dbar_names, ranges, n_samples)
    P = np.tile(system.p_default[:, None], (1, n_samples))

    B_all = _mapped(f_dec, n_samples, X, U, DB, P)[0]
    ranks, conds = [], []
    for k in range(n_samples):
        Bk = B_all[:, k * nu : (k + 1) * nu]
        s = np.linalg.svd(Bk, compute_uv=False)
        rank = int(np.sum(s > s.max() * max(Bk.shape) * np.finfo(float).eps)) if s.max() > 0 else 0
        ranks.append(rank)
        conds.append(float(s.max() / s.min()) if s.min() > 0 else float("inf"))
    singular = [rk < nu for rk in ranks]
    if all(singular):
        raise NotFlatError(
            f"the decoupling matrix dy^(r)/du is singular at all {n_samples} samples: numerical rank at most "
            f"{max(ranks)} < nu = {nu}, condition numbers {min(conds):.3g} to {max(conds):.3g}. The relative "
            f"degrees {tuple(rel)} are not well defined in the sampled box; choose other outputs or a box "
            "(derive_flatness(box=...)) where the inputs act on the outputs.",
            tuple(rel),
            nx,
        )

    # 3. functions
    z_sym = _col([ca.SX.sym(n) for n in z_names])
    v_sym = _col([ca.SX.sym(n) for n in v_names])
    to_flat = ca.Function(f"{system.name}_to_flat", [x, dbar, p], [z_expr], ["x", "dbar", "p"], ["z"])
    flat_input = ca.Function(
        f"{system.name}_flat_input", [x, u, dbar, p], [v_expr], ["x", "u", "dbar", "p"], ["v"]
    )
    x_nom = np.array([0.5 * (ranges[n][0] + ranges[n][1]) for n in system.state_names])
    u_nom = np.array([0.5 * (ranges[n][0] + ranges[n][1]) for n in system.input_names])
    state_kind, from_flat, linear_state_map, state_note = _state_map(
        system, z_expr, z_sym, dbar, x_nom
    )
    input_kind, input_map, input_note = _input_map(system, v_expr, v_sym, dbar, u_nom)

    zm, dm, pm = ca.MX.sym("z", nx), ca.MX.sym("dbar", dbar.numel()), ca.MX.sym("p", system.n_p)
    xm = from_flat(zm, dm, pm)
    from_flat_lin = ca.Function(
        f"{system.name}_from_flat_linearization",
        [zm, dm, pm],
        [xm, ca.jacobian(xm, zm), ca.jacobian(xm, dm)],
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
    Z = _mapped(to_flat, n_samples, X, DB, P)[0]
    X_rt = _eval_columns(from_flat, n_samples, Z, DB, P)
    V = _mapped(flat_input, n_samples, X, U, DB, P)[0]
    U_rt = _eval_columns(input_map, n_samples, X, V, DB, P)
    ok_u = np.all(np.isfinite(U_rt), axis=0)
    V_rt = np.full_like(V, np.nan)
    if np.any(ok_u):
        idx = np.flatnonzero(ok_u)
        V_rt[:, idx] = _mapped(flat_input, idx.size, X[:, idx], U_rt[:, idx], DB[:, idx], P[:, idx])[0]
    rt_x = _rel_err(X_rt, X)
    rt_v = _rel_err(V_rt, V)
    varies = bool(ca.depends_on(Bdec, ca.vertcat(x, u, dbar)))
    search = _singular_search(system, Bdec, dbar, dbar_names, ranges, X, U, DB, B_all, varies, singular_tol)
    reasons = []
    if not rt_x < tol:
        reasons.append(f"state round trip {rt_x:.3g} >= tolerance {tol:g}")
    if not rt_v < tol:
        reasons.append(f"input round trip {rt_v:.3g} >= tolerance {tol:g}")
    if any(singular):
        reasons.append(f"decoupling matrix numerically singular at {int(np.sum(singular))} of {n_samples} samples")
    if search["point"] is not None:
        where = ", ".join(f"{k} = {v:.6g}" for k, v in search["point"].items())
        reasons.append(
            f"the verification box contains a singular point of the decoupling matrix: |.| = {search['min']:.3g} "
            f"({search['ratio']:.3g} of the box's largest {search['max']:.3g}) at {where}; shrink the box "
            "(Signal.range or derive_flatness(box=...)) to the region the system operates in, or choose another "
            "flat output"
        )
    verification = Verification(
        n_samples=n_samples,
        seed=int(seed),
        round_trip_state=rt_x,
        round_trip_input=rt_v,
        decoupling_rank_min=int(min(ranks)),
        decoupling_cond_max=float(max(conds)),
        decoupling_singular_fraction=float(np.mean(singular)),
        passed=not reasons,
        tolerance=float(tol),
        decoupling_varies=varies,
        decoupling_min=search["min"],
        decoupling_box_max=search["max"],
        decoupling_ratio=search["ratio"],
        singular_point=search["point"],
        singular_tol=float(singular_tol),
        message="; ".join(reasons),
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
    )


def _is_zero(e: ca.SX) -> bool:
    e = ca.simplify(e)
    return all(e[i].is_zero() for i in range(e.numel()))


def _state_map(
    system: FlatSystem, z_expr: ca.SX, z_sym: ca.SX, dbar: ca.SX, x_nom: np.ndarray
) -> tuple[MapKind, ca.Function, ca.Function | None, str]:
    """Invert ``z = to_flat(x, dbar, p)`` for x: kind, from_flat, linear_state_map, note."""
    x, p = system.x, system.p
    xd = ca.vertcat(x, dbar)
    Jx = ca.jacobian(z_expr, x)
    Jd = ca.jacobian(z_expr, dbar)
    name = f"{system.name}_from_flat"
    if not ca.depends_on(Jx, x):
        g = ca.substitute(z_expr, x, ca.SX.zeros(system.nx))  # z = Jx(dbar, p) x + g(dbar, p)
        x_expr = ca.simplify(ca.solve(Jx, z_sym - g))
        from_flat = ca.Function(name, [z_sym, dbar, p], [x_expr], ["z", "dbar", "p"], ["x"])
        g0 = ca.substitute(g, dbar, ca.SX.zeros(dbar.numel()))
        if not ca.depends_on(ca.vertcat(ca.vec(Jx), ca.vec(Jd)), xd) and _is_zero(g0):
            S = ca.solve(Jx, ca.SX.eye(system.nx))
            lin = ca.Function(
                f"{system.name}_linear_state_map", [p], [ca.simplify(S), ca.simplify(-S @ Jd)], ["p"], ["S", "Dr"]
            )
            return "linear", from_flat, lin, "exact: x = S z + Dr dbar with S = (dz/dx)^-1, Dr = -S dz/ddbar."
        return (
            "affine",
            from_flat,
            None,
            "exact: dz/dx does not depend on x, x = (dz/dx)^-1 (z - to_flat(0, dbar, p)) with dbar-dependent terms.",
        )
    # nonlinear: Newton seeded from the inverse of the linearization at the nominal state
    x0 = ca.DM(x_nom)
    J0 = ca.substitute(Jx, x, x0)
    z0 = ca.substitute(z_expr, x, x0)
    guess = ca.Function(f"{name}_guess", [z_sym, dbar, p], [x0 + ca.solve(J0, z_sym - z0)], ["z", "dbar", "p"], ["x0"])
    par = ca.vertcat(z_sym, dbar, p)
    G = ca.Function(f"{name}_residual", [x, par], [z_expr - z_sym], ["x", "zdp"], ["residual"])
    rf = ca.rootfinder(f"{name}_newton", "newton", G, _NEWTON_OPTS)
    zm, dm, pm = ca.MX.sym("z", system.nx), ca.MX.sym("dbar", dbar.numel()), ca.MX.sym("p", system.n_p)
    xm = rf(guess(zm, dm, pm), ca.vertcat(zm, dm, pm))
    from_flat = ca.Function(name, [zm, dm, pm], [xm], ["z", "dbar", "p"], ["x"])
    nom = ", ".join(f"{n} = {v:g}" for n, v in zip(system.state_names, x_nom, strict=True))
    return (
        "nonlinear",
        from_flat,
        None,
        f"CasADi Newton rootfinder on to_flat(x, dbar, p) = z, seeded from the inverse of the linearization "
        f"at the nominal state ({nom}); raises RuntimeError if Newton does not converge in "
        f"{_NEWTON_OPTS['max_iter']} iterations.",
    )


def _input_map(
    system: FlatSystem, v_expr: ca.SX, v_sym: ca.SX, dbar: ca.SX, u_nom: np.ndarray
) -> tuple[MapKind, ca.Function, str]:
    """Solve ``flat_input(x, u, dbar, p) = v`` for u: kind, input_map, note."""
    x, u, p = system.x, system.u, system.p
    Bdec = ca.jacobian(v_expr, u)
    name = f"{system.name}_input_map"
    if not ca.depends_on(Bdec, u):
        a = ca.substitute(v_expr, u, ca.SX.zeros(system.nu))
        u_expr = ca.simplify(ca.solve(Bdec, v_sym - a))
        fun = ca.Function(name, [x, v_sym, dbar, p], [u_expr], ["x", "v", "dbar", "p"], ["u"])
        return "affine", fun, "exact (control-affine): u = Bdec(x, dbar)^-1 (v - a(x, dbar)), a = flat_input at u = 0."
    u0 = ca.DM(u_nom)
    B0 = ca.substitute(Bdec, u, u0)
    a0 = ca.substitute(v_expr, u, u0)
    guess = ca.Function(f"{name}_guess", [x, v_sym, dbar, p], [u0 + ca.solve(B0, v_sym - a0)])
    par = ca.vertcat(x, v_sym, dbar, p)
    G = ca.Function(f"{name}_residual", [u, par], [v_expr - v_sym], ["u", "xvdp"], ["residual"])
    rf = ca.rootfinder(f"{name}_newton", "newton", G, _NEWTON_OPTS)
    xm, vm = ca.MX.sym("x", system.nx), ca.MX.sym("v", system.nu)
    dm, pm = ca.MX.sym("dbar", dbar.numel()), ca.MX.sym("p", system.n_p)
    um = rf(guess(xm, vm, dm, pm), ca.vertcat(xm, vm, dm, pm))
    fun = ca.Function(name, [xm, vm, dm, pm], [um], ["x", "v", "dbar", "p"], ["u"])
    nom = ", ".join(f"{n} = {v:g}" for n, v in zip(system.input_names, u_nom, strict=True))
    return (
        "nonlinear",
        fun,
        f"CasADi Newton rootfinder on flat_input(x, u, dbar, p) = v, seeded from the linearization at the "
        f"nominal input ({nom}).",
    )


def _singular_search(
    system: FlatSystem,
    Bdec: ca.SX,
    dbar: ca.SX,
    dbar_names: tuple[str, ...],
    ranges: dict[str, tuple[float, float]],
    X: np.ndarray,
    U: np.ndarray,
    DB: np.ndarray,
    B_all: np.ndarray,
    varies: bool,
    singular_tol: float,
    n_starts: int = 8,
) -> dict:
    """Smallest |det| (nu = 1) / sigma_min of the decoupling matrix in the box, its ratio and point."""
    nu = system.nu
    n = X.shape[1]
    blocks = [B_all[:, k * nu:(k + 1) * nu] for k in range(n)]
    if nu == 1:
        meas = np.array([abs(float(b[0, 0])) for b in blocks])
    else:
        meas = np.array([float(np.linalg.svd(b, compute_uv=False)[-1]) if np.all(np.isfinite(b)) else 0.0
                         for b in blocks])
    meas = np.where(np.isfinite(meas), meas, 0.0)
    box_max = float(np.max(meas))
    if not varies or box_max <= 0:
        return {"min": float(np.min(meas)), "max": box_max, "ratio": 1.0 if varies is False else 0.0,
                "point": None}
    names = system.state_names + system.input_names + dbar_names
    w = ca.vertcat(system.x, system.u, dbar)
    lo = np.array([ranges[k][0] for k in names])
    hi = np.array([ranges[k][1] for k in names])
    W0 = np.vstack([X, U, DB])
    det = ca.det(Bdec) if nu > 1 else Bdec[0, 0]
    scale = box_max**2 if nu == 1 else float(np.max([abs(np.linalg.det(b)) for b in blocks])) ** 2 or 1.0
    f = ca.substitute(det**2 / scale, system.p, ca.DM(system.p_default))
    best_val, best_w = float(np.min(meas)), W0[:, int(np.argmin(meas))]
    try:
        solver = ca.nlpsol(f"{system.name}_singular_search", "ipopt", {"x": w, "f": f},
                           {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 100,
                            "ipopt.tol": 1e-14, "error_on_fail": False})
        meas_fn = ca.Function("m", [w], [ca.substitute(Bdec, system.p, ca.DM(system.p_default))])
        for k in np.argsort(meas)[: max(1, int(n_starts))]:
            sol = solver(x0=W0[:, k], lbx=lo, ubx=hi)
            wk = np.clip(np.asarray(sol["x"], dtype=float).reshape(-1), lo, hi)
            Bk = np.asarray(meas_fn(wk), dtype=float)
            if not np.all(np.isfinite(Bk)):
                val = 0.0
            else:
                val = abs(float(Bk[0, 0])) if nu == 1 else float(np.linalg.svd(Bk, compute_uv=False)[-1])
            if val < best_val:
                best_val, best_w = val, wk
    except RuntimeError:  # IPOPT unavailable or the graph cannot be built: the samples stay the answer
        pass
    ratio = best_val / box_max
    sign_change = nu == 1 and bool(np.any(B_all.reshape(-1) > 0) and np.any(B_all.reshape(-1) < 0))
    point = None
    if ratio <= singular_tol or sign_change:
        point = {k: float(v) for k, v in zip(names, best_w, strict=True)}
    return {"min": best_val, "max": box_max, "ratio": ratio, "point": point}
