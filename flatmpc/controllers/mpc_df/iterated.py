"""The iterated linearization of a nonlinear state map along the plan (real-time iterations on the flat chain).

Call contract
-------------
The flat chain ``Z = Phi z + Psi V (+ drift)`` is exact in z; what is nonlinear is the state
map ``x = from_flat(Z, dbar)`` through which the cost, the state rows and the actuator rows see
the plan. Linearized once at the measured state (``linearization="state"``), the whole horizon
is predicted with one S; far from that point (a reactor heating up, a motor at speed) the soft
rows and the cost are predicted wrongly. Here, with ``linearization="plan"``, every stage is
linearized at its own point of the current plan ``V_lin``::

    Z_lin = Phi z + Psi V_lin (+ drift)               (Np, nz)
    x_i  ~ from_flat(Z_lin_i, dbar_i) + S_i Psi_i (V - V_lin) = X_i + W_i (V - V_lin)
    S_i  = d from_flat / dz at (Z_lin_i, dbar_i)    (implicit-function derivatives)

with dbar_i the previewed disturbance (``"preview"``) or the current one held (``"paper"``). A plan
the maps have no state for (a motion the system cannot make, e.g. a magnet asked to push) ends the
iterations: the last solved plan, or (none yet) the controller's recovery and fallback. The
cost ``sum_i (x_i - x_ref_i)' Q (x_i - x_ref_i) + V' Rbar V``, the state rows and the actuator
rows (``u_i = input_map(x_i, v_i, dbar_i)`` linearized at (X_i, v_lin_i)) are rebuilt on that
prediction and the QP is solved; the new plan is the next ``V_lin``. The iteration stops when the
plan moves by at most ``linearization_tol`` (relative, max-norm) or after
``linearization_iterations`` solves (a fixed budget: a deterministic step time); a fixed point
is a KKT point of the flat problem with the exact state map. The first ``V_lin`` is the shifted
previous plan (v_ref, else zero, before the first one): with one iteration this is the
real-time iteration. When that plan has no state in the maps, the first ``V_lin`` is the flat
chain's LQR law rolled out over the horizon (``_law_plan``: the plan the fallback would apply).
A u-held prediction with ``hold_update_tol`` re-discretizes the chain per stage
first, with the within-sample feedback K_i = dv/dz at each stage's start on that plan (where it
moved by more than the tolerance): held-u feedback that varies with the state (tanh friction is
4000 times steeper at rest than at speed) is then predicted where the plan goes.

The chain linearizes the held-u feedback at each sample's start, badly wrong where it is steep
(the motor's first input 0.050 V where NMPC applies 0.722 V; the maglev's on the 30 V limit where
NMPC applies 27.8 V). With ``ctrl._plan_sample`` (:mod:`.plan_sample`, built for that u-held
prediction) those iterations are followed by iterations on the plant's own samples: X and W3 =
dX/dV of the RK4 samples along the plan (exact Jacobians), the same QP, a real-time iteration /
SQP step on the sampled model. They start from the lowest-merit plan of the chain iterations' plan,
the shifted previous plan and the LQR law plan (:func:`_merit`: the cost on the samples with
every row's excess at the exact penalty; a plan lower by rounding only, :data:`MERIT_RTOL`, does not
replace one before it in that order), and each QP step is backtracked on that merit
(:data:`_BACKTRACK`; the hard rows weighed by the QPs' multipliers, :data:`MERIT_WEIGHT`); a first solve
that lowers nothing keeps its start (its samples are finite: a plan to apply; its least bad step measured up to
1e5 times the start's merit near a singular set). A step whose
previous plan the samples' iterations ended on near their fixed point (the plan settled, or the last
iteration's whole QP step lowered the merit: ``state.sampled_plan``) skips the chain's iterations: the
samples' iterations start from the shifted plan or the LQR law's plan (a first QP step within the
tolerance that lowers nothing keeps that start: converged), and where they do not solve, or their first QP
step beyond the tolerance lowers nothing, the step runs the chain's iterations as a cold step does
(``chain_every_step=True``: on every step).
Measured (tests/natural_models/, Np = 10 and 20, the Python step): the QP solves per step fall from
3.4-6.0 to 1.9-3.8 (the maglev's from 3.97 to 2.16); the closed-loop cost of the maglev, the CSTR, the
tanh motor, the fluid heater and the lagged carts stays within 0.01 %, the two-actuator chain's within
0.02 % at Np = 10 and 0.9 % lower at Np = 20.

The samples' iterations also stop where the next one would settle (:func:`_next_settles`): a whole QP
step that lowered the merit, times its contraction (how far the samples along the new plan miss their
linearization, against how far they moved), within the tolerance. The maglev's steps continuing a
converged plan moved it by 0.2 of its scale and the next by 9e-4, settled: its confirming QP and the new
plan's Jacobian are not computed. Measured against the iterations without this test (the 14 systems of
tests/natural_models/ with the plant's samples, their scenarios at Np = 10 and 20, the Python step): on the
28 runs bounded both ways 1 to 53 % fewer QP solves (the maglev's coil start at Np = 10: 324 to 152); the
closed-loop cost within 0.5 % on 24, lower on 2 (the tanh motor at Np = 10 by 12 %, 8 % above NMPC-IPOPT
instead of 23 %; the propeller cart by 3 %), higher on 2 (the isolation stack by 3.6 % at Np = 10, now equal
to NMPC-IPOPT's, and by 3.0 % at Np = 20, 30 % above it instead of 26 %). The maglev's default scenario at
Np = 10 stays bounded (it diverged); the winch trolley's at Np = 20, which ended at a cost of 1.2e11 (4e4
times its Np = 10 cost), diverges.

``PlanLinearization(maps, Np, p, fast_mode)`` is built once (one mapped ``from_flat_linearization``
call per iteration); ``iterate(ctrl, x, dbar, z, S, Dr) -> (QPResult | None, iterations)`` runs one
step's iterations on the controller ``ctrl``'s prediction, rows and QP backend.

Shapes: Z_lin (Np, nz); D (Np, n_dbar); X (Np, nx); S3 (Np, nx, nz); W3 (Np, nx, Np*nu).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.mpc_df.merit import (
    HARD_TOL,
    MERIT_WEIGHT,
    _lowered,
    _merit,
    _merit_excess,
    _multiplier_weight,
)
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.qp import QPResult

__all__ = ["PlanLinearization", "iterate", "no_state_reason"]


class PlanLinearization:
    """``from_flat`` and dx/dz at every stage of a plan, one compiled call (module docstring).

    Parameters
    ----------
    maps : FlatnessMaps
        The flatness maps (``from_flat_linearization`` is used).
    Np : int
        Horizon [steps].
    p : numpy.ndarray
        Parameters.
    fast_mode : str
        Evaluation path (:class:`~flatmpc.compiled.fast.FastFunction`).
    lazy : bool
        Compiled only when prepared (``FastFunction(lazy=True)``: beside a C step, :attr:`functions`).
    """

    def __init__(self, maps: FlatnessMaps, Np: int, p: np.ndarray, fast_mode: str, lazy: bool = False) -> None:
        s = maps.system
        nz, nb, nx = maps.nz, maps.n_dbar, s.nx
        f = maps.from_flat_linearization
        fm = f.map(Np, "serial")  # a loop in the generated code: its size does not grow with Np
        Z = ca.MX.sym("Z", nz, Np)
        D = ca.MX.sym("D", nb, Np)
        P = ca.MX.sym("p", s.n_p)
        X, S, Dr = fm(Z, D, ca.repmat(P, 1, Np))
        self._ff = FastFunction(ca.Function("mpcdf_plan_lin", [Z, D, P], [X, S, Dr], ["Z", "D", "p"],
                                            ["X", "S", "Dr"]), mode=fast_mode, lazy=lazy)
        self._ff.arg["p"][:] = p
        self.functions = (self._ff,)
        """Its FastFunctions (to prepare when lazy)."""
        self.Np, self.nx, self.nz, self.nb = Np, nx, nz, nb

    def __call__(self, Zlin: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(X (Np, nx), S3 (Np, nx, nz))`` at the stages ``Zlin`` (Np, nz) with disturbances D (Np, n_dbar);
        ``dr()`` then gives dx/ddbar there, (Np, nx, n_dbar)."""
        ff = self._ff
        ff.arg["Z"][:] = Zlin.T.reshape(ff.arg["Z"].shape, order="F") if ff.arg["Z"].ndim == 2 else Zlin.reshape(-1)
        if self.nb:
            ff.arg["D"][:] = D.T.reshape(ff.arg["D"].shape, order="F") if ff.arg["D"].ndim == 2 else D.reshape(-1)
        ff()
        Np, nx, nz = self.Np, self.nx, self.nz
        X = ff.res["X"].reshape(nx, Np, order="F").T
        S3 = ff.res["S"].reshape(nx, nz, Np, order="F").transpose(2, 0, 1)
        return X, S3

    def dr(self) -> np.ndarray:
        """dx/ddbar at the stages of the last call, (Np, nx, n_dbar)."""
        if not self.nb:
            return np.zeros((self.Np, self.nx, 0))
        return self._ff.res["Dr"].reshape(self.nx, self.nb, self.Np, order="F").transpose(2, 0, 1)


