"""Extended and unscented Kalman filters on the augmented model, one compiled call per step.

Call contract
-------------
``est = ExtendedKalmanFilter(model, p)`` (or ``UnscentedKalmanFilter``) builds, once, one CasADi
Function of the whole step and binds it to preallocated buffers
(:class:`~flatmpc.compiled.fast.FastFunction`, generated C where a compiler is available)::

    step(s, P, w, y, p, flags) -> (s_next, P_next, dbar, preview, innovation, S)

``flags = [predict, update]`` (1.0 / 0.0): predict from the previous sample with the input w
held over the step, then update with the measurement y taken at the new sample (a sample without
a measurement, multi-rate sensors, has update 0; the first sample of a run has predict 0). Per
control step the simulator calls::

    est.reset(x0)                       # once: s = [x0; 0], P = diag(P0)
    est.step(y, w, predict, update)     # writes est.s, est.P, est.x_hat, est.dbar_hat, est.preview

============  ======================  ===========================================================
attribute     shape                   meaning
============  ======================  ===========================================================
s             (ns,)                   the augmented estimate (``model.names``)
P             (ns, ns)                its covariance
x_hat         (nx,)                   view of s: the state estimate the controller receives
dbar_hat      (n_dbar,)               the disturbance and its derivatives the controller receives
preview       (n_preview, n_dbar)     the chain's prediction over the controller's preview, or d
                                      held there, its derivatives zero (``options.preview``)
innovation    (ny,)                   y - y_hat of the last update (zeros without one)
S             (ny, ny)                its predicted covariance
============  ======================  ===========================================================

The arrays are buffers overwritten by the next step (copy to keep them).

EKF: ``s- = F(s, w)``, ``P- = A P A' + Qd`` with ``A = dF/ds`` (CasADi's forward AD of the
RK4 step), ``K = P- C' S^-1``, ``S = C P- C' + R``, ``C = dH/ds`` at s-, and the Joseph form
``P = (I - K C) P- (I - K C)' + K R K'`` (symmetrized). UKF: 2 ns + 1 sigma points of the
scaled unscented transform (alpha, beta, kappa), through F and, redrawn from (s-, P-), through H.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.errors import DimensionError
from flatmpc.estimation.model import AugmentedModel
from flatmpc.estimation.options import EstimatorOptions

__all__ = ["ExtendedKalmanFilter", "KalmanEstimator", "UnscentedKalmanFilter"]


def _sym(M: ca.SX) -> ca.SX:
    return 0.5 * (M + M.T)


class KalmanEstimator:
    """The shared part of the two filters: buffers, reset, step (module docstring).

    Parameters
    ----------
    model : AugmentedModel
        :func:`flatmpc.estimation.model.build_model`.
    p : numpy.ndarray, shape (np,)
        The model's parameters (the controller's, not the plant's).
    options : EstimatorOptions
        Tuning and the evaluation path.
    """

    kind = "kalman"

    def __init__(self, model: AugmentedModel, p: np.ndarray, options: EstimatorOptions | None = None) -> None:
        self.options = options or EstimatorOptions(kind=self.kind)  # type: ignore[arg-type]
        self.model = model
        self.name = self.kind
        pv = np.asarray(p, dtype=float).reshape(-1)
        if pv.shape != (model.system.n_p,):
            raise DimensionError(f"{self.kind}: p must have shape ({model.system.n_p},), received {np.shape(p)}.")
        fn = self._step_function()
        self._ff = FastFunction(fn, mode=self.options.fast_mode)  # type: ignore[arg-type]
        self._ff.arg["p"][:] = pv
        self.p = pv.copy()
        """The model's parameters the filter runs on (np,)."""
        self.mode = self._ff.mode
        a, r = self._ff.arg, self._ff.res
        self._a_s, self._a_P, self._a_w, self._a_y, self._a_f = a["s"], a["P"], a["w"], a["y"], a["flags"]
        self.s = r["s_next"]
        self.P = r["P_next"]
        self.x_hat = self.s[: model.nx]
        self.dbar_hat = r["dbar"]
        prev = r["preview"]
        self.preview = prev.T if prev.ndim == 2 else prev.reshape(model.n_preview, model.n_dbar)
        self.innovation = r["innovation"]
        self.S = r["S"]
        self.n_dbar = model.n_dbar
        self.n_preview = model.n_preview
        self.names = model.names

    # ------------------------------------------------------------------ symbolic step
    def _flags(self) -> ca.SX:
        return ca.SX.sym("flags", 2)

    def _finish(self, s: ca.SX, P: ca.SX, w: ca.SX, y: ca.SX, p: ca.SX, flags: ca.SX, s_out: ca.SX, P_out: ca.SX,
                innov: ca.SX, S: ca.SX) -> ca.Function:
        m = self.model
        Sel = ca.DM(m.Sel)
        dbar = ca.mtimes(Sel, s_out) if m.n_dbar else ca.SX(0, 1)
        if m.n_preview and m.n_dbar and self.options.preview == "hold":
            # d held: its value over the horizon, its derivatives zero there (a signal that stays put)
            nd = m.system.nd
            prev = ca.repmat(ca.vertcat(dbar[:nd], ca.SX.zeros(m.n_dbar - nd)), 1, m.n_preview)
        elif m.n_preview and m.n_dbar:
            prev = ca.reshape(ca.mtimes(ca.DM(m.Pre), s_out), m.n_dbar, m.n_preview)
        else:
            prev = ca.SX(max(m.n_dbar, 0), m.n_preview)
        return ca.Function(
            f"{m.system.name}_{self.kind}_step", [s, P, w, y, p, flags],
            [s_out, P_out, dbar, prev, innov, S],
            ["s", "P", "w", "y", "p", "flags"], ["s_next", "P_next", "dbar", "preview", "innovation", "S"],
        )

    def _step_function(self) -> ca.Function:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------------ run time
    def reset(self, x0: np.ndarray, s0: np.ndarray | None = None) -> None:
        """Start from the state x0 (shape (nx,)), the chains at zero (or the whole s0, shape (ns,)), P = P0."""
        m = self.model
        self.s[:] = 0.0
        self.s[: m.nx] = np.asarray(x0, dtype=float).reshape(-1)
        if s0 is not None:
            self.s[:] = np.asarray(s0, dtype=float).reshape(-1)
        self.P[...] = np.diag(m.P0_diag).reshape(self.P.shape)
        Sel, Pre = m.Sel, m.Pre
        if m.n_dbar:
            self.dbar_hat[:] = Sel @ self.s
        if m.n_preview and m.n_dbar and self.options.preview == "hold":
            self.preview[:] = 0.0
            self.preview[:, : m.system.nd] = self.dbar_hat[: m.system.nd]
        elif m.n_preview and m.n_dbar:
            self.preview[:] = (Pre @ self.s).reshape(m.n_preview, m.n_dbar)
        self.innovation[:] = 0.0

    def step(self, y: np.ndarray, w: np.ndarray, predict: bool, update: bool) -> None:
        """One sample: predict with w held over the last step (``predict``), update with y (``update``)."""
        np.copyto(self._a_s, self.s)
        np.copyto(self._a_P, self.P)
        self._a_w[:] = w
        self._a_y[:] = y
        self._a_f[0] = 1.0 if predict else 0.0
        self._a_f[1] = 1.0 if update else 0.0
        self._ff()

    def __repr__(self) -> str:
        m = self.model
        return (f"{type(self).__name__}({m.system.name!r}, states={list(m.names)}, sensors={list(m.sensors.names)}, "
                f"hold={m.hold!r}, mode={self.mode!r})")


