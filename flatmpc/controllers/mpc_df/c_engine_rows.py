"""MPC-DF's step with QP rows in C for a linear state map (the engine of ``engine="auto"/"c"`` there).

Call contract
-------------
``rows_step_unsupported(controller)`` says why a controller's step with rows cannot run in C (or
None: the export's condition too); ``RowsEngine(controller)`` builds
:class:`flatmpc.cgen.rows_step.CompiledRowsStep` from the controller's own data (its generated
Functions, the condensed matrices, the rows, the QP's constructed data, the constants of the
re-condensing: ``condense_constants(controller)``) and ``load()`` writes the constructed prediction
into the C state (at construction and on ``reset()``). The step (:func:`~.c_engine.step_c`) is one C
call, ``step(t)``: the feedback along the shifted plan, when it moved the stage hold re-discretized
and the prediction re-condensed (in C, about one step in six on ``highway_bump``), the residual, gs,
rows, QP, re-linearization, plan and u; the controller's ``n_hold_updates`` counts the re-condensings
and its ``Hs`` is the C state's. A failed QP goes back to the controller's recovery and fallback
(:mod:`.apply`) with the C step's QP (``step_qp()``, a :class:`~.recovery.StepQP`). Supported: linear
state maps with input limits (and soft or hard state rows), the hold re-discretized along the plan with the
residual and the preview model, or at the measured state (below), a reference or none, DAQP, an input map that
can be generated to C.

``hold_update_along="state"`` (``hold_along(controller)``): the kernel built ``along="state"``
(:mod:`flatmpc.cgen.rows_step`): K at x and the last applied u (the controller's ``u_out``, written into the C
state's ``u_last`` before each step, 0 before the first, as the Python step's ``update_at_state``), discretized
once and held at every stage when it moved; no residual; either disturbance model.

A constant within-sample feedback (a linear plant under input limits: ``fixed_hold(controller)``): the Python
step keeps its constructed stage hold and adds no residual (whatever ``prediction_hold``,
``hold_update_tol`` and ``hold_update_along`` say, nothing moves), and so does the same kernel built with its
fixed-hold flag (:mod:`flatmpc.cgen.rows_step`): no feedback along the plan, no re-condensing, no residual;
the rows, the QP, its re-linearization, the plan, u and everything after them as above. The disturbance:
none, the preview model, or the paper model (dbar held over the horizon: ``step`` is given the current dbar
as every stage's ``dpred``, ``dpred_stages``, and the gradient's preview terms Gs, Gds are zero, as the
Python step's gs has none).

References: the C state's fields ``ref`` = [Zref; Vref] (the layout of the controller's ``_ref_buf``,
:mod:`.references`) and ``ref_flags`` (on, moved) are written by ``step(t)`` when the reference's horizon
readers moved (a planned trajectory every step, a stepped setpoint on the steps its horizon sees a step,
a constant one never after ``load()``); the C step computes the reference terms of gs from them at the
prediction in use (``templates/flatmpc_rows_ref.h``), again after each re-condensing, as the Python
step's ``_setup_reference_terms`` does with its condensed terms. Per step: two reader updates and one
copy of Np (nx + nu) doubles when the reference moved; nothing is allocated.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from flatmpc.cgen.rows_step import NONFINITE, CompiledRowsStep
from flatmpc.controllers.mpc_df.hold import _window_weights
from flatmpc.controllers.mpc_df.problem import cost_disturbance_map, feedback_varies
from flatmpc.controllers.mpc_df.recovery import StepQP
from flatmpc.errors import ConfigurationError

__all__ = ["RowsEngine", "condense_constants", "fixed_hold", "hold_along", "rows_step_unsupported", "step_functions"]


def rows_step_unsupported(c: Any) -> str | None:
    """Why the C step with rows cannot run this controller's step in the process, or None (module docstring)."""
    if not c.linear:
        return "a nonlinear state map (the C step with rows takes linear ones)"
    if not c.force_limits:
        return "state rows without input limits (the C step with rows needs the actuator rows)"
    why = _hold_unsupported(c)
    if why is not None:
        return why
    if c.solver_name != "daqp":
        return f"solver {c.solver_name!r} (the C step with rows solves with DAQP)"
    if not c._fused:
        return "an input map that cannot be generated to C"
    return None


