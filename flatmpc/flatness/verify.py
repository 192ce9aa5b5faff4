"""Verification of derived flatness maps on the box: round trips, branches, singular decoupling.

Call contract
-------------
``verify_maps(funcs, system, ranges, dbar_names, n_samples, seed, tol, singular_tol, singular_starts,
relative_degrees) -> Verification`` (:class:`~flatmpc.flatness.verification.Verification`)

``funcs`` holds the CasADi Functions ``to_flat``, ``from_flat``, ``flat_input``, ``input_map``,
``decoupling`` and the SX decoupling matrix ``Bdec`` with its dbar symbols.

Method
------
1. ``n_samples`` scrambled Sobol points of the box (states, inputs, dbar; parameters at their
   defaults).
2. At each point: ``x -> z -> x'`` and ``(x, u) -> v -> u' -> v'``. A point fails when an inverse
   returns no solution (NaN), returns another solution than the sampled one (another branch: the
   forward map agrees, the point does not), or the decoupling matrix is numerically singular.
3. From the worst points, a local search (three rounds of 32 points in a shrinking neighbourhood,
   kept inside the box) looks for larger errors, so that a small region where an inverse fails is
   found and reported by one of its points even between the samples.
4. When the decoupling matrix varies, its singular set is searched for (IPOPT minimising
   ``det^2``, or the smallest singular value's square, from the points where it is smallest; for
   one input, a sampled sign change proves a zero in a connected box).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.errors import DimensionError, NotFlatError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.flatness.sampling import sobol_points
from flatmpc.flatness.verification import Verification
from flatmpc.system import FlatSystem

__all__ = ["MapFunctions", "round_trip_errors", "verify_maps"]

_LOCAL_ROUNDS = 3
_LOCAL_POINTS = 32
_LOCAL_STARTS = 4


@dataclass(frozen=True, eq=False)
class MapFunctions:
    """The Functions and expressions the verification evaluates."""

    to_flat: ca.Function
    from_flat: ca.Function
    flat_input: ca.Function
    input_map: ca.Function
    decoupling: ca.Function
    Bdec: ca.SX
    dbar: ca.SX


def _mapped(fun: ca.Function, *args: np.ndarray) -> np.ndarray:
    n = args[0].shape[1]
    out = fun.map(n)(*args)
    out = out[0] if isinstance(out, tuple) else out
    return np.asarray(out, dtype=float)


def _rel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per column ``|a - b|_inf / (1 + |b|_inf)``; inf where it is not finite (never NaN)."""
    if a.shape[0] == 0:
        return np.zeros(a.shape[1])
    with np.errstate(invalid="ignore"):
        err = np.max(np.abs(a - b), axis=0) / (1.0 + np.max(np.abs(b), axis=0))
    return np.where(np.all(np.isfinite(a), axis=0) & np.isfinite(err), err, np.inf)


