"""MPC-DF's step with QP rows in C for a nonlinear state map (the engine of ``engine="auto"/"c"`` there).

Call contract
-------------
``nonlinear_engine_unsupported(controller)`` says why a controller's step cannot run in this engine
(or None); ``NonlinearEngine(controller)`` builds :class:`flatmpc.cgen.nonlinear_step.CompiledNonlinearStep`
from the controller's own data (its generated Functions, the chain's prediction, the stage weights,
the rows, the QP's constructed data) and ``load()`` writes the controller's prediction and constants
into the C state (at construction and on ``reset()``). Per step, ``step(ctrl, t, x, dbar, preview)``
is ``ctrl.step`` (:func:`~.c_engine.step_c` calls it): the preview and the reference's terms in
Python as the Python step has them, one C call (the whole of :func:`.iterated.iterate` with the
re-discretization along the plan where the feedback moved, also where it needs more squarings than
generated, the plan and u with its decoupling screen). The re-discretizations made in C leave the controller's
Python prediction (``terms``, ``_stage_hold``) at the last one it made itself: the C state holds
the prediction in use, and ``reset()`` writes the constructed one back. A failed QP (or non-finite data) goes
to the controller's recovery and fallback (:mod:`.apply`) with the C step's last QP handed over
(``step_qp()``: a :class:`~.recovery.StepQP` of its rows, gs and Hessian), as the linear rows engine does
(:mod:`.c_engine_rows`).

Supported: nonlinear state maps linearized along the plan (``linearization="plan"``, the default with
rows) with input limits (and soft or hard state rows), with or without the plant's samples
(:mod:`.plan_sample`) and the feedback along the plan, a reference, the paper or the preview
disturbance model, DAQP with its warm start, an input map that is a closed-form expression.

Cost (measured 2026-12-24 on the shared 2-core AMD EPYC, Np = 10, whole closed loops): maglev ``coil_start``
(u in [0, 30] V) ``flatmpc bench``, 5 runs, load 0.9: 21.9 us median, 81 us p99, 102x NMPC-IPOPT (2.2 ms) in the
same run, the same J (221.27 against 221.47); before the samples' iterations stopped where the next would settle
(``iterated._next_settles``) 33.5-35.1 us at load 2.4-2.6. ``benchmarks/limits_acceptance.py`` (load ~1): CSTR
66 us, tanh motor 45 us median. The kernel's profile (``fields["prof"]``,
:data:`~flatmpc.cgen.nonlinear_step.PROFILE`) of a maglev step: 16.2 us median, of it the plant's samples with
their Jacobians along 1.01 plans 7.1 us and without along 2.0 plans 3.3 us, 1.01 QPs 3.4 us, 4.0 merits 0.9 us,
from_flat along the plan on the few cold steps only (0.02 calls per step); ctrl.step's time around it about
3 us (this engine's ``step`` without the C call and the controller's ``_finish_rows_step``; on the CSTR's
moving reference 20 us, the reference's update and x_ref in Python).

Agreement with the Python step (``engine="python"``): u and the plan at every step of a closed loop to
1e-9 relative (tests/test_mpc_df_c_engine_nonlinear.py, three nonlinear systems of our own with binding
input limits). The merit's comparisons are made on sums in another order than numpy's; two candidate plans
whose merits differ by rounding only could be ranked the other way.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.cgen.nonlinear_step import NONFINITE, OPTS, CompiledNonlinearStep
from flatmpc.controllers.mpc_df.recovery import StepQP

__all__ = ["NonlinearEngine", "constant_fields", "kernel_arguments", "nonlinear_engine_unsupported",
           "prediction_fields"]


def nonlinear_engine_unsupported(c: Any) -> str | None:
    """Why the C step with rows for a nonlinear state map cannot run this controller (module docstring)."""
    o = c.options
    if c.linear:
        return "a linear state map (this C step takes nonlinear ones)"
    if c._plan_lin is None:
        return "linearization='state' (the C step linearizes along the plan: linearization='plan')"
    if not c.force_limits:
        return "state rows without input limits (the C step needs the actuator rows)"
    if c.terms.Pd is not None or c.pred.Zr is not None or c.pred.residual:
        return "the disturbance's drift or the residual along the plan (the preview model's u-held drift)"
    if c.solver_name != "daqp":
        return f"solver {c.solver_name!r} (the C step with rows solves with DAQP)"
    if not o.warm_start:
        return "warm_start=False (the C step's DAQP keeps its working set)"
    if c.nx > 64:
        return f"{c.nx} states (the C step takes at most 64)"
    from flatmpc.controllers.mpc_df.plan_sample import supported

    why = supported(c.maps)
    if why is not None:
        return f"{why} (the C step generates the input map)"
    if not c.maps.input_map_explicit:  # a rootfinder: CasADi calls it from SX but cannot generate it
        return "the input map is not a closed-form expression (the C step generates the input map)"
    if not c.maps.state_map_explicit:
        return "a state map whose inverse is not a closed-form expression (the C step generates from_flat)"
    try:
        _from_flat_sx(c)
    except Exception:  # maps built elsewhere whose inverse takes numbers only
        return "a state map whose inverse is not a closed-form expression (the C step generates from_flat)"
    return None


def _input_map_stage(c: Any) -> ca.Function:
    """``(x, v, dbar, p) -> u``: the input map as SX (one stage)."""
    m, s = c.maps, c.system
    x, v, d, p = ca.SX.sym("x", c.nx), ca.SX.sym("v", c.nu), ca.SX.sym("dbar", m.n_dbar), ca.SX.sym("p", s.n_p)
    return ca.Function("mpcdf_input_map_sx", [x, v, d, p], [m.input_map(x, v, d, p)], ["x", "v", "dbar", "p"], ["u"])


def _from_flat_sx(c: Any) -> ca.Function:
    """``(z, dbar, p) -> x``: the state map's inverse as SX (one stage)."""
    m, s = c.maps, c.system
    z, d, p = ca.SX.sym("z", c.nx), ca.SX.sym("dbar", m.n_dbar), ca.SX.sym("p", s.n_p)
    return ca.Function("mpcdf_from_flat_sx", [z, d, p], [m.from_flat(z, d, p)], ["z", "dbar", "p"], ["x"])