def _stage_disturbance(ctrl: Any, dbar: np.ndarray) -> np.ndarray:
    """dbar at x(k+1..k+Np) (Np, n_dbar): the preview, or the current dbar held over the horizon."""
    nb, Np = ctrl.n_dbar, ctrl.Np
    if not nb:
        return np.zeros((Np, 0))
    if ctrl.preview_model:
        return ctrl.ws.dpred.reshape(Np, nb)
    return np.tile(dbar, (Np, 1))


def _law_plan(ctrl: Any, z: np.ndarray) -> np.ndarray | None:
    """The flat chain's LQR law rolled out over the horizon from z, (Np*nu,): ``v_i = clip(v_ref_i - K_z (z_i -
    z_ref_i))``, ``z_{i+1} = Ad z_i + Bd v_i`` (the reference's z at the stage starts, else the operating
    point); None without a law."""
    K = ctrl._laws.K_z
    if K is None:
        return None
    Np, nu = ctrl.Np, ctrl.nu
    if ctrl._tracker is not None:
        Z_ref = np.vstack([ctrl._tracker.Z[:1], ctrl._tracker.Z[:-1]])  # z_ref at the stage starts t .. t + (Np-1) Ts
        V_ref = np.asarray(ctrl._tracker.V, dtype=float).reshape(Np, nu)
    else:
        Z_ref = np.tile(ctrl._z_eq, (Np, 1))
        V_ref = np.zeros((Np, nu))
    V = np.empty((Np, nu))
    zi = np.array(z, dtype=float, copy=True)
    for i in range(Np):
        V[i] = np.clip(V_ref[i] - K @ (zi - Z_ref[i]), ctrl.v_min, ctrl.v_max)
        zi = ctrl.Ad @ zi + ctrl.Bd @ V[i]
    return V.reshape(-1) if np.all(np.isfinite(V)) else None


