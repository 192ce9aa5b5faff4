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
blocks before it known:

- a block linear in its unknowns: solved exactly (one scalar division, or a symbolic linear solve);
- a scalar nonlinear block: a safeguarded Newton iteration (Newton inside a bracket kept by
  bisection, a fixed number of iterations, then one plain Newton step so that derivatives of the
  result are the implicit function's). The bracket is the unknown's box range, widened on one side,
  then the other, then both, by factors of two up to 2^7 of its width, until the residual changes
  sign; none: NaN. Written as SX, so the whole inverse
  stays an explicit expression that can be generated to C with the rest;
- any other block: CasADi's Newton rootfinder along a homotopy from the box's nominal point,
  ``H(w, s) = R(w) - (1 - s) R(w_nom)`` at s = 1/K, ..., 1, each stage seeded with the previous
  one's solution (a continuation that follows the solution branch through the nominal point), its
  result replaced by NaN when the final residual is not small.

Solutions are unique on a block exactly when the verification's round trips pass there; the
verification (``verify.py``) is what says so for the box.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["Inverse", "solve_equations"]

_SCALAR_ITERATIONS = 48
_WIDENINGS = 7
_HOMOTOPY_STAGES = 8
_NEWTON_OPTS = {
    "abstol": 1e-13,
    "abstolStep": 1e-13,
    "max_iter": 30,
    "error_on_fail": False,
    "print_iteration": False,
}
_RESIDUAL_TOL = 1e-8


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
    """Root in t of the scalar ``expr(t, args)`` by safeguarded Newton in the first bracket with a sign change."""
    g_fun = ca.Function("g", [t_sym, *args], [expr])
    dg_fun = ca.Function("dg", [t_sym, *args], [ca.jacobian(expr, t_sym)])

    def g(t: ca.SX) -> ca.SX:
        return g_fun(t, *args)

    def dg(t: ca.SX) -> ca.SX:
        return dg_fun(t, *args)

    width = hi - lo
    candidates = [(lo, hi)]
    for k in range(1, _WIDENINGS + 1):
        grow = (2.0**k - 1.0) * width  # each side alone first: one side may be a domain boundary (sqrt, log)
        candidates += [(lo, hi + grow), (lo - grow, hi), (lo - grow, hi + grow)]
    a = ca.SX(np.nan)
    b = ca.SX(np.nan)
    for ak, bk in reversed(candidates):  # the first candidate with a sign change wins
        brackets = g(ak) * g(bk) <= 0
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
    return ca.if_else(ca.fabs(step) <= ca.fabs(b - a) + 1e-12 * (1 + ca.fabs(t)), t - step, t)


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
) -> Inverse:
    """Solve ``residual(w, args) = 0`` for w (module docstring)."""
    n = w.numel()
    J = ca.jacobian(residual, w)
    plan = _blocks(J.sparsity(), n)
    w_cur = ca.SX(ca.DM(nominal))  # unknowns not solved yet sit at the nominal point (they do not appear)
    notes: list[str] = []
    mx_blocks: list[tuple[list[int], list[int]]] = []
    solved: list[ca.SX | None] = [None] * n
    explicit = True
    for eqs, unk in plan:
        if not explicit:
            mx_blocks.append((eqs, unk))
            continue
        wb = w[unk]
        Rb = ca.substitute(residual[eqs], w, ca.vertcat(*[(w[j] if j in unk else w_cur[j]) for j in range(n)]))
        Jb = ca.jacobian(Rb, wb)
        label = ", ".join(str(w[j]) for j in unk)
        if not ca.depends_on(Jb, wb):
            w0 = ca.DM(nominal[unk])
            R0 = ca.substitute(Rb, wb, w0)
            J0 = ca.substitute(Jb, wb, w0)
            sol = w0 - (R0 / J0 if len(unk) == 1 else ca.solve(J0, R0))
            notes.append(f"linear {label}")
        elif len(unk) == 1:
            j = unk[0]
            sol = _scalar_solve(Rb, wb, args, float(lo[j]), float(hi[j]), float(nominal[j]))
            notes.append(f"scalar Newton {label}")
        else:
            explicit = False
            mx_blocks.append((eqs, unk))
            continue
        for k, j in enumerate(unk):
            solved[j] = ca.simplify(sol[k]) if len(unk) == 1 else sol[k]
        w_cur = ca.vertcat(*[(solved[j] if solved[j] is not None else ca.SX(float(nominal[j]))) for j in range(n)])
    if explicit:
        fun = ca.Function(name, args, [w_cur], arg_names, [out_name])
        return Inverse(fun, True, tuple(notes))
    return _with_rootfinders(residual, w, args, arg_names, nominal, name, out_name, w_cur, mx_blocks, notes)


def _with_rootfinders(
    residual: ca.SX,
    w: ca.SX,
    args: list[ca.SX],
    arg_names: list[str],
    nominal: np.ndarray,
    name: str,
    out_name: str,
    w_explicit: ca.SX,
    blocks: list[tuple[list[int], list[int]]],
    notes: list[str],
) -> Inverse:
    """The blocks after the explicit ones by homotopy Newton (MX), composed with the explicit part."""
    n = w.numel()
    pre = ca.Function(f"{name}_explicit_part", args, [w_explicit])
    margs = [ca.MX.sym(an, a.sparsity()) for an, a in zip(arg_names, args, strict=True)]
    w_m = pre(*margs)
    par_sym = ca.vertcat(*[ca.vec(a) for a in args])
    par_m = ca.vertcat(*[ca.vec(a) for a in margs])
    for eqs, unk in blocks:
        wb = w[unk]
        others = [j for j in range(n) if j not in unk]
        w_other = ca.SX.sym("w_other", len(others))
        full = ca.vertcat(*[(wb[unk.index(j)] if j in unk else w_other[others.index(j)]) for j in range(n)])
        Rb = ca.substitute(residual[eqs], w, full)
        s = ca.SX.sym("s")
        r0 = ca.SX.sym("r0", len(eqs))
        H = ca.Function(f"{name}_homotopy", [wb, ca.vertcat(w_other, par_sym, s, r0)], [Rb - (1 - s) * r0])
        rf = ca.rootfinder(f"{name}_newton", "newton", H, _NEWTON_OPTS)
        R_fun = ca.Function(f"{name}_block_residual", [wb, w_other, par_sym], [Rb])
        w_other_m = ca.vertcat(*[w_m[j] for j in others]) if others else ca.MX(0, 1)
        wb_nom = ca.DM(nominal[unk])
        r_nom = R_fun(wb_nom, w_other_m, par_m)
        sol = ca.MX(wb_nom)
        for k in range(1, _HOMOTOPY_STAGES + 1):
            sol = rf(sol, ca.vertcat(w_other_m, par_m, k / _HOMOTOPY_STAGES, r_nom))
        res = R_fun(sol, w_other_m, par_m)
        scale = 1.0 + ca.norm_inf(R_fun(ca.DM.zeros(len(unk)), w_other_m, par_m)) + ca.norm_inf(r_nom)
        sol = ca.if_else(ca.norm_inf(res) <= _RESIDUAL_TOL * scale, sol, ca.MX(ca.DM.nan(len(unk))))
        w_m = ca.vertcat(*[(sol[unk.index(j)] if j in unk else w_m[j]) for j in range(n)])
        notes.append(f"Newton homotopy ({', '.join(str(w[j]) for j in unk)})")
    fun = ca.Function(name, margs, [w_m], arg_names, [out_name])
    return Inverse(fun, False, tuple(notes))
