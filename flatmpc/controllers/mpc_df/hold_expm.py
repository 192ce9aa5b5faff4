"""The u-held chain's matrix exponential per stage as one generated Function (no scipy per step).

Call contract
-------------
``he = HoldExponential(maps, Ts, K0, n_stages, mode)`` (constructor of the controller, where
``hold_update_tol`` re-discretizes the u-held prediction) builds once the augmented generator
``G(K)`` of :func:`~.hold.discretize_feedback` as CasADi expressions of K and its exponential
``expm(G h)`` by Higham's scaling and squaring with the [13/13] Pade approximant, the number of
squarings s fixed here from the norm at the constructed K0 (:func:`squarings_for`), mapped over
``n_stages`` stages and bound through a :class:`~flatmpc.compiled.fast.FastFunction` (generated C
where a compiler exists). The generator is balanced first (:func:`balancing`, powers of two from
K0, exact): the flat coordinates' units are decades apart (the quarter car's ``||G Ts||_1`` is
3.2e3, balanced 0.88), so no squaring is needed where the unbalanced matrix needed 13. The
chain's structure is compiled in; K, Kd, h, 1/Ts and the balancing are inputs, so one cached
library serves every controller of that structure. Per re-discretization::

    hold = he.discretize(K, Kd)   # K (n_stages, nu, nz), Kd (n_stages, nu, n_dbar) -> HoldDiscretization

equal to ``discretize_feedback(maps, Ts, K, Kd)`` (scipy's expm) to rounding (tests: 1e-12 relative
to each array's largest entry): one FastFunction call and a few numpy reshapes. Guard: when some
stage's balanced ``||G Ts||_1`` (an output of the same call) exceeds what s squarings cover
(``THETA_13 2^s``; the plan's K moved far from K0), the generator is first re-balanced at the plan's K where
that lowers the norm by :data:`REBALANCE_GAIN` (``rebalance=True``; a valve whose position gain went from 0
to 1e4: balanced norm 1e13 for an exponential near the identity; ``n_rebalanced`` counts them); where the
norm still exceeds it, the call is repeated at ``h = Ts / 2^j`` and the stack squared j more times in numpy,
so the result keeps the approximant's accuracy whatever K (``n_extra_squarings`` counts those calls).

Cost (quarter car, ``highway_bump``, Np = 20, n = 11 per stage, measured 2026-12-23 on the shared
2-core machine at load 4-7): the call 57-77 us compiled, ``discretize`` about 110 us; scipy's
stacked expm of the same stages took 4.2 ms per re-discretization in that closed loop (cProfile:
0.14 s over 33).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction, FastMode
from flatmpc.controllers.mpc_df.hold import HoldDiscretization, hold_from_exponential, hold_generator
from flatmpc.flatness.maps import FlatnessMaps

__all__ = ["PADE_13", "REBALANCE_GAIN", "SQUARING_MARGIN", "THETA_13", "HoldExponential", "balance_powers_of_two",
           "balancing", "pade_expm", "squarings_for"]

THETA_13 = 5.371920351148152
"""Largest ``||X||_1`` for which the [13/13] Pade approximant of e^X is accurate to double precision
(Higham 2005, Table 2.3): the scaled matrix ``X / 2^s`` is kept below it."""

PADE_13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0,
           960960.0, 16380.0, 182.0, 1.0)
"""Coefficients b_0..b_13 of the [13/13] Pade approximant's numerator (the denominator's alternate sign)."""

REBALANCE_GAIN = 1024.0
"""A re-balancing at the plan's K is taken where it lowers the largest balanced norm by at least this factor
(ten squarings fewer): a balancing far off, not the rounding-level choice between two good ones (the C
condensing's hold, ``flatmpc_condense.c``, uses the same factor per stage)."""

SQUARING_MARGIN = 4.0
"""The norm the generated squarings cover, as a multiple of the largest constructed stage's balanced
``||G Ts||_1``: the plan's K may grow by this much before the per-call guard (module docstring) squares more."""


def pade_expm(X: ca.SX, s: int) -> ca.SX:
    """e^X by scaling and squaring: the [13/13] Pade approximant of ``X / 2^s``, squared s times (SX)."""
    n = X.shape[0]
    b = PADE_13
    A1 = X / float(2**s)
    eye = ca.SX.eye(n)
    A2 = ca.mtimes(A1, A1)
    A4 = ca.mtimes(A2, A2)
    A6 = ca.mtimes(A4, A2)
    U = ca.mtimes(A1, ca.mtimes(A6, b[13] * A6 + b[11] * A4 + b[9] * A2)
                  + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye)
    V = ca.mtimes(A6, b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * eye
    R = ca.solve(V - U, V + U)
    for _ in range(s):
        R = ca.mtimes(R, R)
    return R


def squarings_for(norm: float, margin: float = SQUARING_MARGIN) -> int:
    """The squarings s that keep ``margin norm / 2^s <= THETA_13`` (0 for a small norm)."""
    x = margin * float(norm) / THETA_13
    return max(0, math.ceil(math.log2(x))) if x > 1.0 else 0


def balance_powers_of_two(G: np.ndarray, d0: np.ndarray | None = None, sweeps: int = 30) -> np.ndarray:
    """Powers of two f (n,) that balance ``D0^-1 G D0`` further (``D = D0 diag(f)``; Parlett and Reinsch's
    iteration on the 1-norms of each row against its column, LAPACK's gebal without permutation, in numpy: the
    step's re-balancing, where scipy is not called). Exact in floating point, as :func:`balancing`."""
    M = np.abs(np.asarray(G, dtype=float))
    if d0 is not None:
        M = M * (d0[None, :] / d0[:, None])
    n = M.shape[0]
    f = np.ones(n)
    np.fill_diagonal(M, 0.0)
    for _ in range(sweeps):
        moved = False
        for i in range(n):
            c, r = float(np.sum(M[:, i])), float(np.sum(M[i, :]))
            if not (c > 0.0 and r > 0.0 and np.isfinite(c) and np.isfinite(r)):
                continue
            e = round(0.5 * math.log2(r / c))  # column times 2^e, row divided: c 2^e = r 2^-e
            if e == 0:
                continue
            g = 2.0**e
            if c * g + r / g < 0.95 * (c + r):
                M[:, i] *= g
                M[i, :] /= g
                f[i] *= g
                moved = True
        if not moved:
            break
    return f


def balancing(G: np.ndarray) -> np.ndarray:
    """Powers of two d (n,) that balance G's rows against its columns (``D^-1 G D``, D = diag(d); LAPACK's
    gebal without permutation). Exact in floating point: ``e^G = D e^(D^-1 G D) D^-1`` to the last bit of
    the balanced exponential, whose norm is far smaller when the flat coordinates' units are decades apart."""
    from scipy.linalg import matrix_balance  # construction only

    _, (d, _) = matrix_balance(G, permute=False, separate=True)
    return np.asarray(d, dtype=float)


class HoldExponential:
    """The u-held chain's exponential over ``n_stages`` stages as one FastFunction call (module docstring).

    Parameters
    ----------
    maps : FlatnessMaps
        Their chain (A, B).
    Ts : float
        Sample time [s].
    K0 : numpy.ndarray, shape (nu, nz) or (m, nu, nz)
        The constructed within-sample feedback [unit(v) / unit(z)]: the balancing and the squarings are
        chosen from it (from its first and its largest stage).
    n_stages : int
        Stages evaluated per call (Np along the plan, 1 at the measured state).
    mode : {"auto", "buffer", "compiled"}
        The FastFunction mode.
    squarings : int, optional
        Override the number of generated squarings (tests: the guard's path).
    rebalance : bool
        Whether the guard re-balances at the plan's K (:data:`REBALANCE_GAIN`) before it squares more.
    """

    def __init__(self, maps: FlatnessMaps, Ts: float, K0: np.ndarray, n_stages: int, mode: FastMode = "auto",
                 squarings: int | None = None, lazy: bool = False, rebalance: bool = True) -> None:
        A, B = np.asarray(maps.A, dtype=float), np.asarray(maps.B, dtype=float)
        nz, nu = B.shape
        self.A, self.B, self.Ts, self.nz, self.nu, self.n_stages = A, B, float(Ts), nz, nu, int(n_stages)
        self.n = n = 2 * nz + 3 * nu
        nb = self.nb = int(maps.n_dbar)
        K0 = np.asarray(K0, dtype=float).reshape(-1, nu, nz)
        G0 = hold_generator(A, B, Ts)
        Gk = G0.copy()
        Gk[:nz, :nz] = A + B @ K0[0]
        self._G0, self.rebalance = G0, bool(rebalance)
        d = balancing(Gk * self.Ts)
        self._set_balancing(d)
        self.squarings = squarings_for(float(np.max(self.norms(K0)))) if squarings is None else int(squarings)
        self.limit = THETA_13 * 2.0**self.squarings
        """Largest balanced stage norm ``||D^-1 G Ts D||_1`` the generated squarings cover."""
        self.n_extra_squarings = 0
        """Calls that squared in numpy beyond the generated squarings (module docstring)."""
        self.n_rebalanced = 0
        """Calls that re-balanced the generator at the plan's K (module docstring's guard)."""
        # the chain's structure is compiled in, its numbers (K, Kd, h, 1 / Ts and the balancing d) are inputs:
        # one cached library serves every controller of that structure
        Ks, Kds, h = ca.SX.sym("K", nu, nz), ca.SX.sym("Kd", nu, nb), ca.SX.sym("h")
        rate, ds = ca.SX.sym("rate"), ca.SX.sym("d", n)
        c0, c1, c2 = (slice(2 * nz + j * nu, 2 * nz + (j + 1) * nu) for j in range(3))
        G = ca.SX(n, n)
        G[:nz, :nz] = ca.sparsify(ca.DM(A)) + ca.mtimes(ca.sparsify(ca.DM(B)), Ks)
        G[:nz, nz : 2 * nz] = ca.sparsify(ca.DM(A))
        G[:nz, c0] = ca.sparsify(ca.DM(B))
        G[c0, c1] = rate * ca.SX.eye(nu)
        G[c1, c2] = 2.0 * rate * ca.SX.eye(nu)
        Xb = ca.mtimes(ca.diag(1.0 / ds), ca.mtimes(G * h, ca.diag(ds)))  # D^-1 G h D (d: powers of two, exact)
        Eb = pade_expm(Xb, self.squarings)
        top = ca.mtimes(ca.diag(ds[:nz]), ca.mtimes(Eb[:nz, :], ca.diag(1.0 / ds)))  # the top rows of e^(G h)
        outs = [ca.DM.eye(nz) + top[:, nz : 2 * nz], top[:, c0], ca.mtimes(top[:, c1], Kds),
                ca.mtimes(top[:, c2], Kds), Eb, ca.mmax(ca.sum1(ca.fabs(Xb)))]
        names = ["Ad", "Bd", "E1", "E2", "Eb", "norm"]
        one = ca.Function("hold_expm_stage", [Ks, Kds, h, rate, ds], [ca.densify(o) for o in outs],
                          ["K", "Kd", "h", "rate", "d"], names)
        N = self.n_stages
        Km, Kdm, hm = ca.MX.sym("K", nu, nz * N), ca.MX.sym("Kd", nu, nb * N), ca.MX.sym("h")
        rm, dm = ca.MX.sym("rate"), ca.MX.sym("d", n)
        res = list(one.map(N, "serial")(Km, Kdm, ca.repmat(hm, 1, N), ca.repmat(rm, 1, N), ca.repmat(dm, 1, N)))
        res[-1] = ca.mmax(res[-1])  # the largest stage's balanced norm
        f = ca.Function(f"hold_expm_{nz}x{nu}x{nb}_s{self.squarings}_n{N}", [Km, Kdm, hm, rm, dm], res,
                        ["K", "Kd", "h", "rate", "d"], names)
        self._ff = FastFunction(f, mode=mode, lazy=lazy)
        self._ff.arg["rate"][:] = 1.0 / self.Ts
        self._ff.arg["d"][:] = d

    def _set_balancing(self, d: np.ndarray) -> None:
        """Take the powers of two d (n,) as the balancing: the scales of :meth:`norms` and of the unbalancing."""
        self._d = d = np.asarray(d, dtype=float)
        self._scale = d[None, :] / d[:, None]  # (D^-1 X D)_ij = X_ij d_j / d_i
        self._unscale = d[:, None] / d[None, :]
        self._col_const = self.Ts * np.sum(np.abs(self._G0 * self._scale), axis=0)  # M's block is zero in G0
        self._const_max = float(np.max(self._col_const[self.nz :], initial=0.0))
        self._scale_M = self.Ts * self._scale[: self.nz, : self.nz]
        ff = getattr(self, "_ff", None)
        if ff is not None:
            ff.arg["d"][:] = d

    def _rebalance(self, K: np.ndarray, worst: float) -> float:
        """Re-balance the generator at the stage of K (n_stages, nu, nz) with the largest balanced norm when
        that lowers the largest norm by REBALANCE_GAIN (the plan's K far from the constructed one: a valve's
        position gain 1e4 where the constructed balancing was chosen at 0 gives balanced norms of 1e13 for an
        exponential near the identity, and the squarings then amplify the rounding to overflow); returns the
        largest balanced norm of the balancing kept."""
        old = self._d
        i = int(np.argmax(self.norms(K)))
        G = self._G0.copy()
        G[: self.nz, : self.nz] = self.A + self.B @ K[i]
        self._set_balancing(old * balance_powers_of_two(G * self.Ts, old))
        new = float(np.max(self.norms(K)))
        if not new * REBALANCE_GAIN < worst:
            self._set_balancing(old)
            return worst
        self.n_rebalanced += 1
        return new

    @property
    def mode(self) -> str:
        """The exponentials' evaluation path (``"compiled"`` or ``"buffer"``)."""
        return str(self._ff.mode)

    def norms(self, K: np.ndarray) -> np.ndarray:
        """The balanced ``||D^-1 G Ts D||_1`` per stage for K (m, nu, nz) (numpy, no CasADi)."""
        M = self.A + np.matmul(self.B, K)
        cols = np.sum(np.abs(M * self._scale_M), axis=-2) + self._col_const[: self.nz]  # the first nz columns
        return np.maximum(np.max(cols, axis=-1), self._const_max)

    def _call(self, K: np.ndarray, Kd: np.ndarray, h: float) -> None:
        ff = self._ff
        ff.arg["K"][:] = K.transpose(1, 0, 2).reshape(ff.arg["K"].shape)  # (nu, N nz), 1-D for one row or column
        if self.nb:
            ff.arg["Kd"][:] = Kd.transpose(1, 0, 2).reshape(ff.arg["Kd"].shape)
        ff.arg["h"][:] = h
        ff()

    def _stack(self, name: str, cols: int) -> np.ndarray:
        """Output ``name`` (rows, cols N) as a C-contiguous stack (N, rows, cols)."""
        r = self._ff.res[name]
        return np.ascontiguousarray(r.reshape(r.shape[0], self.n_stages, cols).transpose(1, 0, 2))

    def exponentials(self, K: np.ndarray) -> np.ndarray:
        """``expm(G(K_i) Ts)`` per stage, (n_stages, n, n), for K (n_stages, nu, nz) (the guard's squarings
        included)."""
        K = np.asarray(K, dtype=float).reshape(self.n_stages, self.nu, self.nz)
        return self._exponentials(K, np.zeros((self.n_stages, self.nu, self.nb)))

    def _exponentials(self, K: np.ndarray, Kd: np.ndarray) -> np.ndarray:
        self._call(K, Kd, self.Ts)
        return self._squared(K, Kd)[0]

    def _squared(self, K: np.ndarray, Kd: np.ndarray) -> tuple[np.ndarray, int]:
        """e^(G Ts) from the last call, re-balanced at K when that lowers its norm, re-called at ``Ts / 2^j`` and
        squared j times when its norm asks."""
        worst = float(self._ff.res["norm"][0])
        if self.rebalance and np.isfinite(worst) and worst > self.limit:
            better = self._rebalance(K, worst)
            if better < worst:
                worst = better
                self._call(K, Kd, self.Ts)
        extra = math.ceil(math.log2(worst / self.limit)) if np.isfinite(worst) and worst > self.limit else 0
        if extra:
            self.n_extra_squarings += 1
            self._call(K, Kd, self.Ts / 2.0**extra)
        # squared in the chain's own units: the balancing chosen at the constructed K can make the balanced
        # matrix's entries overflow under squaring where the exponential itself is moderate (a valve's steep
        # feedback: balanced entries past 1e308, e^(G Ts) within 2)
        E = self._stack("Eb", self.n) * self._unscale
        for _ in range(extra):
            E = np.matmul(E, E)
        return E, extra

    def discretize(self, K: np.ndarray, Kd: np.ndarray) -> HoldDiscretization:
        """The stacked :class:`~.hold.HoldDiscretization` of :func:`~.hold.discretize_feedback` for (K, Kd),
        K (n_stages, nu, nz), Kd (n_stages, nu, n_dbar)."""
        N, nu, nz, nb = self.n_stages, self.nu, self.nz, self.nb
        K = np.asarray(K, dtype=float).reshape(N, nu, nz)
        Kd = np.asarray(Kd, dtype=float).reshape(N, nu, nb)
        self._call(K, Kd, self.Ts)
        worst = float(self._ff.res["norm"][0])
        if np.isfinite(worst) and worst > self.limit:
            E, extra = self._squared(K, Kd)
            if not extra:  # re-balanced within the generated squarings: the last call's outputs are the hold
                return self._held(K, Kd)
            return hold_from_exponential(E, K, Kd, nz, nu)
        return self._held(K, Kd)

    def _held(self, K: np.ndarray, Kd: np.ndarray) -> HoldDiscretization:
        """The last call's hold outputs as a :class:`~.hold.HoldDiscretization`."""
        nz, nu, nb = self.nz, self.nu, self.nb
        E = np.stack([self._stack("E1", nb), self._stack("E2", nb)], axis=1)
        return HoldDiscretization("u", self._stack("Ad", nz), self._stack("Bd", nu), E, K.copy(), Kd.copy())