def _chain_base(ctrl: Any, z: np.ndarray, dbar: np.ndarray) -> np.ndarray:
    """Z without the plan's part, (Np, nz): the chain's free motion from z and the u-held prediction's drift."""
    base = np.matmul(ctrl.terms.Phi3, z)
    if ctrl.terms.Pd is not None or ctrl.pred.Zr is not None:
        base = base + ctrl._drift_z(dbar)
    return base


def no_state_reason(ctrl: Any, x: np.ndarray, dbar: np.ndarray) -> str | None:
    """Why a step of the plan linearization found no QP to solve, for the fallback's event (a failure path: it
    evaluates the maps again): the measured state without flat coordinates, or the first stage of the shifted
    plan (then the LQR law's) where the chain asks for flat coordinates ``from_flat`` has no state for. None when
    neither is the cause (non-finite QP data)."""
    names = ctrl.system.state_names
    lo, hi = ctrl._x_lo, ctrl._x_hi
    box = ", ".join(f"{n} in [{a:.4g}, {b:.4g}]" for n, a, b in zip(names, lo, hi, strict=True))
    z = ctrl.ws.z
    if not np.all(np.isfinite(z)):
        out = [f"{n} = {v:.4g}" for n, v, a, b in zip(names, x, lo, hi, strict=True) if not a <= v <= b]
        at = ", ".join(out) if out else "a state inside the box"
        return f"the measured state has no flat coordinates (to_flat is not finite at {at}; the maps' box {box})"
    if ctrl._plan_lin is None:
        return None
    D = _stage_disturbance(ctrl, dbar)
    base = _chain_base(ctrl, z, dbar)
    for what, V in (("the shifted previous plan", ctrl._shifted_plan() if ctrl.state.have_plan else None),
                    ("the flat LQR law's plan", _law_plan(ctrl, z))):
        if V is None:
            continue
        Z = base + np.matmul(ctrl.terms.Psi3, V)
        X, _ = ctrl._plan_lin(Z, D)
        bad = np.nonzero(~np.all(np.isfinite(X), axis=1))[0]
        if bad.size:
            i = int(bad[0])
            return (f"{what} leaves the state map's domain: at stage {i + 1} of {ctrl.Np} "
                    f"(t + {(i + 1) * ctrl.options.Ts:g} s) from_flat has no state for z = "
                    f"{np.array2string(Z[i], precision=4)} (the inverse state map is solved on the maps' box {box}); "
                    "a soft state limit inside the box keeps the plans there, a shorter horizon asks less")
    return None


