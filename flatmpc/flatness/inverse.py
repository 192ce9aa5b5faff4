"""Solving a map ``F(w, known) = 0`` for w: block by block, exactly where the structure allows.

Call contract
-------------
``solve_equations(residual, w, args, arg_names, lo, hi, nominal, name) -> Inverse``

``residual`` (n, 1) SX in the unknowns ``w`` (n, 1) and the symbols ``args`` (the Function's
inputs, e.g. ``[z, dbar, p]``); ``lo``, ``hi`` and ``nominal`` (n,) describe the unknowns' box (the
verification box). The result's ``function(*args) -> w`` returns NaN where it finds no solution,
never raises, and prints nothing.

Method
------
The Jacobian's sparsity is put in block-triangular form (Dulmage-Mendelsohn, CasADi
``Sparsity.btf``) and the blocks are solved in dependency order, each with the unknowns of the
blocks before it known. Inside a block, an equation linear in one unknown with a coefficient free
of the block's unknowns is solved for it and substituted into the others (tearing), until:

- a block linear in its unknowns: solved exactly (one scalar division, or a symbolic linear solve);
- a scalar nonlinear block: a safeguarded Newton iteration (Newton inside a bracket kept by
  bisection, a fixed number of iterations, then one plain Newton step so that derivatives of the
  result are the implicit function's). The bracket is the unknown's box range; else an end of the
  range where the Newton step is within 1e-12 of it relative (a root on the box's edge, whose
  residual rounds to the other end's sign); else the range widened on one side, then the other,
  then both, by factors of two up to 2^7 of its width (``REACH_WIDENINGS``), until the residual
  changes sign; none: NaN.
  The first widening (one width) stops at a domain boundary on its way (a sqrt's zero below a
  level's range: the point nearest it where the residual is finite, by 16 bisections), so that a
  root between the box and the boundary is found.
  Written as SX, so the whole inverse stays an explicit expression that can be generated to C with
  the rest;
- any other block: CasADi's Newton rootfinder along a homotopy from a seed w_0,
  ``H(w, s) = R(w) - (1 - s) R(w_0)`` at s = 1/K, ..., 1, each stage seeded with the previous
  one's solution (a continuation that follows the solution branch through the seed), the last stage
  (the equations themselves) with a larger iteration budget than the others: CasADi's Newton with its
  line search may need many damped steps there when the path came from a seed near a singular point
  (a crane's cable slack at the box's centre: rest points 20 m from it converged in 200 iterations
  and not in 100). The seed is
  the box's nominal point; when that attempt does not converge, the box's low corner moved into the
  box by 1/64, then by 1/4096 of its widths, then its high corner by 1/64 (a Newton step from afar
  overshoots a root next to a domain boundary such as a sqrt of a level near zero; from a seed
  between the boundary and the root it does not). An attempt converges when the final residual is
  finite and small; none does: NaN. Each retry runs only when the attempt before it failed (a
  CasADi Switch).

Solutions are unique on a block exactly when the verification's round trips pass there; the
verification (``verify.py``) is what says so for the box.

``solve_beyond_reach(flat_input, x, v, dbar, p, lo, hi) -> u or None`` finds, for an error message
only (numpy, not generated), the u an input map would need outside that reach.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.errors import NotFlatError

__all__ = ["REACH_WIDENINGS", "TEAR_TOL", "Inverse", "solve_beyond_reach", "solve_equations"]

_SCALAR_ITERATIONS = 48
REACH_WIDENINGS = 7
"""A scalar block's bracket widens up to ``2**REACH_WIDENINGS`` of its range's width: its reach."""
_WIDENINGS = REACH_WIDENINGS
_DOMAIN_BISECTIONS = 16
_HOMOTOPY_STAGES = 8
_NEWTON_OPTS = {
    "abstol": 1e-13,
    "abstolStep": 1e-13,
    "max_iter": 30,
    "error_on_fail": False,
    "print_iteration": False,
    "show_eval_warnings": False,
}
_FINAL_MAX_ITER = 200
"""The last homotopy stage's Newton iteration budget (the others: ``_NEWTON_OPTS["max_iter"]``); a
converging point stops early, so it costs only where the stages before left the path."""
_RESIDUAL_TOL = 1e-8
_SEED_INSETS = (1.0 / 64.0, 1.0 / 4096.0)  # of the box widths, from a corner
_STEP_TOL = 1e-12  # relative: a Newton step this small from a point means the point is the root
TEAR_TOL = 1e-3
"""The least share of an equation's sensitivity over the box (``|dR_i/dw_m| width_m``, the largest over the
block's unknowns m) that its torn unknown must carry at every point checked: a tear below it would amplify the
rounding of the rest by more than ``1 / TEAR_TOL`` (two junctions' collector currents Is exp(V1 / VT) + gm V2,
torn for V2 through gm: 4.5e-6, the remaining scalar equation steeper than double precision resolves)."""
_TEAR_POINTS = 16


@dataclass(frozen=True, eq=False)
class Inverse:
    """A solved map.

    Attributes
    ----------
    function : casadi.Function
        ``function(*args) -> w`` (NaN where no solution is found).
    explicit : bool
        True when the function is one SX expression (no rootfinder): it accepts symbolic
        arguments and can be generated to C or expanded.
    blocks : tuple of str
        How each block is solved, in order (``"linear x2"``, ``"scalar Newton i"``,
        ``"Newton homotopy (x1, x3)"``).
    """

    function: ca.Function
    explicit: bool
    blocks: tuple[str, ...]

    @property
    def method(self) -> str:
        """One phrase: how the map is inverted."""
        if not self.blocks:
            return "nothing to solve"
        kinds = {b.split(" ")[0] for b in self.blocks}
        if kinds == {"linear"} and len(self.blocks) == 1:
            return "exact linear solve"
        return f"block-triangular solve ({'; '.join(self.blocks)})"


def _blocks(J: ca.Sparsity, n: int) -> list[tuple[list[int], list[int]]]:
    """(equations, unknowns) of the blocks of the block-triangular form, in an order of solution."""
    nb, rowperm, colperm, rowblock, colblock, _, _ = J.btf()
    blocks = [
        ([int(r) for r in rowperm[rowblock[b]:rowblock[b + 1]]], [int(c) for c in colperm[colblock[b]:colblock[b + 1]]])
        for b in range(nb)
    ]
    rows, cols = J.get_triplet()
    uses: dict[int, set[int]] = {}
    for r, c in zip(rows, cols, strict=True):
        uses.setdefault(int(r), set()).add(int(c))
    owner = {c: b for b, (_, cs) in enumerate(blocks) for c in cs}
    deps = [{owner[c] for r in eqs for c in uses.get(r, ()) if owner[c] != b} for b, (eqs, _) in enumerate(blocks)]
    order: list[int] = []
    done: set[int] = set()
    while len(order) < nb:
        ready = [b for b in range(nb) if b not in done and deps[b] <= done]
        if not ready:  # a cycle cannot happen in a block-triangular form; keep CasADi's order then
            ready = [b for b in range(nb) if b not in done][:1]
        order.append(ready[0])
        done.add(ready[0])
    return [blocks[b] for b in order]


def _scalar_solve(expr: ca.SX, t_sym: ca.SX, args: list[ca.SX], lo: float, hi: float, nominal: float) -> ca.SX:
    """Root in ``t_sym`` of the scalar ``expr`` by safeguarded Newton in the first bracket with a sign change.

    ``args`` are the other symbols of ``expr`` (``t_sym`` may be among them: it is replaced by a fresh one).
    """
    t = ca.SX.sym("t")
    e = ca.substitute(expr, t_sym, t)
    g_fun = ca.Function("g", [t, *args], [e])
    dg_fun = ca.Function("dg", [t, *args], [ca.jacobian(e, t)])

    def g(t: ca.SX) -> ca.SX:
        return g_fun(t, *args)

    def dg(t: ca.SX) -> ca.SX:
        return dg_fun(t, *args)

    def in_domain(far: float) -> ca.SX:
        """``far`` where g is finite there, else the point of [far, nominal] nearest it where g is (bisection
        on finiteness: a domain boundary such as a sqrt's zero, to 2^-_DOMAIN_BISECTIONS of that interval)."""
        near, out = ca.SX(nominal), ca.SX(far)
        for _ in range(_DOMAIN_BISECTIONS):
            mid = 0.5 * (near + out)
            ok = _finite(g(mid))
            near, out = ca.if_else(ok, mid, near), ca.if_else(ok, out, mid)
        return ca.if_else(_finite(g(far)), far, near)

    width = hi - lo
    lo1, hi1 = in_domain(lo - width), in_domain(hi + width)
    candidates = [(lo, hi), (lo, hi1), (lo1, hi), (lo1, hi1)]  # the first widening stops at a domain boundary
    for k in range(2, _WIDENINGS + 1):
        grow = (2.0**k - 1.0) * width  # each side alone first: one side may be a domain boundary (sqrt, log)
        candidates += [(lo, hi + grow), (lo - grow, hi), (lo - grow, hi + grow)]
    tests = [(ak, bk, g(ak) * g(bk) <= 0) for ak, bk in candidates]
    # A root on an end of the box to rounding: the residual there may round to the sign of the
    # other end, and widening past that end may leave the domain (a sqrt of a negative level).
    # The end counts as a bracket of zero width when the Newton step from it is within
    # _STEP_TOL of it; the final Newton step below then lands on the root.
    ends = [(e, e, _at_root(g(e), dg(e), e)) for e in (lo, hi)]
    tests = tests[:1] + ends + tests[1:]
    a = ca.SX(np.nan)
    b = ca.SX(np.nan)
    for ak, bk, brackets in reversed(tests):  # the first candidate with a sign change wins
        a = ca.if_else(brackets, ak, a)
        b = ca.if_else(brackets, bk, b)
    ga = g(a)
    t = ca.fmin(ca.fmax(nominal, a), b)
    for _ in range(_SCALAR_ITERATIONS):
        gt = g(t)
        same = gt * ga > 0
        a, ga = ca.if_else(same, t, a), ca.if_else(same, gt, ga)
        b = ca.if_else(same, b, t)
        tn = t - gt / dg(t)
        inside = (tn > ca.fmin(a, b)) * (tn < ca.fmax(a, b))
        t = ca.if_else(inside, tn, 0.5 * (a + b))
    step = g(t) / dg(t)
    return ca.if_else(ca.fabs(step) <= ca.fabs(b - a) + _STEP_TOL * (1 + ca.fabs(t)), t - step, t)


def _finite(e: ca.SX) -> ca.SX:
    """1 where ``e`` is finite (neither inf nor NaN), else 0."""
    return ca.fabs(e) < ca.inf


def _at_root(ge: ca.SX, dge: ca.SX, e: float) -> ca.SX:
    """Whether the Newton step ``ge / dge`` from ``e`` is within ``_STEP_TOL (1 + |e|)`` (an infinite slope: no)."""
    return (ca.fabs(ge) <= _STEP_TOL * (1 + abs(e)) * ca.fabs(dge)) * _finite(dge)


def _linear_solution(R: ca.SX, wb: ca.SX, w0: np.ndarray) -> ca.SX:
    """Exact solution of ``R(wb) = 0`` for R affine in wb (Jacobian independent of wb)."""
    w0 = ca.DM(w0)
    R0 = ca.substitute(R, wb, w0)
    J0 = ca.substitute(ca.jacobian(R, wb), wb, w0)
    return w0 - (R0 / J0 if wb.numel() == 1 else ca.solve(J0, R0))


def _tear_points(lo: np.ndarray, hi: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    """The unknowns' values (n_points, n) where the tears' conditioning is checked: the nominal point and
    fixed random points of the box (the same on every build)."""
    rng = np.random.default_rng(7)
    lo_f = np.where(np.isfinite(lo), lo, nominal - 1.0)
    hi_f = np.where(np.isfinite(hi), hi, nominal + 1.0)
    return np.vstack([nominal, lo_f + (hi_f - lo_f) * rng.random((_TEAR_POINTS, lo.size))])


def _well_conditioned_tear(Ji: ca.SX, k: int, w: ca.SX, par: ca.SX | None, par_value: np.ndarray | None,
                           points: np.ndarray, width: np.ndarray) -> bool:
    """Whether equation i's row of the block Jacobian ``Ji`` (1, nb) gives its unknown k at least
    :data:`TEAR_TOL` of the row's scaled sensitivity at every point checked (True where it cannot be
    evaluated: no parameter values given, or not finite there)."""
    if par is None or par_value is None:
        return True
    f = ca.Function("tear_row", [w, par], [Ji])
    rows = np.asarray(f.map(points.shape[0])(points.T, np.tile(par_value.reshape(-1, 1), points.shape[0])))
    scaled = np.abs(rows.reshape(width.size, -1, order="F")) * width[:, None] if rows.size else rows
    with np.errstate(invalid="ignore", divide="ignore"):
        share = scaled[k] / np.max(scaled, axis=0)
    share = share[np.isfinite(share)]
    return bool(share.size == 0 or np.min(share) >= TEAR_TOL)


def _tear(
    R: ca.SX, idx: list[int], w: ca.SX, free: list[ca.SX], lo: np.ndarray, hi: np.ndarray, nominal: np.ndarray,
    notes: list[str], par_value: np.ndarray | None = None,
) -> dict[int, ca.SX] | None:
    """Solutions of the block ``R(w[idx]) = 0`` as SX, eliminating unknowns that enter an equation linearly.

    An equation linear in one unknown with a coefficient free of the block's unknowns gives that
    unknown in terms of the others; substituted into the rest, the block shrinks by one. Such a tear is
    taken only where that unknown carries at least :data:`TEAR_TOL` of the equation's sensitivity over
    the box (scaled by the unknowns' widths, checked at the nominal point and fixed random points with the
    parameters ``par_value``, the values of ``free[1]``; None: not checked). A block
    linear in all its unknowns is solved at once; one unknown left, by the bracketed Newton. None
    when neither applies (the block then needs a Newton rootfinder).
    """
    wb = ca.vertcat(*[w[j] for j in idx])
    J = ca.jacobian(R, wb)
    label = ", ".join(str(w[j]) for j in idx)
    if not ca.depends_on(J, wb):
        sol = _linear_solution(R, wb, nominal[idx])
        notes.append(f"linear {label}")
        return {j: sol[k] for k, j in enumerate(idx)}
    if len(idx) == 1:
        j = idx[0]
        notes.append(f"scalar Newton {label}")
        return {j: _scalar_solve(R, w[j], free, float(lo[j]), float(hi[j]), float(nominal[j]))}
    pairs = []
    for i in range(R.numel()):
        for k in range(len(idx)):
            c = J[i, k]
            if ca.simplify(c).is_zero() or ca.depends_on(c, wb):
                continue
            pairs.append((0 if c.is_constant() or not ca.depends_on(c, w) else 1, i, k))
    par = free[1] if len(free) > 1 else None
    points = _tear_points(lo, hi, nominal) if pairs and par_value is not None else None
    width = np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, 1.0)[idx]
    for _, i, k in sorted(pairs):
        if points is not None and not _well_conditioned_tear(J[i, :], k, w, par, par_value, points, width):
            continue
        j = idx[k]
        expr = _linear_solution(R[i], w[j], nominal[[j]])  # w_j in terms of the block's other unknowns
        rest = [r for r in range(R.numel()) if r != i]
        R_rest = ca.substitute(R[rest], w[j], expr)
        sub = _tear(R_rest, [m for m in idx if m != j], w, free, lo, hi, nominal, notes, par_value)
        if sub is None:
            return None
        others = [m for m in idx if m != j]
        sol_j = ca.substitute(expr, ca.vertcat(*[w[m] for m in others]), ca.vertcat(*[sub[m] for m in others]))
        notes.append(f"linear {w[j]}")
        return {**sub, j: sol_j}
    return None


def _newton_block(
    residual: ca.SX, eqs: list[int], unk: list[int], w: ca.SX, par: ca.SX, lo: np.ndarray, hi: np.ndarray,
    nominal: np.ndarray, name: str,
) -> ca.Function:
    """``block(w, par) -> w[unk]`` by Newton along the homotopy from the nominal point, then from the
    other seeds (:func:`_seeds`) while no attempt has converged (MX)."""
    n = w.numel()
    wb = ca.vertcat(*[w[j] for j in unk])
    others = [j for j in range(n) if j not in unk]
    w_other = ca.vertcat(*[w[j] for j in others]) if others else ca.SX(0, 1)
    Rb = residual[eqs]
    s = ca.SX.sym("s")
    r0 = ca.SX.sym("r0", len(eqs))
    H = ca.Function(f"{name}_homotopy", [wb, ca.vertcat(w_other, par, s, r0)], [Rb - (1 - s) * r0])
    rf = ca.rootfinder(f"{name}_newton", "newton", H, _NEWTON_OPTS)
    rf_final = ca.rootfinder(f"{name}_newton_final", "newton", H, {**_NEWTON_OPTS, "max_iter": _FINAL_MAX_ITER})
    R_fun = ca.Function(f"{name}_block_residual", [wb, w_other, par], [Rb])

    def attempt(seed: np.ndarray) -> ca.Function:
        """``(w_other, par) -> (w_block, converged)`` along the homotopy from ``seed``."""
        w_o, p_o = ca.MX.sym("w_other", w_other.numel()), ca.MX.sym("par", par.numel())
        seed_dm = ca.DM(seed)
        r_seed = R_fun(seed_dm, w_o, p_o)
        sol = ca.MX(seed_dm)
        for k in range(1, _HOMOTOPY_STAGES + 1):
            stage = rf_final if k == _HOMOTOPY_STAGES else rf
            sol = stage(sol, ca.vertcat(w_o, p_o, k / _HOMOTOPY_STAGES, r_seed))
        res = R_fun(sol, w_o, p_o)
        scale = 1.0 + _finite_norm(R_fun(ca.DM.zeros(len(unk)), w_o, p_o)) + _finite_norm(r_seed)
        # norm_1 is NaN when an entry is (norm_inf would skip it): a solution outside the domain fails
        ok = ca.norm_1(res) <= _RESIDUAL_TOL * scale
        return ca.Function(f"{name}_attempt", [w_o, p_o], [sol, ok])

    # From the last seed back: tail(w_other, par) runs the attempts from seed k on, each only when the
    # one before failed (a Switch evaluates one branch), NaN when none converges.
    x_in, w_o, p_o = ca.MX.sym("x", len(unk)), ca.MX.sym("w_other", w_other.numel()), ca.MX.sym("par", par.numel())
    tail = ca.Function(f"{name}_none", [w_o, p_o], [ca.MX(ca.DM.nan(len(unk)))])
    keep = ca.Function(f"{name}_keep", [x_in, w_o, p_o], [x_in])
    for k, seed in reversed(list(enumerate(_seeds(lo[unk], hi[unk], nominal[unk])))):
        x_k, ok_k = attempt(seed)(w_o, p_o)
        retry = ca.Function(f"{name}_retry{k}", [x_in, w_o, p_o], [tail(w_o, p_o)])
        switch = ca.Function.if_else(f"{name}_switch{k}", keep, retry)
        tail = ca.Function(f"{name}_from_seed{k}", [w_o, p_o], [switch(ok_k, x_k, w_o, p_o)])
    w_m, par_m = ca.MX.sym("w", n), ca.MX.sym("par", par.numel())
    w_other_m = ca.vertcat(*[w_m[j] for j in others]) if others else ca.MX(0, 1)
    return ca.Function(f"{name}_block", [w_m, par_m], [tail(w_other_m, par_m)])


def _seeds(lo: np.ndarray, hi: np.ndarray, nominal: np.ndarray) -> list[np.ndarray]:
    """Where the homotopies of a block start, in order: the box's nominal point, then the low corner moved
    into the box by each of _SEED_INSETS of its widths, then the high corner by the first.

    A Newton step overshoots a root next to a domain boundary (a sqrt of a level near zero) when it comes
    from more than a few times the root's distance to the boundary; a seed between the boundary and the
    root approaches it from that side.
    """
    width = hi - lo
    return [np.asarray(nominal, dtype=float), *(lo + f * width for f in _SEED_INSETS), hi - _SEED_INSETS[0] * width]


def _finite_norm(r: ca.MX) -> ca.MX:
    """``max |r_i|`` over the finite entries of ``r`` (0 when none is)."""
    out = ca.MX(0)
    for i in range(r.numel()):
        a = ca.fabs(r[i])
        out = ca.fmax(out, ca.if_else(a < ca.inf, a, 0))
    return out


def solve_equations(
    residual: ca.SX,
    w: ca.SX,
    args: list[ca.SX],
    arg_names: list[str],
    lo: np.ndarray,
    hi: np.ndarray,
    nominal: np.ndarray,
    name: str,
    out_name: str,
    arg_values: list[np.ndarray] | None = None,
) -> Inverse:
    """Solve ``residual(w, args) = 0`` for w (module docstring); ``arg_values`` (typical values of ``args``, in
    order) let the tears be checked for their conditioning (:data:`TEAR_TOL`; None: every tear taken)."""
    n = w.numel()
    par = ca.vertcat(*[ca.vec(a) for a in args]) if args else ca.SX(0, 1)
    plan = _blocks(ca.jacobian(residual, w).sparsity(), n)
    under = [w[j] for eqs, unk in plan if len(eqs) < len(unk) for j in unk]
    if any(len(eqs) != len(unk) for eqs, unk in plan):
        what = (f"no equation determines {', '.join(str(e) for e in under)} (structurally singular)" if under
                else "more equations than unknowns in a block (structurally singular)")
        raise NotFlatError(
            f"{name}: the equations for {out_name} cannot be solved: {what}. The candidate output does not fix "
            "every state and input; choose another flat output (flatmpc analyze MODEL --output EXPR checks a "
            "candidate)."
        )
    notes: list[str] = []
    par_value = (np.concatenate([np.asarray(a, dtype=float).reshape(-1, order="F") for a in arg_values])
                 if arg_values is not None else None)
    steps: list[tuple[list[int], ca.Function]] = []
    for b, (eqs, unk) in enumerate(plan):
        sols = _tear(residual[eqs], unk, w, [w, par], lo, hi, nominal, notes, par_value)
        if sols is None:
            steps.append((unk, _newton_block(residual, eqs, unk, w, par, lo, hi, nominal, f"{name}{b}")))
            notes.append(f"Newton homotopy ({', '.join(str(w[j]) for j in unk)})")
        else:
            steps.append((unk, ca.Function(f"{name}_block{b}", [w, par], [ca.vertcat(*[sols[j] for j in unk])])))
    explicit = all(f.is_a("SXFunction") for _, f in steps)
    if explicit:
        w_cur, p_cur, outer = ca.SX(ca.DM(nominal)), par, args
    else:
        outer = [ca.MX.sym(an, a.sparsity()) for an, a in zip(arg_names, args, strict=True)]
        w_cur = ca.MX(ca.DM(nominal))
        p_cur = ca.vertcat(*[ca.vec(a) for a in outer]) if outer else ca.MX(0, 1)
    for unk, fun in steps:  # unknowns not solved yet sit at the nominal point (they do not appear)
        vals = fun(w_cur, p_cur)
        w_cur = ca.vertcat(*[(vals[unk.index(j)] if j in unk else w_cur[j]) for j in range(n)])
    if explicit:
        w_cur = ca.simplify(w_cur)
    fun = ca.Function(name, outer, [w_cur], arg_names, [out_name])
    return Inverse(fun, explicit, tuple(notes))


def solve_beyond_reach(flat_input: ca.Function, x: np.ndarray, v: np.ndarray, dbar: np.ndarray, p: np.ndarray,
               lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """A u with ``flat_input(x, u) = v`` outside the inverse's reach, or None: for error messages (numpy, slow).

    One input: a bracket grown from the range by factors of two (to 2^60 of its width) on each side,
    then bisection; where the residual does not change sign over a bracket, the smallest |residual| on it
    (:func:`_touching_root`: a root of even multiplicity, such as P = V^2 / R at rest, V = 0), accepted
    when below 1e-8 relative to v. More inputs: Newton on ``flat_input`` from the range's middle with a
    finite-difference Jacobian, accepted at the same residual. Neither searches the range itself.
    """
    def g(u: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            return np.asarray(flat_input(x, u, dbar, p), dtype=float).reshape(-1) - v

    width = np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, 1.0)
    mid = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    scale = 1e-8 * (1.0 + float(np.max(np.abs(v))))
    if v.size == 1:
        for side in (1.0, -1.0):
            a = np.array([hi[0] if side > 0 else lo[0]])
            a = mid if not np.isfinite(a[0]) else a
            ga = g(a)[0]
            start = float(a[0])
            for k in range(1, 61):
                b = a + side * (2.0**k) * width
                gb = g(b)[0]
                if np.isfinite(ga) and np.isfinite(gb) and ga * gb <= 0:
                    for _ in range(200):
                        m = 0.5 * (a + b)
                        gm = g(m)[0]
                        if not np.isfinite(gm) or gm * ga > 0:
                            a, ga = m, gm if np.isfinite(gm) else ga
                        else:
                            b = m
                    return 0.5 * (a + b)
                touch = _touching_root(lambda t: g(np.array([t]))[0], start, float(b[0]), scale)
                if touch is not None:
                    return np.array([touch])
        return None
    u = mid.astype(float).copy()
    for _ in range(60):
        r = g(u)
        if not np.all(np.isfinite(r)):
            return None
        if float(np.max(np.abs(r))) <= scale:
            return u if np.any((u < lo) | (u > hi)) else None
        h = 1e-7 * np.maximum(np.abs(u), width)
        J = np.column_stack([(g(u + h[j] * np.eye(u.size)[j]) - r) / h[j] for j in range(u.size)])
        try:
            u = u - np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            return None
    return None


def _touching_root(g: Callable[[float], float], a: float, b: float, tol: float, n: int = 32) -> float | None:
    """A point of [a, b] (excluding a) where |g| <= tol, g a scalar function without a sign change there: the
    smallest |g| of n + 1 even samples, refined by golden-section search between its neighbours; None when
    that minimum is above tol (or nowhere finite)."""
    ts = np.linspace(a, b, n + 1)[1:]
    vals = np.array([abs(g(t)) for t in ts])
    vals = np.where(np.isfinite(vals), vals, np.inf)
    i = int(np.argmin(vals))
    if not np.isfinite(vals[i]):
        return None
    lo_t, hi_t = (ts[i - 1] if i else a), (ts[i + 1] if i + 1 < ts.size else b)
    lo_t, hi_t = min(lo_t, hi_t), max(lo_t, hi_t)
    r = 0.5 * (np.sqrt(5.0) - 1.0)
    c, d = hi_t - r * (hi_t - lo_t), lo_t + r * (hi_t - lo_t)
    fc, fd = abs(g(c)), abs(g(d))
    for _ in range(120):
        if not fc > fd:  # also a NaN at d: keep the c side
            hi_t, d, fd = d, c, fc
            c = hi_t - r * (hi_t - lo_t)
            fc = abs(g(c))
        else:
            lo_t, c, fc = c, d, fd
            d = lo_t + r * (hi_t - lo_t)
            fd = abs(g(d))
    best, fbest = min(((t, f) for t, f in ((c, fc), (d, fd), (ts[i], vals[i])) if np.isfinite(f)),
                      key=lambda tf: tf[1], default=(None, np.inf))
    return float(best) if best is not None and fbest <= tol else None