class ExtendedKalmanFilter(KalmanEstimator):
    """The EKF (module docstring)."""

    kind = "ekf"

    def _step_function(self) -> ca.Function:
        m = self.model
        ns, ny = m.ns, m.ny
        s = ca.SX.sym("s", ns)
        P = ca.SX.sym("P", ns, ns)
        w = ca.SX.sym("w", m.nw)
        y = ca.SX.sym("y", ny)
        p = ca.SX.sym("p", m.system.n_p)
        flags = self._flags()
        Fj = ca.Function("Fj", [m.s_sym, m.w_sym, m.p_sym], [m.f_expr, ca.jacobian(m.f_expr, m.s_sym)])
        Hj = ca.Function("Hj", [m.s_sym, m.w_sym, m.p_sym], [m.h_expr, ca.jacobian(m.h_expr, m.s_sym)])
        sm, A = Fj(s, w, p)
        Pm = _sym(ca.mtimes([A, P, A.T]) + ca.DM(m.Qd))
        s1 = ca.if_else(flags[0], sm, s)
        P1 = ca.if_else(flags[0], Pm, P)
        yh, C = Hj(s1, w, p)
        R = ca.DM(m.R)
        S = _sym(ca.mtimes([C, P1, C.T]) + R)
        Kt = ca.solve(S, ca.mtimes(C, P1))  # K' = S^-1 C P1 (P1, S symmetric)
        K = Kt.T
        e = y - yh
        s2 = s1 + ca.mtimes(K, e)
        IKC = ca.DM.eye(ns) - ca.mtimes(K, C)
        P2 = _sym(ca.mtimes([IKC, P1, IKC.T]) + ca.mtimes([K, R, K.T]))
        s_out = ca.if_else(flags[1], s2, s1)
        P_out = ca.if_else(flags[1], P2, P1)
        innov = ca.if_else(flags[1], e, ca.SX.zeros(ny))
        return self._finish(s, P, w, y, p, flags, s_out, P_out, innov, S)