def _finite(*arrays: np.ndarray) -> bool:
    """Whether every entry of every array is finite."""
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


SETTLE_FLOOR = 1e-6
"""The convergence test's floor, a share of the decision scaling's largest entry (max Dv): a plan of that size
is zero to the QP's accuracy. The tanh motor at rest: plans of 1e-6 moving by 1e-8 between two solves, and by
about as much between the Python and the C step, where its plans on the way there reach 1.5e5 (max Dv 1e4)."""


def _settled(V_new: np.ndarray, V_old: np.ndarray, tol: float, floor: float) -> bool:
    """The iterations' convergence test: the plan moved by at most ``tol`` of its largest entry plus ``floor``
    (:data:`SETTLE_FLOOR` max Dv)."""
    moved = float(np.max(np.abs(V_new - V_old), initial=0.0))
    return moved <= tol * (float(np.max(np.abs(V_new), initial=0.0)) + floor)


def _next_settles(X: np.ndarray, W3: np.ndarray, X_new: np.ndarray, V_old: np.ndarray, V_new: np.ndarray,
                  tol: float, floor: float) -> bool:
    """Whether the iteration after the QP step V_old -> V_new would move the plan within :func:`_settled`'s
    tolerance, estimated from this step's contraction: its move times the samples' miss of their
    linearization. Per state, the miss is max_i |X_new_i - X_i - W3_i (V_new - V_old)| over the samples' move
    max_i |X_new_i - X_i| (a state whose samples did not move while their linearization did: no estimate,
    the iterations go on); the largest ratio counts. X (Np, nx), W3 (Np, nx, NU) the samples along V_old and
    their Jacobian, X_new the samples along V_new.

    A step the linearization predicts to rounding settles the iterations at once; a Newton-like contraction
    of 0.005 per iteration (the maglev's steps: 0.2 of the plan's scale, then 1e-3) stops after one."""
    move = np.max(np.abs(X_new - X), axis=0)
    miss = np.max(np.abs(X_new - X - np.matmul(W3, V_new - V_old)), axis=0)
    if not np.all(np.isfinite(miss)) or np.any((move == 0.0) & (miss > 0.0)):
        return False
    ratio = float(np.max(np.divide(miss, move, out=np.zeros_like(miss), where=move > 0.0), initial=0.0))
    return ratio == 0.0 or _settled(V_new, V_old, tol / ratio, floor)  # the move within tol / contraction


