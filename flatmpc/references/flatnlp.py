"""The planning NLP: a flat output in a basis, the state and input through the maps, limits at collocation points.

Call contract
-------------
::

    nlp = FlatNLP(maps, basis, n_intervals, limits, box, cost, p, dbar)    # built once (CasADi, IPOPT)
    sol = nlp.solve(T, start, end, phase="feasibility" | "optimal", guess=None)   # -> Solution

Decision variables: the basis coefficients c (n_outputs x n) of every flat output y_i(s),
s = (t - t0) / T in [0, 1], and the state X and input U at the m = n_intervals + 1 uniformly
spaced collocation points (the end points included). Constraints, all scaled to O(1):

* the end conditions: y_i^(j)(0), y_i^(j)(1) for j = 0..r_i from the ends' (z, v);
* the maps: ``to_flat(X_k) = z(s_k)`` and ``flat_input(X_k, U_k) = v(s_k)`` (the explicit maps:
  no Newton inside the NLP);
* X and U inside the verification box (simple bounds);
* every limited state, input and quantity inside its limit, less a relative back-off of 1e-7,
  with one slack e_l >= 0 per limited signal (relative to the limit's width).

Phase ``"feasibility"`` minimizes the slacks (always feasible inside the box): the plan is
within every limit iff every slack is ~0, and the largest slack names the limit that cannot be
met. Phase ``"optimal"`` fixes the slacks to 0 and minimizes the cost: ``None`` the integral of
|v|^2, a :class:`~flatmpc.scenario.CostWeights` (x - x_end)' Q (x - x_end) + v' R v +
(q - q_end)' W (q - q_end), or a callable ``cost(x, u, v) -> casadi scalar`` per unit time
(trapezoidal rule over the collocation points). T and the end conditions are parameters, so
one build serves every T of a minimum-time search.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import output_offsets
from flatmpc.references.basis import Basis
from flatmpc.references.endpoints import Conditions

__all__ = ["BACKOFF", "FlatNLP", "Solution"]

BACKOFF = 1e-7
"""Limits are enforced at collocation points this fraction of their width inside."""
RANGE_BACKOFF = 1e-7
"""States and inputs stay this fraction of their range's half width inside it at collocation points."""
FEASIBLE_SLACK = 1e-6
"""Largest slack (relative to the limit's width) still taken as within the limit."""
START_TOL = 1e-7
"""Largest residual of the maps' (scaled) equations at a start point still taken as a plan."""


@dataclass
class Solution:
    """One solve of the planning NLP.

    Attributes
    ----------
    ok : bool
        IPOPT converged.
    status : str
        IPOPT's return status.
    coeffs : numpy.ndarray, shape (n_outputs, n)
        The flat outputs' basis coefficients.
    X, U : numpy.ndarray, shapes (m, nx), (m, nu)
        State and input at the collocation points.
    slack : dict of name to float
        Each limited signal's slack (relative to its limit's width; 0 when within).
    cost : float
        The cost (unnormalized) of the solution.
    T : float
        The duration solved for [s].
    w : numpy.ndarray
        The raw decision vector (a warm start).
    plan : FlatTrajectory or None
        A plan outside the basis standing for this solution (the rest-to-rest polynomial, checked
        densely within every limit); coeffs, X, U and w are then its projection on the basis.
    """

    ok: bool
    status: str
    coeffs: np.ndarray
    X: np.ndarray
    U: np.ndarray
    slack: dict[str, float]
    cost: float
    T: float
    w: np.ndarray
    plan: Any = None

    @property
    def feasible(self) -> bool:
        """Converged with every slack below :data:`FEASIBLE_SLACK`."""
        return self.ok and all(v <= FEASIBLE_SLACK for v in self.slack.values())

    def worst(self) -> tuple[str, float] | None:
        """(name, slack) of the limit furthest from being met, None when all are met."""
        if not self.slack:
            return None
        name = max(self.slack, key=lambda k: self.slack[k])
        return (name, self.slack[name]) if self.slack[name] > FEASIBLE_SLACK else None


def _width(lo: float, hi: float, fallback: float) -> float:
    if np.isfinite(lo) and np.isfinite(hi):
        return max(hi - lo, 1e-12)
    b = hi if np.isfinite(hi) else lo
    return max(abs(b), fallback, 1e-12)


