"""The plant's own samples along the plan, with their exact Jacobians (the u-held prediction of a nonlinear state map).

Call contract
-------------
With ``prediction_hold="u"`` the plant holds ``u_i = input_map(x_i, v_i, dbar_i)`` over each sample.
Where the within-sample feedback varies steeply with the state (tanh friction at rest, a coil
current rising from 1 mA to 0.9 A inside one sample), the chain linearized at each sample's start
(:mod:`.hold`) predicts the first sample badly. Here the prediction is the plant's sample itself::

    x_{i+1} = F(x_i, u_i, d_i(.)),   u_i = input_map(x_i, v_i, dbar_i)     i = 0 .. Np-1, x_0 = x(k)
    A_i = d x_{i+1} / d x_i,         B_i = d x_{i+1} / d v_i              (u_i's dependence on x_i included)

with F the simulator's integration of one sample (RK4, :data:`SUBSTEPS` substeps, more where the plant is
stiff: :func:`sample_substeps`; u held) and d_i(.) the disturbance inside the sample [t_k+i, t_k+i+1],
moving as the plant's does: with ``preview=True`` (the preview model) the Hermite polynomial through d and
its derivatives in dbar_i and dbar_{i+1} (cubic with d, d'; quintic with d, d', d''; the line through d_i
and d_{i+1} when dbar holds d alone); with ``preview=False`` (the current dbar held over the horizon) the
Taylor polynomial of dbar_i, ``d + d' s + d'' s^2 / 2`` (d held when dbar holds d alone). u_i reads d'
from dbar_i (the input map compensates the disturbance's rate), so the sample must move d as u_i assumes:
one that held d kept the compensation (a steam drum's heater, Cw hfg / hA d' = 78 kW at a demand ramp's
steepest) without the demand it compensates, and the plan under-heated by it (docs/limits.md, "A disturbance
that moves"). ``Dall (Np + 1, n_dbar)`` holds the samples' dbar_0 .. dbar_Np (:meth:`PlanSample.disturbance`):
with the preview, the current dbar and the previewed ones; without it, the current dbar and from dbar_1 on the
first sample's Taylor polynomial at its end with its derivatives zero (``hold_map``: the value the paper model
holds, and no rate for the later inputs to compensate). A stage's generated function takes ``dbar_i`` and
``dbar_{i+1}`` stacked (2 n_dbar,), rows i and i + 1 of Dall.
``X (Np, nx)`` = x(k+1 .. k+Np) and ``W3 = dX/dV`` (Np, nx,
Np*nu), the blocks ``A_i .. A_{j+1} B_j`` (:func:`~.condensing.varying_prediction`), are the
condensed prediction linearized at the plan: :func:`~.iterated.iterate` then runs a real-time
iteration (SQP step) on the discretized model, and its fixed point is a KKT point of the
sampled problem (the plant's own zero-order hold). ``PlanSample(maps, Ts, Np, p, fast_mode, preview=...)``
is built once (one mapped call, generated at construction); ``__call__(x, V, Dall)`` per iteration,
``states(x, V, Dall)`` for X alone (a plan whose merit is tested); ``stage`` and ``stage_x`` are one sample
``(x, v, [dbar_i; dbar_i+1], p)`` with and without its Jacobians (SX Functions, for the C step).
``supported(maps)`` says why not (None: supported): an input map that is not a closed-form
expression (a rootfinder), or a disturbance that dbar does not carry.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.mpc_df.condensing import varying_prediction
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.stiffness import accurate_substeps, box_mode, stable_substeps
from flatmpc.system import FlatSystem

__all__ = ["SAMPLE_TOL", "SUBSTEPS", "PlanSample", "hermite_basis", "sample_disturbance", "sample_substeps",
           "sample_taylor", "supported"]

SUBSTEPS = 4
"""RK4 substeps of one sample (the simulator's default integration), where RK4 is stable at them
(:func:`sample_substeps`)."""

SAMPLE_TOL = 1e-5
"""The relative error of the controller's RK4 sample on every mode of the box (:func:`sample_substeps`): the
quarter car's wheel hop (lambda Ts = 0.42) takes 2 substeps at it (6.9e-6; 4 give 4.2e-7, 1 gives 1.2e-4), a
model's parameters are seldom known to better than 1e-3."""


def hermite_basis(K: int, tau: float) -> tuple[list[float], list[float]]:
    """Hermite weights at tau in [0, 1] of d^(j) Ts^j at the start and the end, j < K (K = 2: cubic, 3: quintic)."""
    t2, t3, t4, t5 = tau**2, tau**3, tau**4, tau**5
    if K == 2:
        return [2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + tau], [-2 * t3 + 3 * t2, t3 - t2]
    return ([1 - 10 * t3 + 15 * t4 - 6 * t5, tau - 6 * t3 + 8 * t4 - 3 * t5, 0.5 * (t2 - 3 * t3 + 3 * t4 - t5)],
            [10 * t3 - 15 * t4 + 6 * t5, -4 * t3 + 7 * t4 - 3 * t5, 0.5 * (t3 - 2 * t4 + t5)])


def sample_disturbance(db0: ca.SX, db1: ca.SX, nd: int, orders: int, Ts: float, tau: float) -> ca.SX:
    """d (nd,) at t_i + tau Ts inside a sample from dbar at its start and end (db0, db1: (n_dbar,), derivative-major
    ``[d, d', ...]``): the Hermite polynomial of d .. d^(K-1), K = min(orders, 3) >= 2 (exact for a disturbance
    polynomial of degree 2K - 1 over the sample), or the line through the two values of d (``orders == 1``)."""
    if orders == 1:
        return (1.0 - tau) * db0[:nd] + tau * db1[:nd]
    K = min(orders, 3)
    b0, b1 = hermite_basis(K, tau)
    return sum((Ts**j * (b0[j] * db0[j * nd:(j + 1) * nd] + b1[j] * db1[j * nd:(j + 1) * nd]) for j in range(K)),
               ca.SX.zeros(nd))


def sample_taylor(db0: ca.SX, nd: int, orders: int, Ts: float, tau: float) -> ca.SX:
    """d (nd,) at t_i + tau Ts from dbar at the sample's start alone: ``sum_j d^(j) (tau Ts)^j / j!`` over the
    orders dbar holds, at most three (d alone: held)."""
    out = db0[:nd]
    fact = 1.0
    for j in range(1, min(orders, 3)):
        fact *= j
        out = out + (tau * Ts) ** j / fact * db0[j * nd:(j + 1) * nd]
    return out


def sample_substeps(system: FlatSystem, Ts: float, p: np.ndarray, x_lin: np.ndarray) -> int:
    """The RK4 substeps of the controller's samples of the plant (these, and the residual's along the plan,
    :mod:`.prediction`), from the modes of df/dx over the box and at the operating point ``x_lin``
    (:mod:`flatmpc.stiffness`).

    At most :data:`SUBSTEPS`, the simulator's default, doubled until RK4 keeps every decaying mode decaying: a
    stiff plant (tanh friction at rest: lambda = -7500 1/s, Ts = 2 ms) takes more; at 4 its sample multiplied
    rounding by about 200 per step, and the Python and the C step, equal to rounding, drifted apart by 2 %.
    Fewer where they already give the sample to :data:`SAMPLE_TOL` on every mode (:func:`~flatmpc.stiffness.
    accurate_substeps`): the residual along the plan is the step's largest part on a nonlinear plant, and one
    RK4 step holds a slow plant's sample to about 1e-9.
    """
    mode = box_mode(system, p, [x_lin])
    return accurate_substeps(mode, Ts, SAMPLE_TOL, stable_substeps(mode, Ts, SUBSTEPS))


def supported(maps: FlatnessMaps) -> str | None:
    """Why the plant's samples cannot be generated for these maps (None: they can)."""
    s = maps.system
    if s.nd and maps.n_dbar_orders < 1:
        return "the disturbance is not in dbar (no value to hold over the sample)"
    x, v, d = ca.SX.sym("x", s.nx), ca.SX.sym("v", s.nu), ca.SX.sym("dbar", maps.n_dbar)
    try:
        u = maps.input_map(x, v, d, s.p)
    except Exception:  # a map that takes numbers only (a rootfinder) cannot be written as SX
        return "the input map is not a closed-form expression"
    if not isinstance(u, ca.SX):
        return "the input map is not a closed-form expression"
    return None


class PlanSample:
    """The plant's samples and their Jacobians along a plan, one compiled call (module docstring).

    Parameters
    ----------
    maps : FlatnessMaps
        The flatness maps (their system's dynamics and input map).
    Ts : float
        Sample time [s].
    Np : int
        Horizon [steps].
    p : numpy.ndarray
        Parameters.
    fast_mode : str
        Evaluation path (:class:`~flatmpc.compiled.fast.FastFunction`).
    lazy : bool
        Compiled only when prepared (``FastFunction(lazy=True)``: beside a C step, :attr:`functions`).
    substeps : int
        RK4 substeps of a sample (:func:`sample_substeps`).
    preview : bool
        The disturbance inside each sample from dbar_i and dbar_{i+1} (True: the preview model), or from dbar_i
        alone (False: the current dbar held over the horizon) (module docstring).
    """

    def __init__(self, maps: FlatnessMaps, Ts: float, Np: int, p: np.ndarray, fast_mode: str,
                 lazy: bool = False, substeps: int = SUBSTEPS, preview: bool = True) -> None:
        s = maps.system
        nx, nu, nb, nd = s.nx, s.nu, maps.n_dbar, s.nd
        x, v, dd, pp = ca.SX.sym("x", nx), ca.SX.sym("v", nu), ca.SX.sym("dbar", 2 * nb), ca.SX.sym("p", s.n_p)
        db, db1 = dd[:nb], dd[nb:]  # dbar at the sample's start and end
        u = maps.input_map(x, v, db, pp)
        h = float(Ts) / substeps
        orders = maps.n_dbar_orders

        def d_at(tau: float) -> ca.SX:
            if not nd:
                return ca.SX.zeros(0)
            if preview:
                return sample_disturbance(db, db1, nd, orders, float(Ts), tau)
            return sample_taylor(db, nd, orders, float(Ts), tau)
        xk = x
        for j in range(substeps):
            d0, dm, d1 = d_at(j / substeps), d_at((j + 0.5) / substeps), d_at((j + 1) / substeps)
            k1 = s.f(xk, u, d0, pp)
            k2 = s.f(xk + 0.5 * h * k1, u, dm, pp)
            k3 = s.f(xk + 0.5 * h * k2, u, dm, pp)
            k4 = s.f(xk + h * k3, u, d1, pp)
            xk = xk + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        # x_{i+1} from x_i: the accumulated input and output come first (mapaccum feeds one to the other)
        acc = ca.Function("mpcdf_plan_sample", [x, v, dd, pp], [xk, ca.jacobian(xk, x), ca.jacobian(xk, v)],
                          ["x", "v", "dbar", "p"], ["x_next", "A", "B"])
        acc_x = ca.Function("mpcdf_plan_sample_x", [x, v, dd, pp], [xk], ["x", "v", "dbar", "p"], ["x_next"])
        self.stage, self.stage_x = acc, acc_x
        """One sample ``(x_i, v_i, [dbar_i; dbar_i+1], p) -> x_{i+1}, A_i, B_i`` and the sample alone
        ``-> x_{i+1}`` (SX)."""
        self.preview = bool(preview)
        T = np.zeros((nb, nb))  # dbar -> (the first sample's Taylor polynomial at its end, derivatives 0)
        fact = 1.0
        for j in range(min(orders, 3) if nd else 0):
            fact *= max(j, 1)
            T[:nd, j * nd:(j + 1) * nd] = float(Ts) ** j / fact * np.eye(nd)
        self.hold_map = T
        """(n_dbar, n_dbar): without the preview, dbar_1 .. dbar_Np of the samples = ``hold_map @ dbar``."""
        self._Dall = np.zeros((Np + 1, nb))
        X0, V, D, P = ca.MX.sym("x0", nx), ca.MX.sym("V", nu, Np), ca.MX.sym("D", 2 * nb, Np), ca.MX.sym("p", s.n_p)
        Xn, A, B = acc.mapaccum("mpcdf_plan_samples_acc", Np)(X0, V, D, ca.repmat(P, 1, Np))
        f = ca.Function("mpcdf_plan_samples", [X0, V, D, P], [Xn, A, B], ["x0", "V", "D", "p"], ["X", "A", "B"])
        self._ff = FastFunction(f, mode=fast_mode, lazy=lazy)
        self._ff.arg["p"][:] = p
        Xs = acc_x.mapaccum("mpcdf_plan_states_acc", Np)(X0, V, D, ca.repmat(P, 1, Np))
        self._fx = FastFunction(ca.Function("mpcdf_plan_states", [X0, V, D, P], [Xs], ["x0", "V", "D", "p"], ["X"]),
                                mode=fast_mode, lazy=lazy)
        self._fx.arg["p"][:] = p
        self.functions = (self._ff, self._fx)
        """Its FastFunctions (to prepare when lazy)."""
        self.Np, self.nx, self.nu, self.nb = Np, nx, nu, nb

    def disturbance(self, dbar: np.ndarray, D: np.ndarray) -> np.ndarray:
        """``Dall (Np + 1, n_dbar)``, the samples' dbar_0 .. dbar_Np, from the current dbar (n_dbar,) and the
        horizon's D (Np, n_dbar) (the preview, or dbar held): with the preview its rows, else dbar_0 = dbar and
        dbar_1 .. dbar_Np = ``hold_map @ dbar`` (module docstring). Written into a buffer of this object: the next
        call overwrites it."""
        out = self._Dall
        if not self.nb:
            return out
        out[0] = dbar
        if self.preview:
            out[1:] = D
        else:
            out[1:] = self.hold_map @ dbar
        return out

    def _set_disturbance(self, a: dict, Dall: np.ndarray) -> None:
        """The mapped input D (2 n_dbar, Np): column i dbar_i over dbar_{i+1}, from Dall (Np + 1, n_dbar)."""
        nb = self.nb
        if not nb:
            return
        buf = a["D"]
        if buf.ndim == 2:
            buf[:nb] = Dall[:-1].T
            buf[nb:] = Dall[1:].T
        else:  # one stage: the column as it is
            buf[:nb] = Dall[0]
            buf[nb:] = Dall[1]

    def __call__(self, x: np.ndarray, V: np.ndarray, Dall: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(X (Np, nx), W3 (Np, nx, Np*nu))``: the plant's samples from x (nx,) under the plan V (Np*nu,)
        [unit(v)] with dbar_0 .. dbar_Np the rows of Dall (Np + 1, n_dbar), and their Jacobian dX/dV."""
        ff, Np, nx, nu = self._ff, self.Np, self.nx, self.nu
        ff.arg["x0"][:] = x
        # a 1-D buffer holds its matrix column by column: stage-major V as it is
        a = ff.arg
        a["V"][:] = V.reshape(Np, nu).T if a["V"].ndim == 2 else V.reshape(-1)
        self._set_disturbance(a, Dall)
        ff()
        X = ff.res["X"].reshape(nx, Np, order="F").T.copy()  # its own array: the next call reuses the buffer
        A = ff.res["A"].reshape(nx, nx, Np, order="F").transpose(2, 0, 1)
        B = ff.res["B"].reshape(nx, nu, Np, order="F").transpose(2, 0, 1)
        return X, varying_prediction(A, B)[1].reshape(Np, nx, Np * nu)

    def states(self, x: np.ndarray, V: np.ndarray, Dall: np.ndarray) -> np.ndarray:
        """``X (Np, nx)`` alone (the samples of :meth:`__call__`, the same values, without their Jacobian)."""
        ff, Np, nx, nu = self._fx, self.Np, self.nx, self.nu
        a = ff.arg
        a["x0"][:] = x
        a["V"][:] = V.reshape(Np, nu).T if a["V"].ndim == 2 else V.reshape(-1)
        self._set_disturbance(a, Dall)
        ff()
        return ff.res["X"].reshape(nx, Np, order="F").T.copy()