def _linearized_qp(ctrl: Any, x: np.ndarray, dbar: np.ndarray, z: np.ndarray, S: np.ndarray, Dr: np.ndarray,
                   X: np.ndarray, W3: np.ndarray, V_lin: np.ndarray,
                   D_start: np.ndarray | None = None) -> QPResult | None:
    """One QP on the prediction x_i = X_i + W3_i (V - V_lin) (X (Np, nx) along V_lin, W3 (Np, nx, NU) its
    sensitivity): the condensed cost, the state and actuator rows along it (the input map at dbar ``D_start``
    (Np, n_dbar), the samples', else the horizon's), the solve; None when the cost's gradient is not finite."""
    free = X - np.matmul(W3, V_lin)
    ctrl._condensed_cost(W3, free - ctrl._tracker.X if ctrl._tracker is not None else free, ctrl.ws.gs, True)
    rows: dict[str, np.ndarray] = {}
    pred = (W3, free)  # the rows' prediction: all of x_i, no offsets
    if ctrl.n_state_rows:
        rows.update(ctrl._state_rows(S, Dr, x, dbar, z, pred))
    if ctrl.force_limits:
        rows.update(ctrl._force_rows(S, Dr, x, dbar, z, V_lin, pred, *(() if D_start is None else (D_start,))))
    if not np.all(np.isfinite(ctrl.ws.gs)):
        return None
    return ctrl._solve_qp(rows, H=ctrl.Hs)


def iterate(ctrl: Any, x: np.ndarray, dbar: np.ndarray, z: np.ndarray, S: np.ndarray,
            Dr: np.ndarray) -> tuple[QPResult | None, int]:
    """One step's iterations (module docstring): the last QP result and the number of QP solves."""
    NU = ctrl.NU
    D = _stage_disturbance(ctrl, dbar)
    if ctrl.state.have_plan:
        V_lin = ctrl._shifted_plan()
    elif ctrl._tracker is not None:
        V_lin = np.array(ctrl._tracker.V, dtype=float, copy=True)
    else:
        V_lin = np.zeros(NU)
    sample = ctrl._plan_sample
    if sample is not None:  # the plant's own samples along the plan and their Jacobians (.plan_sample)
        st = ctrl.state
        # dbar_0 .. dbar_Np: the samples' disturbance at their starts and ends (rows 0 .. Np-1: the starts)
        Dall = sample.disturbance(dbar, D)
        n_w = 0
        if st.sampled_plan and st.have_plan and not ctrl.options.chain_every_step:
            # the previous plan came from the samples' converged iterations: continue from it, without the chain
            res_s, n_w, converged = _sampled_from_starts(ctrl, sample, x, dbar, z, S, Dr, V_lin, None, Dall,
                                                         warm=True)
            if res_s is not None and res_s.ok:
                st.sampled_plan = converged
                return res_s, n_w
        # the chain's iterations first (and where continuing failed, again from the shifted plan)
        res_c, n_c = _iterate_chain(ctrl, x, dbar, z, S, Dr, V_lin.copy(), D)
        if res_c is not None and res_c.ok:
            res_c = dataclasses.replace(res_c, x=res_c.x.copy())  # the backend's buffer is reused
        res_s, n_s, converged = _sampled_from_starts(ctrl, sample, x, dbar, z, S, Dr, V_lin, res_c, Dall)
        ok_s = res_s is not None and res_s.ok
        st.sampled_plan = ok_s and converged  # the next step continues from it
        return (res_s if ok_s else res_c), n_w + n_c + n_s
    return _iterate_chain(ctrl, x, dbar, z, S, Dr, V_lin, D)


def _sampled_from_starts(ctrl: Any, sample: Any, x: np.ndarray, dbar: np.ndarray, z: np.ndarray, S: np.ndarray,
                         Dr: np.ndarray, V_lin: np.ndarray, res_c: QPResult | None,
                         Dall: np.ndarray, warm: bool = False) -> tuple[QPResult | None, int, bool]:
    """The samples' iterations (:func:`_iterate_sampled`) from the lowest-merit plan of the chain's (``res_c``,
    when it solved), the shifted previous plan ``V_lin`` and the LQR law's, in that order: a start lower by
    rounding only does not replace one before it. From the chain's plan, an iteration that lowers nothing keeps it
    (the result None: the chain's own); from the others a first solve that lowers nothing keeps that start, except
    on a ``warm`` step (one that continues a converged plan): there only a first QP step within the tolerance keeps
    the start (converged), one beyond it that lowers nothing gives None (the caller runs the cold step). ``Dall``
    (Np + 1, n_dbar): dbar_0 .. dbar_Np (:class:`~.plan_sample.PlanSample`)."""
    D_start = Dall[:-1]
    V_chain = ctrl.Dv * res_c.x if res_c is not None and res_c.ok else None
    cands = [V_lin, V_chain, _law_plan(ctrl, z)]
    start, m_start = -1, np.inf
    for j in (1, 0, 2):
        V = cands[j]
        if V is None:
            continue
        Xr = sample.states(x, V, Dall)
        m = _merit(ctrl, Xr, V, x, D_start) if np.all(np.isfinite(Xr)) else np.inf
        if start < 0 or m < _lowered(m_start):
            start, m_start = j, m
    return _iterate_sampled(ctrl, sample, x, dbar, z, S, Dr, np.array(cands[start], copy=True), Dall,
                            start != 1 and not warm, warm)