def kernel_arguments(c: Any) -> dict[str, Any]:
    """The arguments of :class:`~flatmpc.cgen.nonlinear_step.CompiledNonlinearStep` for controller ``c``, by
    name (``functions``, the sizes, ``iterations``, ``lin_tol``, ``hold_tol``, ``cost_scale``, ``soft_penalty``,
    ``opts``, ``force``): what the engine builds and the export writes."""
    rl = c.rows.layout
    from flatmpc.controllers.mpc_df.c_engine_rows import _input_map_screened

    o, s = c.options, c.options.qp_settings()
    soft = rl.soft_mask
    q, h = c._soft_weights() if soft.any() else (np.zeros(0), np.zeros(0))
    hold = c.pred.hold_jac is not None
    ps = c._plan_sample
    functions = {"lin": c._lin.function, "ff": _from_flat_sx(c), "holdjac": c.pred.hold_plan.function if hold else None,
                 "hexp": c.pred.hold_exp._ff.function if hold else None,
                 "acc": ps.stage if ps is not None else None, "accx": ps.stage_x if ps is not None else None,
                 "alpha": c.rows.alpha.function, "u": _input_map_stage(c), "umap": _input_map_screened(c)}
    force = {"nx": c.nx, "nu": c.nu, "n_dbar": c.n_dbar, "Np": c.Np, "n_stages": rl.n_limit_stages, "soft": soft,
             "q": q, "h": h, "problem": c._qp_problem0, "u_min": rl.row_u_min, "u_max": rl.row_u_max, "Dv": c.Dv,
             "fscale": rl.force_scale, "p": c.p, "relin_tol": o.relinearize_tol, "primal_tol": s.eps_abs,
             "iter_limit": s.max_iter}
    opts = ((OPTS["hold"] if hold else 0) | (OPTS["sampled"] if c._plan_sample is not None else 0)
            | (OPTS["reference"] if c._tracker is not None else 0) | (OPTS["law"] if c._laws.K_z is not None else 0)
            | (OPTS["preview"] if c.preview_model else 0)
            | (OPTS["soft_state"] if o.soft_constraints and c.n_state_rows else 0)
            | (OPTS["every_step"] if o.chain_every_step else 0) | (OPTS["merit_rho"] if o.merit_multipliers else 0))
    return {"functions": functions, "nx": c.nx, "nu": c.nu, "n_dbar": c.n_dbar, "n_p": c.system.n_p, "Np": c.Np,
            "nc": rl.a.shape[0], "n_stages": rl.n_limit_stages, "iterations": o.linearization_iterations,
            "lin_tol": o.linearization_tol, "hold_tol": o.hold_update_tol if hold else 0.0,
            "cost_scale": c.cost_scale, "soft_penalty": o.soft_penalty, "opts": opts, "force": force}