class FlatNLP:
    """The planning NLP of one system, basis, collocation grid, limit set and cost (module docstring).

    Parameters
    ----------
    maps : FlatnessMaps
    basis : Basis
    n_intervals : int
        Collocation intervals (m = n_intervals + 1 uniformly spaced points).
    limits : mapping of name to (lo, hi)
        Limits on states, inputs and quantities (resolved).
    box : mapping of name to (lo, hi)
        The verification box of every state and input.
    cost : None, CostWeights or callable
        Module docstring.
    p, dbar : numpy.ndarray
        Parameters and the disturbance with its derivatives (held over the plan).
    x_end, u_end : numpy.ndarray
        The end point's state and input (the reference of a CostWeights cost).
    """

    def __init__(self, maps: FlatnessMaps, basis: Basis, n_intervals: int, limits: Mapping[str, tuple[float, float]],
                 box: Mapping[str, tuple[float, float]], cost: Any, p: np.ndarray, dbar: np.ndarray,
                 x_end: np.ndarray, u_end: np.ndarray) -> None:
        system = maps.system
        self.maps, self.basis, self.p, self.dbar = maps, basis, p, dbar
        nx, nu, n = system.nx, system.nu, basis.n
        self.r = [int(r) for r in maps.relative_degrees]
        no = len(self.r)
        m = int(n_intervals) + 1
        self.m = m
        self.s = np.linspace(0.0, 1.0, m)
        lo_x = np.array([box[s.name][0] for s in system.states])
        hi_x = np.array([box[s.name][1] for s in system.states])
        lo_u = np.array([box[s.name][0] for s in system.inputs])
        hi_u = np.array([box[s.name][1] for s in system.inputs])
        self._xb, self._ub = (lo_x, hi_x), (lo_u, hi_u)
        self.x_mid, self.x_sc = 0.5 * (lo_x + hi_x), np.maximum(0.5 * (hi_x - lo_x), 1e-9)
        self.u_mid, self.u_sc = 0.5 * (lo_u + hi_u), np.maximum(0.5 * (hi_u - lo_u), 1e-9)
        d_now = dbar[: system.nd] if dbar.size >= system.nd else np.zeros(system.nd)

        cs = ca.MX.sym("c", no * n)
        Xs = ca.MX.sym("X", nx * m)
        Us = ca.MX.sym("U", nu * m)
        names = [k for k in limits if k in (*system.state_names, *system.input_names, *system.quantity_names)]
        self.limit_names = names
        es = ca.MX.sym("e", len(names))
        nzv = maps.nz + nu
        P = ca.MX.sym("P", 1 + 2 * nzv + no + 1)  # T, start (z, v), end (z, v), y scales, cost weight
        T = P[0]
        za, zb = P[1 : 1 + nzv], P[1 + nzv : 1 + 2 * nzv]
        ysc = P[1 + 2 * nzv : 1 + 2 * nzv + no]
        wc = P[-1]
        self._layout = (no, n, nx, nu, m, len(names), nzv)

        X = ca.repmat(ca.DM(self.x_mid), 1, m) + ca.repmat(ca.DM(self.x_sc), 1, m) * ca.reshape(Xs, nx, m)
        U = ca.repmat(ca.DM(self.u_mid), 1, m) + ca.repmat(ca.DM(self.u_sc), 1, m) * ca.reshape(Us, nu, m)
        C = ca.reshape(cs, n, no).T  # (no, n): row i the coefficients of y_i (scaled by ysc_i)
        Db = ca.repmat(ca.DM(dbar), 1, m) if dbar.size else ca.DM.zeros(0, m)
        Pp = ca.repmat(ca.DM(p), 1, m)
        Zx = maps.to_flat.map(m)(X, Db, Pp)  # (nz, m)
        Vx = maps.flat_input.map(m)(X, U, Db, Pp)  # (nu, m)

        g, lbg, ubg = [], [], []
        offs = output_offsets(maps)
        self._v_rows: dict[str, list[int]] = {"start": [], "end": []}
        for i, (c0, r) in enumerate(zip(offs, self.r, strict=True)):
            ci = C[i, :].T * ysc[i]
            for j, which, row, k in self._end_terms(i, c0, r):
                if j == r:
                    self._v_rows[which].append(len(lbg))
                g.append((ca.mtimes(ca.DM(row[None, :]), ci) - (za if which == "start" else zb)[k] * T**j) / ysc[i])
                lbg.append(0.0)
                ubg.append(0.0)
            for j in range(r + 1):
                Mj = ca.DM(basis.matrix(self.s, j))  # (m, n)
                along = Zx[c0 + j, :].T if j < r else Vx[i, :].T
                g.append((along * T**j - ca.mtimes(Mj, ci)) / ysc[i])
                lbg += [0.0] * m
                ubg += [0.0] * m
        self._n_eq = sum(int(x.numel()) for x in g)

        Qx = None
        if system.quantities:
            Qx = system.quantities_function.map(m)(X, U, ca.repmat(ca.DM(d_now), 1, m), Pp)
        self.widths: dict[str, tuple[float, float, float]] = {}
        self._limit_rows: dict[str, list[int]] = {}
        for k, name in enumerate(names):
            lo, hi = (float(v) for v in limits[name])
            kind, idx = system.index(name) if name not in system.quantity_names else ("quantity",
                                                                                      system.quantity_names.index(name))
            row = X[idx, :] if kind == "state" else U[idx, :] if kind == "input" else Qx[idx, :]  # type: ignore[index]
            fb = float(self.x_sc[idx]) if kind == "state" else float(self.u_sc[idx]) if kind == "input" else 1.0
            w = _width(lo, hi, fb)
            self.widths[name] = (lo, hi, w)
            self._limit_rows[name] = list(range(len(lbg), len(lbg) + m * (int(np.isfinite(hi)) + int(np.isfinite(lo)))))
            if np.isfinite(hi):
                g.append(((hi - row) / w + es[k]).T)
                lbg += [BACKOFF] * m
                ubg += [np.inf] * m
            if np.isfinite(lo):
                g.append(((row - lo) / w + es[k]).T)
                lbg += [BACKOFF] * m
                ubg += [np.inf] * m

        quad = np.full(m, 1.0 / (m - 1))
        quad[[0, -1]] *= 0.5
        V = ca.vertcat(*[(ca.mtimes(ca.DM(basis.matrix(self.s, r)), C[i, :].T * ysc[i]) / T**r).T
                         for i, r in enumerate(self.r)])  # (nu, m): v along the plan
        q_end = np.zeros(0)
        if system.quantities:
            q_end = np.asarray(system.quantities_function(x_end, u_end, d_now, p), dtype=float).reshape(-1)
        stage = self._stage(cost, system, X, U, V, Qx, x_end, q_end, m)
        J = T * ca.dot(ca.DM(quad), stage.T)
        self._J = ca.Function("plan_cost", [cs, Xs, Us, P], [J], ["c", "X", "U", "P"], ["J"])
        f = wc * J + ca.sum1(es)
        w = ca.vertcat(cs, Xs, Us, es)
        self.nw = int(w.numel())
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 400,
                "ipopt.tol": 1e-9, "ipopt.acceptable_tol": 1e-6, "ipopt.mu_strategy": "adaptive"}
        prob = {"x": w, "p": P, "f": f, "g": ca.vertcat(*g)}
        self._g = ca.Function("plan_g", [w, P], [prob["g"]])
        try:
            self._solver = ca.nlpsol("flat_plan", "ipopt", prob, {**opts, "expand": True})
        except RuntimeError as exc:  # a map CasADi cannot expand to SX: keep MX
            reraise_interrupt(exc)
            self._solver = ca.nlpsol("flat_plan", "ipopt", prob, opts)

    @staticmethod
    def _stage(cost: Any, system: Any, X: ca.MX, U: ca.MX, V: ca.MX, Qx: ca.MX | None, x_end: np.ndarray,
               q_end: np.ndarray, m: int) -> ca.MX:
        from flatmpc.scenario import CostWeights

        if cost is None:
            return ca.sum1(V**2)
        if isinstance(cost, CostWeights):
            return _weights_stage(cost, system, X, V, Qx, x_end, q_end, m)
        if callable(cost):
            return _callable_stage(cost, X, U, V, m)
        raise ConfigurationError(
            f"plan: cost must be None (the integral of |v|^2), a CostWeights or a callable cost(x, u, v) -> scalar, "
            f"received {type(cost).__name__}."
        )

    # ------------------------------------------------------------------ solving
    def parameters(self, T: float, a: Conditions, b: Conditions, wc: float) -> np.ndarray:
        """The parameter vector for duration T [s], ends a, b and cost weight wc."""
        offs = output_offsets(self.maps)
        ysc = np.array([max(abs(b.z[c] - a.z[c]), 1e-3 * max(abs(a.z[c]), abs(b.z[c])), 1e-9) for c in offs])
        return np.concatenate([[T], a.z, a.v, b.z, b.v, ysc, [wc]])

    def guess(self, traj: Any, T: float, P: np.ndarray) -> np.ndarray:
        """A decision vector from a planned trajectory over the same [t0, t0 + T] (the state clipped into the box)."""
        no, n, nx, nu, m, nl, _ = self._layout
        t = traj.t_start + self.s * T
        ysc = P[1 + 2 * self._layout[6] : 1 + 2 * self._layout[6] + no]
        ss = np.linspace(0.0, 1.0, max(4 * n, 50))
        Zs = traj.z(traj.t_start + ss * T)
        c = np.concatenate([self.basis.fit(ss, Zs[:, c0]) / ysc[i] for i, c0 in enumerate(output_offsets(self.maps))])
        try:
            X, U = traj.state_input(t, self.dbar, self.p)
        except Exception as exc:
            reraise_interrupt(exc)
            X, U = np.full((m, nx), np.nan), np.full((m, nu), np.nan)
        Xn = np.nan_to_num((X - self.x_mid) / self.x_sc, nan=0.0).clip(-0.98, 0.98)
        Un = np.nan_to_num((U - self.u_mid) / self.u_sc, nan=0.0).clip(-0.98, 0.98)
        return np.concatenate([c, Xn.reshape(-1), Un.reshape(-1), np.zeros(nl)])

    def solve(self, P: np.ndarray, w0: np.ndarray, phase: str, free_v: tuple[str, ...] = (),
              backoff: Mapping[str, float] | None = None,
              range_backoff: Mapping[str, float] | None = None, start_only: bool = False) -> Solution:
        """Solve with parameters P from w0; ``phase`` "feasibility" (slacks free) or "optimal" (slacks 0).

        ``free_v`` names the ends (``"start"``, ``"end"``) whose v is left free (not matched);
        ``backoff`` adds to a limit's back-off (relative to its width), where the plan left it
        between collocation points; ``range_backoff`` the same for a state's or input's verification
        range (relative to its half width). A feasibility solve IPOPT ends outside a limit returns
        the start point instead when that is a plan within every limit (:meth:`_start_solution`);
        ``start_only`` returns that start point (or, when it is none, w0 marked not ok) without IPOPT.
        """
        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        for name, extra in (backoff or {}).items():
            if name in self._limit_rows:
                lbg[self._limit_rows[name]] = BACKOFF + extra
        for which in free_v:
            lbg[self._v_rows[which]] = -np.inf
            ubg[self._v_rows[which]] = np.inf
        no, n, nx, nu, m, nl, _ = self._layout
        bx, bu = np.full(nx, 1.0 - RANGE_BACKOFF), np.full(nu, 1.0 - RANGE_BACKOFF)
        names = {nm: k for k, nm in enumerate(self.maps.system.state_names)}
        unames = {nm: k for k, nm in enumerate(self.maps.system.input_names)}
        for name, extra in (range_backoff or {}).items():
            if name in names:
                bx[names[name]] -= extra
            elif name in unames:
                bu[unames[name]] -= extra
        bx, bu = np.tile(bx, m), np.tile(bu, m)
        lbx = np.concatenate([np.full(no * n, -np.inf), -bx, -bu, np.zeros(nl)])
        ubx = np.concatenate([np.full(no * n, np.inf), bx, bu, np.full(nl, np.inf if phase == "feasibility" else 0.0)])
        w0 = np.array(w0, dtype=float)
        if phase != "feasibility" and nl:
            w0[-nl:] = 0.0
        if start_only:
            start = self._start_solution(P, w0, (lbg, ubg), (lbx, ubx), "not run")
            return start if start is not None else self._unpack(w0, P, False, "the start point leaves a limit")
        try:
            res = self._solver(x0=w0, p=P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            stats = self._solver.stats()
            status, ok = str(stats.get("return_status", "")), bool(stats.get("success", False))
            w = np.array(res["x"], dtype=float).reshape(-1)
        except RuntimeError as exc:  # an evaluation error (NaN) CasADi raises: a failed solve
            reraise_interrupt(exc)
            status, ok, w = f"evaluation failed: {' '.join(str(exc).split())[:120]}", False, w0
        if not np.all(np.isfinite(w)):
            ok, w = False, w0
        sol = self._unpack(w, P, ok, status)
        if phase == "feasibility" and not sol.feasible:
            start = self._start_solution(P, w0, (lbg, ubg), (lbx, ubx), status)
            if start is not None:
                return start
        return sol

    def _start_solution(self, P: np.ndarray, w0: np.ndarray, gb: tuple[np.ndarray, np.ndarray],
                        xb: tuple[np.ndarray, np.ndarray], status: str) -> Solution | None:
        """The start point as the solution when it meets every constraint within every limit (IPOPT failed from it).

        A start mapped from a plan (:meth:`guess`) satisfies the maps' equations to rounding; where
        IPOPT cannot converge from it (the maps not smooth at a singular point on the way), the
        start is still a plan within the limits, and a failure to improve on it is no verdict.
        """
        no, n, nx, nu, m, nl, _ = self._layout
        ne = self._n_eq
        (lbg, ubg), (lbx, ubx) = gb, xb
        w = np.array(w0, dtype=float)
        if nl:
            w[-nl:] = 0.0
        w[: no * n] = self._onto_ends(w[: no * n], P, lbg)
        X, U = self._mapped(w, P)
        w[no * n : no * n + nx * m] = ((X - self.x_mid) / self.x_sc).reshape(-1)
        w[no * n + nx * m : no * n + nx * m + nu * m] = np.nan_to_num((U - self.u_mid) / self.u_sc, nan=0.0).reshape(-1)
        k = w.size - nl
        if not np.all(np.isfinite(w)) or np.any(w[:k] < lbx[:k]) or np.any(w[:k] > ubx[:k]):
            return None
        g = np.array(self._g(w, P), dtype=float).reshape(-1)
        eq = np.maximum(lbg[:ne] - g[:ne], g[:ne] - ubg[:ne])
        if not np.all(np.isfinite(g)) or float(np.max(eq, initial=0.0)) > START_TOL:
            return None
        for j, name in enumerate(self.limit_names):
            rows = self._limit_rows[name]
            if rows:
                w[w.size - nl + j] = max(0.0, float(np.max(lbg[rows] - g[rows])))
        sol = self._unpack(w, P, True, f"the start point (IPOPT from it: {status})")
        return sol if sol.feasible else None

    def _end_terms(self, i: int, c0: int, r: int) -> Iterator[tuple[int, str, np.ndarray, int]]:
        """Flat output i's end conditions (its first flat coordinate at ``c0``, relative degree ``r``), in the NLP's
        row order: ``(order j, "start" or "end", the basis row of y^(j) at that end (n,), the index of its target in
        the ends' [z; v])``."""
        for j in range(r + 1):
            for s_end, which in ((0.0, "start"), (1.0, "end")):
                yield j, which, self.basis.matrix(np.array([s_end]), j)[0], c0 + j if j < r else self.maps.nz + i

    def _onto_ends(self, cs: np.ndarray, P: np.ndarray, lbg: np.ndarray) -> np.ndarray:
        """The scaled coefficients ``cs`` moved least (in norm) onto the end conditions (a fit misses them).

        An end whose v is free (its rows' lower bound -inf in ``lbg``) keeps v unconstrained.
        """
        no, n, _, _, _, _, nzv = self._layout
        T = float(P[0])
        za, zb = P[1 : 1 + nzv], P[1 + nzv : 1 + 2 * nzv]
        ysc = P[1 + 2 * nzv : 1 + 2 * nzv + no]
        free = {w for w in ("start", "end") if self._v_rows[w] and np.all(np.isneginf(lbg[self._v_rows[w]]))}
        out = np.array(cs, dtype=float).reshape(no, n)
        for i, (c0, r) in enumerate(zip(output_offsets(self.maps), self.r, strict=True)):
            rows, rhs = [], []
            for j, which, row, k in self._end_terms(i, c0, r):
                if j == r and which in free:
                    continue
                rows.append(row)
                rhs.append((za if which == "start" else zb)[k] * T**j / ysc[i])
            A, b = np.array(rows), np.array(rhs)
            out[i] += A.T @ np.linalg.lstsq(A @ A.T, b - A @ out[i], rcond=None)[0]
        return out.reshape(-1)

    def _mapped(self, w: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (m, nx), U (m, nu)): the coefficients' plan at the collocation points through from_flat and
        input_map (NaN where the input map is 0/0, on the singular set)."""
        no, n, nx, nu, m, _, nzv = self._layout
        T = float(P[0])
        ysc = P[1 + 2 * nzv : 1 + 2 * nzv + no]
        c = w[: no * n].reshape(no, n) * ysc[:, None]
        Z, V = np.zeros((m, self.maps.nz)), np.zeros((m, no))
        for i, (c0, r) in enumerate(zip(output_offsets(self.maps), self.r, strict=True)):
            for j in range(r + 1):
                col = self.basis.matrix(self.s, j) @ c[i] / T**j
                if j < r:
                    Z[:, c0 + j] = col
                else:
                    V[:, i] = col
        Db = np.tile(self.dbar[:, None], (1, m)) if self.dbar.size else np.zeros((0, m))
        Pp = np.tile(self.p[:, None], (1, m))
        with np.errstate(all="ignore"):
            X = np.array(self.maps.from_flat.map(m)(Z.T, Db, Pp), dtype=float).reshape(nx, m).T
            U = np.array(self.maps.input_map.map(m)(X.T, V.T, Db, Pp), dtype=float).reshape(nu, m).T
        return X, U

    def _unpack(self, w: np.ndarray, P: np.ndarray, ok: bool, status: str) -> Solution:
        no, n, nx, nu, m, nl, nzv = self._layout
        ysc = P[1 + 2 * nzv : 1 + 2 * nzv + no]
        c = w[: no * n].reshape(no, n) * ysc[:, None]
        k = no * n
        X = self.x_mid + self.x_sc * w[k : k + nx * m].reshape(m, nx)
        k += nx * m
        U = self.u_mid + self.u_sc * w[k : k + nu * m].reshape(m, nu)
        k += nu * m
        e = w[k : k + nl]
        cost = float(self._J(w[: no * n], w[no * n : no * n + nx * m], w[no * n + nx * m : k], P))
        slack = {name: float(max(e[i], 0.0)) for i, name in enumerate(self.limit_names)}
        return Solution(ok, status, c, X, U, slack, cost, float(P[0]), w)

    def cost_of(self, w: np.ndarray, P: np.ndarray) -> float:
        """The cost J (unnormalized) of a decision vector."""
        no, n, nx, nu, m, _, _ = self._layout
        k = no * n
        return float(self._J(w[:k], w[k : k + nx * m], w[k + nx * m : k + nx * m + nu * m], P))


def _weights_stage(cost: Any, system: Any, X: ca.MX, V: ca.MX, Qx: ca.MX | None, x_end: np.ndarray,
                   q_end: np.ndarray, m: int) -> ca.MX:
    """(x - x_end)' Q (x - x_end) + v' R v + (q - q_end)' W (q - q_end) at every collocation point (1, m)."""
    qd = np.diag(cost.Q_matrix(system.state_names))
    rd = np.diag(cost.R_matrix(system.nu))
    out = ca.mtimes(ca.DM(qd).T, (X - ca.repmat(ca.DM(x_end), 1, m)) ** 2) + ca.mtimes(ca.DM(rd).T, V**2)
    if Qx is not None:
        wq = cost.quantity_vector(system.quantity_names)
        out = out + ca.mtimes(ca.DM(wq).T, (Qx - ca.repmat(ca.DM(q_end), 1, m)) ** 2)
    return out


def _callable_stage(cost: Callable[..., Any], X: ca.MX, U: ca.MX, V: ca.MX, m: int) -> ca.MX:
    nx, nu = X.shape[0], U.shape[0]
    xs, us, vs = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("v", V.shape[0])
    try:
        expr = cost(xs, us, vs)
        fn = ca.Function("plan_stage", [xs, us, vs], [ca.SX(expr)], ["x", "u", "v"], ["l"])
    except Exception as exc:
        reraise_interrupt(exc)
        raise ConfigurationError(
            f"plan: the cost function must take CasADi symbols (x ({nx},), u ({nu},), v ({V.shape[0]},)) and return "
            f"a scalar expression; calling it raised {type(exc).__name__}: {exc}. Use casadi operations (ca.sin, "
            "**, ...)."
        ) from None
    if fn.size_out(0) != (1, 1):
        raise ConfigurationError(f"plan: the cost function must return a scalar, returned shape {fn.size_out(0)}.")
    return fn.map(m)(X, U, V)