def _iterate_chain(ctrl: Any, x: np.ndarray, dbar: np.ndarray, z: np.ndarray, S: np.ndarray,
                   Dr: np.ndarray, V_lin: np.ndarray, D: np.ndarray) -> tuple[QPResult | None, int]:
    """:func:`iterate` on the chain (module docstring) from the plan V_lin."""
    o = ctrl.options
    Np = ctrl.Np

    base = _chain_base(ctrl, z, dbar)
    X, S3 = ctrl._plan_lin(base + np.matmul(ctrl.terms.Psi3, V_lin), D)
    if not _finite(X, S3):
        # the first plan has no state in the maps (a ball in free fall under a coil switched on at 1 mA: with
        # v_ref or the shifted plan the chain keeps falling, and the magnet cannot push): start from the plan of
        # the flat chain's LQR law instead, the fallback this step would apply, rolled out over the horizon
        V_law = _law_plan(ctrl, z)
        if V_law is not None:
            V_lin = V_law
            X, S3 = ctrl._plan_lin(base + np.matmul(ctrl.terms.Psi3, V_lin), D)
    if ctrl.pred.hold_jac is not None and _finite(X, S3):
        # K_i at the stage starts x(k), x(k+1), ..., x(k+Np-1) of this plan, with their own S_i and Dr_i
        starts = np.vstack([x, X[:-1]])
        S_start = np.concatenate([S[None], S3[:-1]])
        Dr_start = np.concatenate([Dr[None], ctrl._plan_lin.dr()[:-1]])
        D_start = np.vstack([dbar, D[:-1]]) if ctrl.n_dbar else np.zeros((Np, 0))
        if ctrl._stage_feedback(starts, V_lin, D_start, S_start, Dr_start):
            base = _chain_base(ctrl, z, dbar)  # the chain re-discretized along the plan: its prediction anew
            X, S3 = ctrl._plan_lin(base + np.matmul(ctrl.terms.Psi3, V_lin), D)
    Psi3, dv = ctrl.terms.Psi3, ctrl.Dv
    res: QPResult | None = None
    n = 0
    for it in range(o.linearization_iterations):
        if it:
            X, S3 = ctrl._plan_lin(base + np.matmul(Psi3, V_lin), D)
        if not _finite(X, S3):
            break  # a plan the maps have no state for: keep the last solved one (or fail over)
        W3 = np.matmul(S3, Psi3)  # (Np, nx, NU)
        step = _linearized_qp(ctrl, x, dbar, z, S, Dr, X, W3, V_lin)
        if step is None:
            break
        n += 1
        if not step.ok:
            if res is None:
                res = step  # the first solve failed: the caller's recovery and fallback take it
            break
        res = step
        V_new = dv * step.x
        done = _settled(V_new, V_lin, o.linearization_tol, SETTLE_FLOOR * float(np.max(dv)))
        V_lin = V_new
        if done:
            break
    return res, n