def fixed_hold(c: Any) -> bool:
    """Whether the Python step of ``c`` keeps its constructed stage hold because its within-sample feedback is
    constant (a linear plant; decided symbolically, :func:`~.problem.feedback_varies`): the C step with rows then
    runs its fixed-hold kernel (module docstring)."""
    return bool(c.linear and c.pred.hold_jac is None and not c.pred.residual and not feedback_varies(c.ocp))


def _hold_unsupported(c: Any) -> str | None:
    """Why the prediction is not one the C step with rows runs (the u-held chain re-discretized along the
    plan, with the plant's sample along it, or the constructed hold of a constant feedback), naming the option
    to change, or None."""
    o = c.options
    if fixed_hold(c):
        return None
    if o.prediction_hold != "u":
        return (f"the hold not re-discretized along the plan: prediction_hold={o.prediction_hold!r} (the C step "
                "with rows runs the u-held prediction: set prediction_hold='u', hold_update_tol=0.05, "
                "hold_update_along='plan')")
    if o.hold_update_tol is None:
        return "the hold not re-discretized along the plan: hold_update_tol=None (set hold_update_tol=0.05)"
    if o.hold_update_along == "state":
        return None if c.pred.hold_jac is not None else "the feedback's Jacobian at the measured state not built"
    if c.n_dbar and not c.preview_model:
        return (f"disturbance_model={o.disturbance_model!r} (the C step with rows needs the disturbance over the "
                "horizon for the plant's sample along the plan: disturbance_model='preview')")
    if c.pred.hold_jac is None or not c.pred.residual:
        return ("the plant's sample along the plan not added to the re-discretized prediction (it needs the "
                "disturbance's derivatives over the horizon: n_dbar_orders >= 1 with disturbance_model='preview')")
    return None


def hold_along(c: Any) -> str:
    """Where the C step with rows evaluates a varying feedback (:data:`~flatmpc.cgen.rows_step.ALONG`): the
    controller's ``hold_update_along``."""
    return "state" if not fixed_hold(c) and c.options.hold_update_along == "state" else "plan"


def step_functions(c: Any) -> dict[str, ca.Function]:
    """The generated Functions of the C step with rows by role (:class:`~flatmpc.cgen.rows_step.CompiledRowsStep`):
    the input map with its screen and its linearization, and, for a feedback that varies, its Jacobians along
    the plan and the plant's sample, or its Jacobians at one point (``hold_update_along="state"``)."""
    f = {"umap": _input_map_screened(c), "alpha": c.rows.alpha.function}
    if hold_along(c) == "state":
        f.update(holdjac=c.pred.hold_jac.function)
    elif not fixed_hold(c):
        f.update(holdjac=c.pred.hold_plan.function, sample=c.pred.sample.function)
    return f


def drift_windows(c: Any) -> tuple[np.ndarray, np.ndarray]:
    """W1, W2 (Np, Np + 1): the disturbance's move over each sample from dbar over the horizon (the drift's and
    the residual's, :func:`~.hold._window_weights`), copies."""
    W1, W2 = c.pred.W12 if c.pred.residual else _window_weights(c.Np)
    return np.array(W1, copy=True), np.array(W2, copy=True)


