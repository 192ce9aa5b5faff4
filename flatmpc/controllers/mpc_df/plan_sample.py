"""The plant's own samples along the plan, with their exact Jacobians (the u-held prediction of a nonlinear state map).

Call contract
-------------
With ``prediction_hold="u"`` the plant holds ``u_i = input_map(x_i, v_i, dbar_i)`` over each sample.
Where the within-sample feedback varies steeply with the state (tanh friction at rest, a coil
current rising from 1 mA to 0.9 A inside one sample), the chain linearized at each sample's start
(:mod:`.hold`) predicts the first sample badly. Here the prediction is the plant's sample itself::

    x_{i+1} = F(x_i, u_i, d_i),   u_i = input_map(x_i, v_i, dbar_i)      i = 0 .. Np-1, x_0 = x(k)
    A_i = d x_{i+1} / d x_i,      B_i = d x_{i+1} / d v_i                (u_i's dependence on x_i included)

with F the simulator's integration of one sample (RK4, :data:`SUBSTEPS` substeps, more where the plant is
stiff: :func:`sample_substeps`; u and d held),
d_i the disturbance's value in dbar_i. ``X (Np, nx)`` = x(k+1 .. k+Np) and ``W3 = dX/dV`` (Np, nx,
Np*nu), the blocks ``A_i .. A_{j+1} B_j`` (:func:`~.condensing.varying_prediction`), are the
condensed prediction linearized at the plan: :func:`~.iterated.iterate` then runs a real-time
iteration (SQP step) on the discretized model, and its fixed point is a KKT point of the
sampled problem (the plant's own zero-order hold). ``PlanSample(maps, Ts, Np, p, fast_mode)`` is
built once (one mapped call, generated at construction); ``__call__(x, V, D)`` per iteration,
``states(x, V, D)`` for X alone (a plan whose merit is tested); ``stage`` and ``stage_x`` are one sample
with and without its Jacobians (SX Functions, for the C step).
``supported(maps)`` says why not (None: supported): an input map that is not a closed-form
expression (a rootfinder), or a disturbance that dbar does not carry.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.mpc_df.condensing import varying_prediction
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.stiffness import box_points, stable_substeps, stiff_mode
from flatmpc.system import FlatSystem

__all__ = ["SUBSTEPS", "PlanSample", "sample_substeps", "supported"]

SUBSTEPS = 4
"""RK4 substeps of one sample (the simulator's default integration), where RK4 is stable at them
(:func:`sample_substeps`)."""


def sample_substeps(system: FlatSystem, Ts: float, p: np.ndarray, x_lin: np.ndarray) -> int:
    """The RK4 substeps of the controller's samples of the plant (these, and the residual's along the plan,
    :mod:`.prediction`): :data:`SUBSTEPS`, the simulator's default, doubled until RK4 keeps every decaying mode of
    df/dx over the box (and at the operating point ``x_lin``) decaying (:mod:`flatmpc.stiffness`). A stiff plant
    (tanh friction at rest: lambda = -7500 1/s, Ts = 2 ms) takes more: at 4 its sample multiplied rounding by
    about 200 per step, and the Python and the C step, equal to rounding, drifted apart by 2 %."""
    u = np.array([0.5 * (s.range[0] + s.range[1]) for s in system.inputs], dtype=float)
    d = np.zeros(system.nd)
    mode = stiff_mode(system, box_points(system, [x_lin]), u, d, np.asarray(p, dtype=float))
    return stable_substeps(mode, Ts, SUBSTEPS)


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
    """

    def __init__(self, maps: FlatnessMaps, Ts: float, Np: int, p: np.ndarray, fast_mode: str,
                 lazy: bool = False, substeps: int = SUBSTEPS) -> None:
        s = maps.system
        nx, nu, nb, nd = s.nx, s.nu, maps.n_dbar, s.nd
        x, v, db, pp = ca.SX.sym("x", nx), ca.SX.sym("v", nu), ca.SX.sym("dbar", nb), ca.SX.sym("p", s.n_p)
        u = maps.input_map(x, v, db, pp)
        d = db[:nd] if nd else ca.SX.zeros(0)  # dbar is derivative-major: its first nd entries are d
        h = float(Ts) / substeps
        xk = x
        for _ in range(substeps):
            k1 = s.f(xk, u, d, pp)
            k2 = s.f(xk + 0.5 * h * k1, u, d, pp)
            k3 = s.f(xk + 0.5 * h * k2, u, d, pp)
            k4 = s.f(xk + h * k3, u, d, pp)
            xk = xk + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        # x_{i+1} from x_i: the accumulated input and output come first (mapaccum feeds one to the other)
        acc = ca.Function("mpcdf_plan_sample", [x, v, db, pp], [xk, ca.jacobian(xk, x), ca.jacobian(xk, v)],
                          ["x", "v", "dbar", "p"], ["x_next", "A", "B"])
        acc_x = ca.Function("mpcdf_plan_sample_x", [x, v, db, pp], [xk], ["x", "v", "dbar", "p"], ["x_next"])
        self.stage, self.stage_x = acc, acc_x
        """One sample ``(x_i, v_i, dbar_i, p) -> x_{i+1}, A_i, B_i`` and the sample alone ``-> x_{i+1}`` (SX)."""
        X0, V, D, P = ca.MX.sym("x0", nx), ca.MX.sym("V", nu, Np), ca.MX.sym("D", nb, Np), ca.MX.sym("p", s.n_p)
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

    def __call__(self, x: np.ndarray, V: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(X (Np, nx), W3 (Np, nx, Np*nu))``: the plant's samples from x (nx,) under the plan V (Np*nu,)
        [unit(v)] with dbar_i the rows of D (Np, n_dbar), and their Jacobian dX/dV."""
        ff, Np, nx, nu = self._ff, self.Np, self.nx, self.nu
        ff.arg["x0"][:] = x
        # a 1-D buffer holds its matrix column by column: stage-major V and D as they are
        a = ff.arg
        a["V"][:] = V.reshape(Np, nu).T if a["V"].ndim == 2 else V.reshape(-1)
        if self.nb:
            a["D"][:] = D.T if a["D"].ndim == 2 else D.reshape(-1)
        ff()
        X = ff.res["X"].reshape(nx, Np, order="F").T.copy()  # its own array: the next call reuses the buffer
        A = ff.res["A"].reshape(nx, nx, Np, order="F").transpose(2, 0, 1)
        B = ff.res["B"].reshape(nx, nu, Np, order="F").transpose(2, 0, 1)
        return X, varying_prediction(A, B)[1].reshape(Np, nx, Np * nu)

    def states(self, x: np.ndarray, V: np.ndarray, D: np.ndarray) -> np.ndarray:
        """``X (Np, nx)`` alone (the samples of :meth:`__call__`, the same values, without their Jacobian)."""
        ff, Np, nx, nu = self._fx, self.Np, self.nx, self.nu
        a = ff.arg
        a["x0"][:] = x
        a["V"][:] = V.reshape(Np, nu).T if a["V"].ndim == 2 else V.reshape(-1)
        if self.nb:
            a["D"][:] = D.T if a["D"].ndim == 2 else D.reshape(-1)
        ff()
        return ff.res["X"].reshape(nx, Np, order="F").T.copy()