_BACKTRACK = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625)
"""Step lengths tried along a sampled iteration's QP step (the first that lowers the merit is taken)."""
def _iterate_sampled(ctrl: Any, sample: Any, x: np.ndarray, dbar: np.ndarray, z: np.ndarray, S: np.ndarray,
                     Dr: np.ndarray, V_lin: np.ndarray, Dall: np.ndarray,
                     must_step: bool, keep_start: bool = False) -> tuple[QPResult | None, int, bool]:
    """:func:`iterate` on the plant's own samples (:mod:`.plan_sample`): x_i = X_i + W3_i (V - V_lin) with X, W3
    the samples along V_lin and their exact Jacobian; Dall (Np + 1, n_dbar) is dbar_0 .. dbar_Np, its first Np
    rows (D_start) dbar at the stage starts. Each QP
    step is taken at the longest of :data:`_BACKTRACK` that lowers :func:`_merit` (a plan whose linearization
    overshoots, e.g. a ball pulled through the magnet's 1/x^2, is not taken whole; a tried plan needs its samples
    only, the taken one's Jacobian is computed once taken); none lowers it: the iteration ends with the last plan.
    A QP step within the convergence test's tolerance is tried whole only: its fractions are the same plan to that
    tolerance (at the fixed point none lowers the merit, and trying them all cost six passes of samples)."""
    o = ctrl.options
    dv = ctrl.Dv
    D_start = Dall[:-1]

    X, W3 = sample(x, V_lin, Dall)
    if not _finite(X, W3):
        V_law = _law_plan(ctrl, z)  # a plan the plant cannot follow: the fallback's plan, as in iterate
        if V_law is not None:
            V_lin = V_law
            X, W3 = sample(x, V_lin, Dall)
    res: QPResult | None = None
    n = 0
    converged = False
    # the hard rows' merit weight (MERIT_WEIGHT), non-decreasing over the iterations; None: soft_penalty's
    rho: float | None = 0.0 if o.merit_multipliers else None
    for _ in range(o.linearization_iterations):
        if not _finite(X, W3):
            break  # keep the last solved plan (or fail over)
        # the samples' dbar differs from the horizon's without the preview (.plan_sample): their rows read it
        step = _linearized_qp(ctrl, x, dbar, z, S, Dr, X, W3, V_lin,
                              D_start if ctrl.n_dbar and not ctrl.preview_model else None)
        if step is None:
            break
        n += 1
        if not step.ok:
            if res is None:
                res = step
            break
        V_qp = dv * step.x
        if rho is not None:
            rho = max(rho, MERIT_WEIGHT * _multiplier_weight(ctrl, step.y))
        m_start, h0 = _merit_excess(ctrl, X, V_lin, x, D_start, rho)
        m0 = _lowered(m_start)
        restore = h0 > HARD_TOL  # an infeasible start: a step that halves its input's excess is taken
        floor = SETTLE_FLOOR * float(np.max(dv))
        small = _settled(V_qp, V_lin, o.linearization_tol, floor)  # its fractions are the same plan
        taken, full = None, False
        for a in _BACKTRACK:
            V_try = V_lin + a * (V_qp - V_lin) if a != 1.0 else V_qp
            X_try = sample.states(x, V_try, Dall)  # the merit needs the samples, not their Jacobian
            m_try, h_try = _merit_excess(ctrl, X_try, V_try, x, D_start, rho) if _finite(X_try) else (np.inf, np.inf)
            if m_try < m0 or (restore and h_try <= 0.5 * h0):
                taken, full = V_try, a == 1.0
                break
            if small:
                break  # a QP step within the tolerance that does not lower the merit: converged
        if taken is None and res is None and (must_step or (keep_start and small)):
            # nothing lowers the start's merit: the start is the best plan there is (finite samples, finite merit;
            # the first solve's least bad step measured up to 1e5 times the start's merit near a singular set)
            res = dataclasses.replace(step, x=V_lin / dv)
            converged = small
            break
        if taken is None:
            converged = small
            break
        V_new = taken
        res = dataclasses.replace(step, x=V_new / dv)  # its own copy: the backend's buffer is reused
        done = _settled(V_new, V_lin, o.linearization_tol, floor)
        if not done and full and _next_settles(X, W3, X_try, V_lin, V_new, o.linearization_tol, floor):
            converged = True  # the next iteration's step, estimated, is within the tolerance: no need to take it
            break
        X, W3 = sample(x, V_new, Dall)  # the taken plan's samples (the same values) and their Jacobian
        V_lin = V_new
        converged = done or full  # settled, or a whole QP step that lowered the merit: a plan to continue from
        if done:
            break
    return res, n, converged