class _Checker:
    """Round-trip errors at batches of points w = (x, u, dbar) stacked as columns."""

    def __init__(self, funcs: MapFunctions, system: FlatSystem, n_dbar: int) -> None:
        self.f, self.system = funcs, system
        self.nx, self.nu, self.n_dbar = system.nx, system.nu, n_dbar

    def split(self, W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        nx, nu = self.nx, self.nu
        P = np.tile(self.system.p_default[:, None], (1, W.shape[1]))
        return W[:nx], W[nx:nx + nu], W[nx + nu:], P

    def errors(self, W: np.ndarray) -> dict[str, np.ndarray]:
        X, U, DB, P = self.split(W)
        f = self.f
        Z = _mapped(f.to_flat, X, DB, P)
        X_rt = _mapped(f.from_flat, Z, DB, P)
        V = _mapped(f.flat_input, X, U, DB, P)
        U_rt = _mapped(f.input_map, X, V, DB, P)
        okx = np.all(np.isfinite(X_rt), axis=0)
        Z_rt = np.full_like(Z, np.nan)
        if np.any(okx):
            Z_rt[:, okx] = _mapped(f.to_flat, X_rt[:, okx], DB[:, okx], P[:, okx])
        ok = np.all(np.isfinite(U_rt), axis=0)
        V_rt = np.full_like(V, np.nan)
        if np.any(ok):
            V_rt[:, ok] = _mapped(f.flat_input, X[:, ok], U_rt[:, ok], DB[:, ok], P[:, ok])
        return {
            "x": _rel(X_rt, X),
            "z": _rel(Z_rt, Z),
            "v": _rel(V_rt, V),
            "u": _rel(U_rt, U),
            "x_nan": ~np.all(np.isfinite(X_rt), axis=0),
            "u_nan": ~ok,
            "X_rt": X_rt,
            "U_rt": U_rt,
        }


def round_trip_errors(maps: FlatnessMaps, points: np.ndarray) -> dict[str, np.ndarray]:
    """Relative round-trip errors of derived maps at given points.

    Parameters
    ----------
    maps : FlatnessMaps
        Derived maps.
    points : numpy.ndarray, shape (nx + nu + n_dbar, n)
        One point per column: states, inputs, then dbar (the names in that order:
        ``system.state_names + system.input_names + maps.dbar_names``).

    Returns
    -------
    dict of str to numpy.ndarray, each of shape (n,)
        ``"x"``: ``|from_flat(to_flat(x)) - x|_inf / (1 + |x|_inf)``; ``"u"`` and ``"v"``: the same
        for the input map's u and the v it gives (inf where an inverse returned no solution).
    """
    W = np.asarray(points, dtype=float)
    expected = maps.system.nx + maps.system.nu + maps.n_dbar
    if W.ndim != 2 or W.shape[0] != expected:
        raise DimensionError(
            f"round_trip_errors: expected points of shape ({expected}, n) (states, inputs, dbar per column), "
            f"received {W.shape}."
        )
    funcs = MapFunctions(maps.to_flat, maps.from_flat, maps.flat_input, maps.input_map, maps.decoupling, None,
                         maps.dbar)
    err = _Checker(funcs, maps.system, maps.n_dbar).errors(W)
    return {k: err[k] for k in ("x", "u", "v")}


def _worst_score(err: dict[str, np.ndarray]) -> np.ndarray:
    return np.maximum(np.maximum(err["x"], err["v"]), err["u"])


def _local_search(
    checker: _Checker, W: np.ndarray, score: np.ndarray, lo: np.ndarray, hi: np.ndarray, seed: int
) -> tuple[np.ndarray, float]:
    """The point of largest round-trip error near the worst samples, and that error."""
    rng = np.random.default_rng(seed + 7919)
    best_w, best = W[:, int(np.argmax(score))].copy(), float(np.max(score))
    width = np.where(hi > lo, hi - lo, 1.0)
    for k in np.argsort(-score)[:_LOCAL_STARTS]:
        centre, radius = W[:, k].copy(), 0.1
        centre_score = float(score[k])
        for _ in range(_LOCAL_ROUNDS):
            cand = centre[:, None] + radius * width[:, None] * rng.uniform(-1, 1, (W.shape[0], _LOCAL_POINTS))
            cand = np.clip(cand, lo[:, None], hi[:, None])
            s = _worst_score(checker.errors(cand))
            j = int(np.argmax(s))
            if s[j] > centre_score:
                centre, centre_score = cand[:, j].copy(), float(s[j])
            radius *= 0.3
        if centre_score > best:
            best_w, best = centre, centre_score
    return best_w, best


def _decoupling_measures(B_all: np.ndarray, nu: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numerical ranks, condition numbers and the conditioning measure (|det| or sigma_min) per sample."""
    blocks = B_all.reshape(nu, n, nu).transpose(1, 0, 2)  # (n, nu, nu): the k-th block is B_all[:, k*nu:(k+1)*nu]
    finite = np.all(np.isfinite(blocks), axis=(1, 2))
    safe = np.where(finite[:, None, None], blocks, 0.0)
    s = np.linalg.svd(safe, compute_uv=False)  # (n, nu), descending
    smax, smin = s[:, 0], s[:, -1]
    tol = smax * nu * np.finfo(float).eps
    ranks = np.where(smax > 0, np.sum(s > tol[:, None], axis=1), 0)
    ranks = np.where(finite, ranks, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        conds = np.where(smin > 0, smax / smin, np.inf)
    meas = np.abs(safe[:, 0, 0]) if nu == 1 else smin
    return ranks, conds, np.where(finite, meas, 0.0)


def _singular_search(
    system: FlatSystem,
    funcs: MapFunctions,
    names: tuple[str, ...],
    lo: np.ndarray,
    hi: np.ndarray,
    W: np.ndarray,
    B_all: np.ndarray,
    meas: np.ndarray,
    varies: bool,
    singular_tol: float,
    n_starts: int,
) -> dict:
    """Smallest |det| (nu = 1) / sigma_min of the decoupling matrix in the box, its ratio and point."""
    nu = system.nu
    box_max = float(np.max(meas))
    if not varies or box_max <= 0:
        return {"min": float(np.min(meas)), "max": box_max, "ratio": 1.0 if varies is False else 0.0, "point": None}
    Bdec = funcs.Bdec
    w = ca.vertcat(system.x, system.u, funcs.dbar)
    det = ca.det(Bdec) if nu > 1 else Bdec[0, 0]
    n = W.shape[1]
    if nu == 1:
        scale = box_max**2
    else:
        with np.errstate(invalid="ignore"):  # NaN blocks where the maps have no value
            dets = np.abs(np.linalg.det(B_all.reshape(nu, n, nu).transpose(1, 0, 2)))
        scale = float(np.max(np.where(np.isfinite(dets), dets, 0.0))) ** 2 or 1.0
    f = ca.substitute(det**2 / scale, system.p, ca.DM(system.p_default))
    best_val, best_w = float(np.min(meas)), W[:, int(np.argmin(meas))]
    try:
        solver = ca.nlpsol(f"{system.name}_singular_search", "ipopt", {"x": w, "f": f},
                           {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 100,
                            "ipopt.tol": 1e-14, "error_on_fail": False, "show_eval_warnings": False})
        meas_fn = ca.Function("m", [w], [ca.substitute(Bdec, system.p, ca.DM(system.p_default))])
        for k in np.argsort(meas)[: max(1, int(n_starts))]:
            sol = solver(x0=W[:, k], lbx=lo, ubx=hi)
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


def _why(err: dict[str, np.ndarray], k: int, tol: float) -> tuple[str, str]:
    """(map, reason) of the failure at column k."""
    if err["x_nan"][k]:
        return "from_flat", "the inverse state map found no solution (no bracket or Newton did not converge)"
    if err["x"][k] >= tol and err["z"][k] >= tol:
        return "from_flat", ("the inverse state map returned a state whose flat coordinates differ from the "
                             "given ones (to_flat(from_flat(z)) != z): the inverse is wrong there, not another "
                             "branch")
    if err["x"][k] >= tol:
        return "from_flat", ("the inverse state map returned another state with the same flat coordinates "
                             "(another branch)")
    if err["u_nan"][k]:
        return "input_map", "the input map found no solution (singular decoupling or Newton did not converge)"
    if err["v"][k] >= tol:
        return "input_map", "the input map's u does not reproduce v"
    return "input_map", "the input map returned another input with the same v (another branch)"


def _failure_message(
    worst_map: str, reason: str, point: Mapping[str, float], worst: float, tol: float, n_failing: int,
    n_samples: int, searched: bool,
) -> str:
    """The round-trip failure in one sentence: how many samples fail, the worst point (repr digits, so that
    it reproduces the failure), the failing map's error there and why.

    A sample or point whose inverse returns NaN has an infinite error and counts as failing; a worst point
    found by the local search between the samples is said to be one, whatever the samples' count.
    """
    share = f"{n_failing} of {n_samples} samples ({100 * n_failing / n_samples:.3g} %)"
    head = f"{worst_map} fails on {share}" if not searched else (
        f"{worst_map} fails on {share} and at a point between them found by the local search")
    error = f"relative round-trip error {worst:.3g}" if np.isfinite(worst) else "no finite round trip"
    where = ", ".join(f"{k} = {v!r}" for k, v in point.items())
    return (f"{head}; worst: {error} (tolerance {tol:g}) at {where}: {reason}; shrink the box (Signal.range or "
            "derive_flatness(box=...)) to the region where the inverse is unique")


def _inputs_at_range_end(system: FlatSystem, point: Mapping[str, float],
                         ranges: Mapping[str, tuple[float, float]]) -> list[str]:
    """The inputs whose value at ``point`` lies within 1e-3 of their range's width from one end of it."""
    out = []
    for name in system.input_names:
        lo, hi = (float(v) for v in ranges[name])
        val = float(point.get(name, np.nan))
        if np.isfinite(lo + hi) and hi > lo and min(abs(val - lo), abs(val - hi)) <= 1e-3 * (hi - lo):
            out.append(name)
    return out


def verify_maps(
    funcs: MapFunctions,
    system: FlatSystem,
    ranges: Mapping[str, tuple[float, float]],
    dbar_names: tuple[str, ...],
    n_samples: int,
    seed: int,
    tol: float,
    singular_tol: float,
    singular_starts: int,
    relative_degrees: tuple[int, ...],
) -> Verification:
    """Check the maps on the box (module docstring).

    Raises
    ------
    NotFlatError
        The decoupling matrix is singular at every sample.
    """
    nx, nu = system.nx, system.nu
    names = system.state_names + system.input_names + dbar_names
    lo = np.array([ranges[k][0] for k in names], dtype=float)
    hi = np.array([ranges[k][1] for k in names], dtype=float)
    W = sobol_points(names, ranges, n_samples, seed)
    checker = _Checker(funcs, system, len(dbar_names))
    X, U, DB, P = checker.split(W)

    B_all = _mapped(funcs.decoupling, X, U, DB, P)
    ranks, conds, meas = _decoupling_measures(B_all, nu, n_samples)
    singular = ranks < nu
    if np.all(singular):
        raise NotFlatError(
            f"the decoupling matrix dy^(r)/du is singular at all {n_samples} samples: numerical rank at most "
            f"{int(np.max(ranks))} < nu = {nu}, condition numbers {float(np.min(conds)):.3g} to "
            f"{float(np.max(conds)):.3g}. The relative degrees {tuple(relative_degrees)} are not well defined in the "
            "sampled box; choose other outputs, a box (derive_flatness(box=...)) where the inputs act on the outputs, "
            "or a dynamic extension (flatmpc.analyze(system) suggests one).",
            tuple(relative_degrees),
            nx,
        )

    err = checker.errors(W)
    score = _worst_score(err)
    failing = score >= tol
    worst_w, worst = _local_search(checker, W, score, lo, hi, seed)
    searched = worst > float(np.max(score))  # the worst point lies between the samples
    if searched:
        k_err, at = checker.errors(worst_w[:, None]), 0
    else:
        k_err, at = err, int(np.argmax(score))
        worst_w = W[:, at]
    varies = bool(ca.depends_on(funcs.Bdec, ca.vertcat(system.x, system.u, funcs.dbar)))
    search = _singular_search(system, funcs, names, lo, hi, W, B_all, meas, varies, singular_tol, singular_starts)

    rt_x, rt_v, rt_u = (float(np.max(err[k])) for k in ("x", "v", "u"))
    worst_point = None
    worst_map = worst_reason = ""
    reasons = []
    if worst >= tol:
        worst_map, worst_reason = _why(k_err, at, tol)
        worst_point = {k: float(v) for k, v in zip(names, worst_w, strict=True)}
        map_err = float(k_err["x"][at]) if worst_map == "from_flat" else float(max(k_err["u"][at], k_err["v"][at]))
        reasons.append(_failure_message(worst_map, worst_reason, worst_point, map_err, tol, int(np.sum(failing)),
                                        n_samples, searched))
    if np.any(singular):
        reasons.append(f"decoupling matrix numerically singular at {int(np.sum(singular))} of {n_samples} samples")
    if search["point"] is not None:
        where = ", ".join(f"{k} = {v:.6g}" for k, v in search["point"].items())
        ends = _inputs_at_range_end(system, search["point"], ranges)
        what = ("shrink the box (Signal.range or derive_flatness(box=...)) to the region the system operates in, or "
                "choose another flat output")
        if ends:
            what = (f"it lies at the end of {' and '.join(ends)}'s range, where an input's own effect may vanish (a "
                    "heater's P = V^2 / R at V = 0, singular for every flat output): start that range past it to "
                    "leave it out, or keep it where the system starts there (the controllers' guard takes such "
                    "starts: the plant's LQR law at the singular point)")
        reasons.append(
            f"the verification box contains a singular point of the decoupling matrix: |.| = {search['min']:.3g} "
            f"({search['ratio']:.3g} of the box's largest {search['max']:.3g}) at {where}; {what}"
        )
    return Verification(
        n_samples=int(n_samples),
        seed=int(seed),
        round_trip_state=rt_x,
        round_trip_input=max(rt_v, rt_u),
        decoupling_rank_min=int(np.min(ranks)),
        decoupling_cond_max=float(np.max(conds)),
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
        failed_fraction=float(np.mean(failing)),
        worst_error=float(worst),
        worst_point=worst_point,
        worst_map=worst_map,
        worst_reason=worst_reason,
    )