class UnscentedKalmanFilter(KalmanEstimator):
    """The UKF (module docstring); ``alpha``, ``beta``, ``kappa`` from the options."""

    kind = "ukf"

    def _step_function(self) -> ca.Function:
        m = self.model
        ns, ny = m.ns, m.ny
        o = self.options
        lam = o.alpha**2 * (ns + o.kappa) - ns
        gamma = float(np.sqrt(ns + lam))
        Wm = np.full(2 * ns + 1, 1.0 / (2.0 * (ns + lam)))
        Wc = Wm.copy()
        Wm[0] = lam / (ns + lam)
        Wc[0] = Wm[0] + (1.0 - o.alpha**2 + o.beta)
        s = ca.SX.sym("s", ns)
        P = ca.SX.sym("P", ns, ns)
        w = ca.SX.sym("w", m.nw)
        y = ca.SX.sym("y", ny)
        p = ca.SX.sym("p", m.system.n_p)
        flags = self._flags()
        eps = ca.DM.eye(ns) * 1e-300

        def sigma(mean: ca.SX, cov: ca.SX) -> list[ca.SX]:
            L = ca.chol(cov + eps).T  # lower triangular, L L' = cov
            pts = [mean]
            pts += [mean + gamma * L[:, i] for i in range(ns)]
            pts += [mean - gamma * L[:, i] for i in range(ns)]
            return pts

        def moments(pts: list[ca.SX], mean_w: np.ndarray) -> ca.SX:
            acc = 0
            for wi, x in zip(mean_w, pts, strict=True):
                acc = acc + float(wi) * x
            return acc

        pts = sigma(s, P)
        prop = [m.F(x, w, p) for x in pts]
        sm = moments(prop, Wm)
        Pm = ca.DM(m.Qd)
        for wi, x in zip(Wc, prop, strict=True):
            dx = x - sm
            Pm = Pm + float(wi) * ca.mtimes(dx, dx.T)
        Pm = _sym(Pm)
        s1 = ca.if_else(flags[0], sm, s)
        P1 = ca.if_else(flags[0], Pm, P)
        pts2 = sigma(s1, P1)
        Ys = [m.H(x, w, p) for x in pts2]
        yh = moments(Ys, Wm)
        R = ca.DM(m.R)
        S = R
        Pxy = ca.SX.zeros(ns, ny)
        for wi, x, yy in zip(Wc, pts2, Ys, strict=True):
            dy = yy - yh
            S = S + float(wi) * ca.mtimes(dy, dy.T)
            Pxy = Pxy + float(wi) * ca.mtimes(x - s1, dy.T)
        S = _sym(S)
        K = ca.solve(S, Pxy.T).T
        e = y - yh
        s2 = s1 + ca.mtimes(K, e)
        P2 = _sym(P1 - ca.mtimes([K, S, K.T]))
        s_out = ca.if_else(flags[1], s2, s1)
        P_out = ca.if_else(flags[1], P2, P1)
        innov = ca.if_else(flags[1], e, ca.SX.zeros(ny))
        return self._finish(s, P, w, y, p, flags, s_out, P_out, innov, S)