def constant_fields(c: Any) -> dict[str, np.ndarray]:
    """The C state's fields written once after construction (:data:`~flatmpc.cgen.nonlinear_step.FIELDS`
    names, flat row-major values)."""
    rl = c.rows.layout
    o, g, nc = c.options, c._guard, rl.a.shape[0]
    f: dict[str, Any] = {
        "u_lo": g.u_lo if g.active else np.full(c.nu, -np.inf), "u_hi": g.u_hi if g.active else np.full(c.nu, np.inf),
        "p": c.p, "Dv": c.Dv, "Q3": c._Q3, "Rbar": c.Rbar, "width": rl.row_width, "umin": c.u_min, "umax": c.u_max,
        "vmin": np.broadcast_to(c.v_min, (c.nu,)), "vmax": np.broadcast_to(c.v_max, (c.nu,)),
        "Ad": np.asarray(c.Ad), "Bd": np.asarray(c.Bd), "zeq": c._z_eq}
    if nc:
        f.update({"a": rl.a, "lo": c.rows.lo_rows, "hi": c.rows.hi_rows})
    if c._laws.K_z is not None:
        f["Kz"] = np.asarray(c._laws.K_z)
    if c.pred.hold_jac is not None:
        he = c.pred.hold_exp
        f["hexp_d"] = he._ff.arg["d"]
        f["hexp_c"] = np.array([o.Ts, float(he._ff.arg["rate"][0]), he.limit])
    if c._tracker is not None:
        f["refX"] = c._tracker.X
    if c._plan_sample is not None and c.n_dbar:
        f["dhold"] = c._plan_sample.hold_map
    return {k: np.asarray(v, dtype=float).reshape(-1).copy() for k, v in f.items()}


def prediction_fields(c: Any) -> dict[str, np.ndarray]:
    """The fields ``load()`` writes (at construction and on reset): the prediction, the feedback it was
    discretized at, the rows' scales, the reference's terms (views of the controller's arrays)."""
    t = c.terms
    f = {"Phi": t.Phi3.reshape(-1), "Psi": t.Psi3.reshape(-1), "rscale": np.asarray(c.rows.row_scale).reshape(-1)}
    if c.pred.hold_jac is not None:
        f["holdK"] = c.pred.hold_K.reshape(-1)
    if c._tracker is not None:
        f["refV"] = np.asarray(c._tracker.V).reshape(-1)
        f["Zref"] = c._tracker.Z.reshape(-1)
    return f