def condense_constants(c: Any) -> dict[str, Any]:
    """The keyword arguments of :class:`flatmpc.cgen.condense.CompiledCondense` for a controller: its chain,
    state map, weights, quantities, drift windows, scaling and state rows (constructed values), the balancing
    of ``A + B K`` at the constructed feedback."""
    rl = c.rows.layout
    from flatmpc.controllers.mpc_df.hold_expm import balancing

    m, o = c.maps, c.options
    A, B = np.asarray(m.A, dtype=float), np.asarray(m.B, dtype=float)
    W1, W2 = drift_windows(c)
    nr = c.n_state_rows
    return {"nx": c.nx, "nu": c.nu, "nb": c.n_dbar, "Np": c.Np, "preview": bool(c.preview_model), "A": A, "B": B,
            "d": balancing((A + B @ np.asarray(c.pred.hold0.K, dtype=float)) * o.Ts), "Ts": o.Ts, "S": c.S,
            "Dr": cost_disturbance_map(c.ocp, c.Dr), "Q3": c._Q3, "R": c.R, "Cz": c.Cz, "Cv": c.Cv, "Cd": c.Cd,
            "q0": c.q0, "Wq": c.Wq,
            "W1": W1, "W2": W2, "Dv": c.Dv, "cost_scale": c.cost_scale, "a": rl.a,
            "rs": np.array(c.rows.row_scale[:nr], dtype=float), "xc": np.asarray(c.ocp.cost_offset, dtype=float)}


def _input_map_screened(c: Any) -> ca.Function:
    """``(x, v, dbar, p) -> u, screen``: the input map and the decoupling check's screen at u (inf: none;
    ``apply._finish_screened`` then takes the full check)."""
    s, m = c.system, c.maps
    x, v, d, p = ca.SX.sym("x", s.nx), ca.SX.sym("v", s.nu), ca.SX.sym("dbar", m.n_dbar), ca.SX.sym("p", s.n_p)
    u = m.input_map(x, v, d, p)
    scr = c._guard.screen_expression(x, u, d, p)
    return ca.Function("mpcdf_umap_screened", [x, v, d, p], [u, ca.inf if scr is None else scr],
                       ["x", "v", "dbar", "p"], ["u", "screen"])


def _stack(a: np.ndarray, Np: int) -> np.ndarray:
    """One matrix per stage (Np, ...): a stack as it is, a single matrix repeated."""
    return a if a.ndim == 3 else np.broadcast_to(a, (Np, *a.shape))


def causal(W: np.ndarray, per: int, nu: int) -> bool:
    """Whether W (rows in blocks of ``per``, one per stage) is causal: row block i zero from column (i + 1) nu on.

    The C step reads the prediction's sensitivities to the plan (``Psi`` by z, ``W3`` by x) so, summing the
    columns up to the block's end only (``templates/flatmpc_rows_step.c``, ``flatmpc_force_qp.c``): a stage's
    state depends on the plan's entries up to its own stage."""
    for i in range(W.shape[0] // per):
        if np.any(W[i * per:(i + 1) * per, (i + 1) * nu:]):
            return False
    return True


class RowsEngine:
    """The C step with rows of one controller (module docstring)."""

    rows = True
    nonlinear = False
    nonfinite = NONFINITE
    """The step's flag for non-finite data (no QP solved)."""

    def __init__(self, c: Any) -> None:
        rl = c.rows.layout
        o, s = c.options, c.options.qp_settings()
        q, h = c._soft_weights() if rl.soft_mask.any() else (np.zeros(0), np.zeros(0))
        W1, W2 = drift_windows(c)
        nc = rl.a.shape[0]
        fixed = fixed_hold(c)
        force = {"nx": c.nx, "nu": c.nu, "n_dbar": c.n_dbar, "Np": c.Np, "n_stages": rl.n_limit_stages,
                 "soft": rl.soft_mask, "q": q, "h": h, "problem": c._qp_problem0, "u_min": rl.row_u_min,
                 "u_max": rl.row_u_max, "Dv": c.Dv,
                 "fscale": rl.force_scale, "p": c.p, "relin_tol": o.relinearize_tol, "primal_tol": s.eps_abs,
                 "iter_limit": s.max_iter, "x_lo": c._x_lo, "x_hi": c._x_hi}
        along = hold_along(c)
        residual = None if fixed or along == "state" else {
            "nx": c.nx, "nu": c.nu, "n_dbar": c.n_dbar, "nd": c.system.nd, "Np": c.Np,
            "hermite_orders": c.pred.d_orders if c.pred.hermite else 0, "Ts": o.Ts, "M": c.M,
            "N": c.N.reshape(c.nx, c.n_dbar), "z0": c.z_offset, "W1": W1, "W2": W2, "p": c.p}
        n_more = 0 if rl.exact else o.relinearize_iter - 1
        self.k = CompiledRowsStep(step_functions(c), c.nx, c.nu, c.n_dbar, c.system.n_p, c.Np, nc, rl.n_limit_stages,
                                  n_more,
                                  None if fixed else o.hold_update_tol, c.p, force, residual, condense_constants(c),
                                  along=along)
        f = self.k.fields
        self.c = c
        self.library = self.k.library
        self.x, self.dbar, self.dpred, self.u, self.plan = f["x"], f["dbar"], f["dpred"], f["u"], f["plan"]
        self.dpred_stages = self.dpred.reshape(c.Np, c.n_dbar)
        """``dpred`` by stage (Np, n_dbar): the paper model writes dbar into every row (module docstring)."""
        self.x_qp = f["x_qp"]  # the last QP's point (scaled), for the recovery after a failed QP
        self.screen, self.u_ok, self.info = f["screen"], f["u_ok"], f["info"]
        g = c._guard
        if g.active:
            f["u_lo"][:], f["u_hi"][:] = g.u_lo, g.u_hi
        else:
            f["u_lo"][:], f["u_hi"][:] = -np.inf, np.inf
        self.flags = f["flags"]
        self._u_last = f["u_last"] if along == "state" else None
        """The kernel's last applied u, written before each step (``hold_update_along="state"``), else None."""
        self.last_flag, self.last_solves = 1, 0
        f["M"][:] = c.M.reshape(-1)
        f["N"][:] = c.N.reshape(-1)
        f["z0"][:] = c.z_offset
        f["S"][:] = c.S.reshape(-1)
        f["Dr"][:] = np.asarray(c.Dr).reshape(-1)
        f["a"][:] = rl.a.reshape(-1)
        f["Dv"][:] = c.Dv
        f["Q3"][:] = np.asarray(c._Q3, dtype=float).reshape(-1)
        f["R"][:] = np.asarray(c.R, dtype=float).reshape(-1)
        f["cost_scale"][0] = c.cost_scale
        self._ref_field, self._ref_flags = f["ref"], f["ref_flags"]
        self._ref_live = bool(c._tracker is not None and c._tracker.live)
        self._constructed = self._prediction_of(c)
        for name in ("Psi", "W3"):
            if not causal(self._constructed[name].reshape(c.Np * c.nx, c.NU), c.nx, c.nu):
                raise ConfigurationError(
                    f"flatmpc internal error: the prediction's {name} is not causal (a stage's state depending on "
                    "later entries of the plan); the C step with rows assumes it. Please report it, with the model; "
                    "engine='python' runs meanwhile.")
        self._has_drift = float(c.terms.Pd is not None)
        self.load()
        c.hess.bind(f["Hs"].reshape(c.NU, c.NU))  # the C state's Hessian (re-condensed there): the recovery reads it

    @staticmethod
    def _prediction_of(c: Any) -> dict[str, np.ndarray]:
        """Copies of the controller's constructed prediction, rows and stage hold by field name."""
        Np, nr = c.Np, c.n_state_rows
        hold = c.pred.stage_hold if c.pred.stage_hold is not None else c.pred.hold
        E = hold.E if hold.E.ndim == 4 else np.broadcast_to(hold.E, (Np, *hold.E.shape))
        t = c.terms
        pv = c.preview_model  # the paper model's gs has no preview terms (hot_path): Gs, Gds zero
        d = {"Phi": t.Phi, "Psi": t.Psi, "Fs": t.Fs, "Gs": t.Gs if pv else np.zeros((c.NU, Np * c.n_dbar)),
             "Gds": t.Gds if pv else np.zeros((c.NU, c.n_dbar)), "g0s": t.g0s,
             "Gr": c.pred.Gr if c.pred.residual else np.zeros((c.NU, Np * c.nx)), "W3": c.hess.W,
             "Ad": _stack(hold.Ad, Np), "Bd": _stack(hold.Bd, Np), "E1": E[:, 0], "E2": E[:, 1],
             "holdK": _stack(c.pred.hold_K if c.pred.hold_jac is not None else hold.K, Np),
             "Hs": c.Hs}
        if nr:
            r = c.rows
            d.update(Kz=r.Kz, Kd=r.Kd, lo=r.lo_rows, hi=r.hi_rows, rs=r.row_scale[:nr], Astate=r.A[:nr])
        return {k: np.array(v, dtype=float, copy=True).reshape(-1) for k, v in d.items()}

    def load(self) -> None:
        """The constructed prediction, rows and stage hold into the C state (module docstring)."""
        f = self.k.fields
        for name, v in self._constructed.items():
            f[name][:] = v
        self.flags[3] = self._has_drift
        self.load_reference()

    def load_reference(self) -> None:
        """The controller's reference over the horizon (its readers' last read) into the C state, marked moved
        (the C step computes its terms at the next step); no reference: the terms off."""
        c = self.c
        if c._tracker is None:
            self._ref_flags[:] = 0.0
            return
        np.copyto(self._ref_field, c._tracker.buf)
        self._ref_flags[:] = 1.0

    def reset(self) -> None:
        """A fresh engine's state: the constructed prediction, no plan, no residual, the QP cold with its
        constructed Hessian (passed with the first solve)."""
        self.load()
        self.k.fields["plan"][:] = 0.0
        self.k.fields["Zr"][:] = 0.0
        self.k.fields["g_res"][:] = 0.0
        self.flags[:3] = (0.0, 0.0, 1.0)
        self.k.cold()
        self.last_flag, self.last_solves = 1, 0

    def step(self, t: float) -> int:
        """One step at t [s] on the input buffers (x, dbar, dpred written), one C call, the reference read at t
        first when it moves (module docstring). Returns DAQP's last flag (1, 2 solved).

        The C state's have_plan follows the controller's: after a failed QP the controller's recovery or
        fallback wrote a plan into the C state's ``plan`` (its ``_plan`` is that field), which the feedback
        along the plan and the rows' linearization then start from, as the Python step's shifted plan does."""
        c = self.c
        self.flags[0] = 1.0 if c.state.have_plan else 0.0
        if self._u_last is not None:  # K at x and the last applied u (none yet: 0, as the Python step)
            if c.state.k:
                np.copyto(self._u_last, c.state.u_out)
            else:
                self._u_last[:] = 0.0
        if self._ref_live:
            if c._tracker.update(t):
                np.copyto(self._ref_field, c._tracker.buf)
                self._ref_flags[1] = 1.0
        flag = self.last_flag = self.k.step()
        info = self.info
        self.last_solves = int(info[0])
        if info[2]:
            self.c.state.n_hold_updates += 1
        return flag

    def step_qp(self) -> StepQP:
        """The C step's last QP (its rows, gs and Hessian, copies) for the controller's recovery and fallback
        after a failed QP."""
        c, f = self.c, self.k.fields
        A, lo, hi, scale = self.k.force_rows()
        return StepQP(np.array(c.Hs, copy=True), f["gs"].copy(), A, lo, hi, np.array(c.rows.row_scale, copy=True),
                      scale)