class NonlinearEngine:
    """The C step with rows of a controller with a nonlinear state map (module docstring)."""

    rows = False
    nonlinear = True
    nonfinite = NONFINITE
    """The step's flag for non-finite data (no QP solved)."""

    def __init__(self, c: Any) -> None:
        a = kernel_arguments(c)
        self.k = CompiledNonlinearStep(a["functions"], a["nx"], a["nu"], a["n_dbar"], a["n_p"], a["Np"], a["nc"],
                                       a["n_stages"], a["iterations"], a["lin_tol"], a["hold_tol"], a["cost_scale"],
                                       a["soft_penalty"], a["opts"], a["force"])
        f = self.k.fields
        self.c = c
        self.library = self.k.library
        self.fields = f
        self.x, self.dbar, self.dpred, self.u, self.plan = f["x"], f["dbar"], f["dpred"], f["u"], f["plan"]
        self.screen, self.u_ok, self.status, self.flags = f["screen"], f["u_ok"], f["status"], f["flags"]
        self._refV, self._Zref = f["refV"], f["Zref"]
        self.x_qp = f["x_res"]  # the last QP's point (scaled), for the recovery after a failed QP
        self.begin = self.k.begin
        self.last_flag, self.last_solves = 1, 0
        self._nb, self._slice, self._preview = c.n_dbar, c._slice_dbar, c.preview_model  # fixed at construction
        for name, v in constant_fields(c).items():
            f[name][:] = v
        if c._tracker is not None:
            c._tracker.bind_states(f["refX"].reshape(c.Np, c.nx))  # x_ref is written there from now on
        self.load()

    def load(self) -> None:
        """The controller's prediction, feedback, row scales and reference into the C state."""
        f = self.fields
        for name, v in prediction_fields(self.c).items():
            f[name][:] = v

    def reset(self) -> None:
        """A fresh engine's state: the constructed prediction, no plan, the QP cold."""
        self.load()
        self.plan[:] = 0.0
        self.flags[:] = 0.0
        self.k.cold()
        self.last_flag, self.last_solves = 1, 0

    def step_qp(self) -> StepQP:
        """The C step's last QP (rows, row scales, gs, Hessian; copies) for the controller's recovery and
        fallback after a failed QP."""
        c, f = self.c, self.fields
        A, lo, hi, scale = self.k.rows()
        nr = c.n_state_rows
        rs = np.array(c.rows.row_scale, dtype=float, copy=True)
        rs[:nr] = f["rscale"][:nr]  # the state rows' scales the C step's last QP wrote
        return StepQP(f["Hs"].reshape(c.NU, c.NU).copy(), f["gs"].copy(), A, lo, hi, rs, scale)

    def step(self, c: Any, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """``ctrl.step`` in C (module docstring)."""
        prof = c._profile
        if prof:
            t0 = time.perf_counter_ns()
        nb = self._nb
        if self._slice:
            dbar = dbar[:nb]
            preview = preview[:, :nb]
        self.x[...] = x  # (shape checked by the controller) 0.12 us against np.copyto's 0.34 us for 3 values
        if nb:
            self.dbar[...] = dbar
        if self._preview:
            c._read_preview(preview)  # checked, into the C state (ws.dpred is its view)
        if c._tracker is not None and c._tracker.moved(t, self.dbar):
            c._ref_states()  # x_ref into the C state (the tracker's X is its view)
            self._refV[:] = c._tracker.V
            self._Zref[:] = c._tracker.Z.reshape(-1)
        self.begin()
        if prof:
            t1 = time.perf_counter_ns()
        flag, n, _, holds, extra = self.status.tolist()
        flag, n = int(flag), int(n)
        if holds:
            c.state.n_hold_updates += int(holds)  # the re-discretizations the C step made
        if extra:
            c.pred.hold_exp.n_extra_squarings += int(extra)  # those beyond the generated squarings
        self.last_flag, self.last_solves = flag, n
        if flag not in (1, 2):
            c.state.x_step = x  # the measured state of this step, for the controller's recovery and fallback
            c.state.dbar_step = dbar
        u = c._finish_rows_step(self, t, x, dbar, flag, n, t0 if prof else 0, t1 if prof else 0)
        if flag not in (1, 2):
            self.flags[0] = float(c.state.have_plan)  # the recovery's plan is the next step's shifted plan
            self.flags[1] = 0.0  # a recovered or fallback plan: the next step runs the chain's iterations
        return u

    def last_qp(self) -> Any:
        """The C step's last result as a QPResult (scaled variables)."""
        from flatmpc.qp import QPResult, QPStatus

        c, f = self.c, self.fields
        xs = f["x_res"].copy()
        ok = self.last_flag in (1, 2)
        Hs = f["Hs"].reshape(c.NU, c.NU)
        obj = float(0.5 * xs @ Hs @ xs + f["gs"] @ xs)
        return QPResult(xs, QPStatus.SOLVED if ok else QPStatus.FAILED, self.last_solves, 0.0, obj,
                        np.zeros(c.rows.A.shape[0]), np.zeros(c.NU), f"daqp {self.last_flag}")
