"""The MPC-DF controller: its stages, reset and the controller protocol.

Call contract
-------------
``MPCDFController(system, maps, options, p=None, name=None)`` is built in stages that hand frozen
data to the next: :class:`~.ocp.FlatOCP` (what is asked: weights, limits, rows, reference, the
operating point; ``controller.ocp``) -> :class:`~.problem.CondensedProblem` (what is computed once:
the linearization, the hold, the terminal weight, the condensed and scaled terms;
``controller.problem``) -> the step's runtime, each part with one owner:

================  ===============================================  ================================
attribute         owner (module)                                   what it holds
================  ===============================================  ================================
``pred``          :class:`~.prediction.RunningPrediction`          the hold in use, the residual,
                                                                   the running condensed terms
``hess``          :class:`~.hessian.RunningHessian`                H, Hs, W and the S they are at
``rows``          :class:`~.rows.QPRows` (``rows.layout``: frozen  A, l, u, the row scale, the
                  :class:`~.rows.RowLayout`)                       plan the rows are linearized at
``ws``            :class:`~.state.Workspace` (frozen)              the buffers the step writes
``state``         :class:`~.state.StepState`                       counters, events, last results
``_sf``           :class:`~.hot_path.StepFunction` (frozen)        a linear map's per-step call
``_engine``       :mod:`.c_engine` (and ``_rows``, ``_nonlinear``)  a C step kernel and its memory
``_tracker``      :class:`~.references.ReferenceTracker`           the reference over the horizon
``qp``            :func:`~flatmpc.qp.make_qp_solver`               the QP backend
================  ===============================================  ================================

``step`` then returns u per sample; ``reset()`` returns the running prediction to ``problem.terms``
and restores the constructed runtime state bitwise (to the QP backend's determinism). What each part
does is a module of functions of the controller (:mod:`.consumers`, :mod:`.nonlinear`, :mod:`.apply`,
:mod:`.c_engine`, :mod:`.inspection`, :mod:`.rows`, :mod:`.hot_path`), bound as its methods by name
in the class body; they read the owners and call their methods, and only this module assigns the
controller's attributes (tests/test_mpc_df_structure.py). The Python step is the reference every C
kernel is tested against.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from flatmpc.compiled.deferred import concurrent_builds
from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.limits_support import InputGuard, SoftRowsQP
from flatmpc.controllers.mpc_df import apply, c_engine, consumers, inspection, nonlinear
from flatmpc.controllers.mpc_df.c_engine import auto_solver, build_engine, engine_buffers
from flatmpc.controllers.mpc_df.hessian import RunningHessian
from flatmpc.controllers.mpc_df.hot_path import StepFunction, build_step_function, linear_step, wrong_shape
from flatmpc.controllers.mpc_df.nonlinear_compiled import build_terms_call
from flatmpc.controllers.mpc_df.ocp import FlatOCP
from flatmpc.controllers.mpc_df.options import MPCDFOptions
from flatmpc.controllers.mpc_df.plan_sample import PlanSample, sample_substeps
from flatmpc.controllers.mpc_df.plan_sample import supported as plan_sample_supported
from flatmpc.controllers.mpc_df.prediction import RunningPrediction
from flatmpc.controllers.mpc_df.problem import build_problem, to_flat_jacobian_function
from flatmpc.controllers.mpc_df.recovery import RecoveryQP
from flatmpc.controllers.mpc_df.references import ReferenceTracker
from flatmpc.controllers.mpc_df.rows import QPRows, force_rows, relinearize, row_layout, state_rows
from flatmpc.controllers.mpc_df.safeguard import fallback_laws
from flatmpc.controllers.mpc_df.state import StepState, Workspace
from flatmpc.errors import ConfigurationError, SolverUnavailableError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.qp import QPProblem, QPResult, QPStatus, make_qp_solver
from flatmpc.qp.factory import DEFAULT_SOLVER
from flatmpc.references.base import BoundReference
from flatmpc.system import FlatSystem

__all__ = ["MPCDFController"]


class MPCDFController:
    """MPC-DF (see the package docstring of :mod:`flatmpc.controllers.mpc_df` for the per-step algorithm).

    Parameters
    ----------
    system : FlatSystem
        The plant model.
    maps : FlatnessMaps
        Its derived flatness maps (``derive_flatness(system)``).
    options : MPCDFOptions
        Frozen options.
    p : numpy.ndarray, optional
        Parameters (default ``system.p_default``).
    name : str
        Name in tables (the factories use ``"mpc-df"`` / ``"mpc-df-preview"``).

    Attributes
    ----------
    H, F, G : numpy.ndarray
        Unscaled condensed Hessian (Np*nu, Np*nu), and (linear maps) the gradient matrices
        (Np*nu, nz) and (Np*nu, Np*n_dbar) of ``g = F z + G dbar_pred``.
    Dv, cost_scale : numpy.ndarray, float
        Decision scaling ``V = Dv Vs`` and cost scale (``Dv = 1, c = 1`` without scaling).
    timing : numpy.ndarray, shape (4,)
        Breakdown of the last step [s]: map (z and linearization), g update (incl. rows), solve,
        input map.
    last_qp : QPResult or None
        The last QP result (scaled variables).
    """

    flat_input_hold: bool = True  # u is input_map(x, v, dbar): an inner loop may hold v

    @concurrent_builds()  # the generated C of its Functions compiles alongside the rest of the constructor
    def __init__(
        self,
        system: FlatSystem,
        maps: FlatnessMaps,
        options: MPCDFOptions,
        p: np.ndarray | None = None,
        name: str | None = None,
    ) -> None:
        # What is asked (.ocp), then what is computed once from it (.problem): frozen stages, each built alone.
        self.ocp = ocp = FlatOCP.build(system, maps, options, p, name)
        self.problem = prob = build_problem(ocp)
        self.state = StepState()  # what the steps carry from one to the next (.state); reset() makes a new one
        self._n_sample_substeps: int | None = None  # the plant's samples' RK4 substeps, when first asked
        self.system, self.maps, self.options = system, maps, options
        o = options
        nx, nu, NU = ocp.nx, ocp.nu, ocp.NU
        self.nx, self.nu, self.Np, self.NU, self.name, self.p = ocp.nx, ocp.nu, ocp.Np, ocp.NU, ocp.name, ocp.p
        self.n_dbar, self.n_dbar_orders, self._slice_dbar = ocp.n_dbar, ocp.n_dbar_orders, ocp.slice_dbar
        self.preview_model, self.n_preview, self.linear = ocp.preview_model, ocp.n_preview, ocp.linear
        self.reference: BoundReference | None = ocp.reference
        self._x_shape, self._dbar_shape = (nx,), (ocp.n_dbar_orders * system.nd,)  # what step checks
        self.Q, self.R, self.Rbar, self.v_min, self.v_max = ocp.Q, ocp.R, ocp.Rbar, ocp.v_min, ocp.v_max
        self.Cz, self.Cv, self.Cd, self.q0, self.Wq = ocp.Cz, ocp.Cv, ocp.Cd, ocp.q0, ocp.Wq
        self.S, self.Dr = prob.S, prob.Dr
        if self.linear:
            self.M, self.N, self.z_offset = prob.M, prob.N, prob.z_offset
            self._x_off = prob.x_off  # x = S (z - z0) + Dr dbar: the state at z = 0, dbar = 0
        self.terminal_cost, self.horizon_radius, self.terminal_rho = (prob.terminal_cost, prob.horizon_radius,
                                                                      prob.terminal_rho)
        self.Qf, self.Qbar, self._Q3 = prob.Qf, prob.Qbar, prob.Q3
        self._lbs, self._ubs = prob.lbs, prob.ubs
        x_lin = ocp.x_lin
        nb = self.n_dbar

        # The Python step's own per-step Functions (_reference_function): compiled once the step is known to
        # run in Python (after build_engine); beside a C step they stay unbuilt.
        self._reference_functions: list[FastFunction] = []
        # The flat coordinates and the Jacobians of the state map, per step (nonlinear maps, the fallback's z).
        self._lin = FastFunction(to_flat_jacobian_function(ocp), mode=o.fast_mode)
        self._lin.arg["p"][:] = self.p

        # where a nonlinear state map is linearized: along the plan, iterated (.iterated), or at the state
        self.linearization = "state" if self.linear else (
            o.linearization if o.linearization != "auto" else ("plan" if (ocp.row_a.shape[0] or ocp.force_limits)
                                                               else "state"))
        if o.hold_update_tol is not None and not self.linear and (self.linearization != "plan"
                                                                  or o.hold_update_along != "plan"):
            raise ConfigurationError(
                f"MPCDFOptions.hold_update_tol: re-discretizing the u-held prediction of {system.name!r}'s "
                f"{maps.state_map_kind} state map needs linearization='plan' and hold_update_along='plan' "
                f"(received {self.linearization!r}, {o.hold_update_along!r}). Set both, or leave "
                "hold_update_tol None (K at the operating point)."
            )
        # The chain over one sample under the options' hold (.hold), condensed (.problem); the running
        # prediction (.prediction, its one owner) starts as the constructed one and is re-condensed from it.
        self.prediction_hold = o.prediction_hold  # the simulator warns when the plant holds the other input
        # where the u-held prediction's feedback is re-evaluated ("plan", "state"), None: fixed (the run's metadata)
        self.hold_update = o.hold_update_along if o.prediction_hold == "u" and o.hold_update_tol is not None else None
        self.Dv, self.cost_scale = prob.terms.Dv, prob.terms.cost_scale  # the decision scaling, fixed
        self.pred = RunningPrediction(ocp, prob, fast_mode=o.fast_mode, lazy=o.engine != "python",
                                      substeps=self._sample_substeps)
        # the Hessian the QP solves with (.hessian): the nonlinear path re-linearizes it per step
        self.hess = RunningHessian(prob.terms, prob.S)

        self._guard = InputGuard(system, maps, ocp.u_min, ocp.u_max, self.name, self.p)
        # the QP rows (.rows): what they are, decided once, and their one owner, which the steps update
        self.rows = QPRows(row_layout(ocp, self._guard), prob, self._reference_function)
        # the constructed QP data, kept to rebuild the backend on reset() (its workspace holds the last data)
        self._qp_problem0 = QPProblem(self.Hs.copy(), np.zeros(NU), self._lbs.copy(), self._ubs.copy(),
                                      self.rows.A.copy(), self.rows.l.copy(), self.rows.u.copy())
        self.solver_name = o.solver if o.solver != "auto" else auto_solver(self)
        self._make_qp()
        # the stabilizing fallback laws (.safeguard): the flat chain's LQR, the plant's LQR at x_lin
        self._z_eq = np.zeros(nx)
        self._linearize(x_lin, np.zeros(nb), self._z_eq)
        self._laws = fallback_laws(system, maps, self.Q, self.R, o.Ts, self.S, self.Ad, self.Bd, x_lin, self.p,
                                   self.u_min, self.u_max)
        self._qp_recovery = RecoveryQP()  # the all-soft QP, built on the first infeasible step (.recovery)
        self._x_lo, self._x_hi = ocp.x_lo, ocp.x_hi  # the maps' verified box

        # Input map.
        self._alpha_u = FastFunction(maps.input_map, mode=o.fast_mode)
        self._alpha_u.arg["p"][:] = self.p

        # the buffers the steps write in place (.state.Workspace): numpy ones here, the step function's or a
        # C kernel's once those are built
        self.ws = Workspace.zeros(nx, nu, NU, o.Np * nb)
        self.timing = np.zeros(4)
        self.state.qp_seconds = 0.0  # backend time of the current step (the nonlinear path's breakdown, .nonlinear)
        self._profile = bool(o.profile)

        # The per-step function (linear state maps): one FastFunction call from (x, dbar, preview)
        # to z, the scaled linear term gs, the unconstrained plan and its input (package docstring).
        self._sf: StepFunction | None = None
        if self.linear:
            self._sf = sf = build_step_function(ocp, prob, self.Hs, self._guard, self._reference_function)
            self.ws = self.ws.bound(z=sf.z, gs=sf.gs, g0s=sf.g0s,  # the step function's buffers
                                    **({} if sf.preview is None else {"dpred": sf.preview}))
        self.unconstrained_path = bool(
            self.linear and o.unconstrained_fast_path and o.scaling and self.rows.A.shape[0] == 0
        )
        # the reference's horizon and its terms (.references): one owner of the reference's runtime state
        self._tracker = None if ocp.reference is None else ReferenceTracker(
            ocp.reference, o.Ts, o.Np, nx, nu, linear=self.linear, maps=maps, p=self.p, fast_mode=o.fast_mode,
            preview_states=bool(self.preview_model and nb), n_dbar=nb)
        if self._tracker is not None and self.linear:
            self._set_reference_terms()
        elif self._tracker is not None:
            self._ref_states()
        self._plan_lin = None
        if self.linearization == "plan":
            from flatmpc.controllers.mpc_df.iterated import PlanLinearization

            self._plan_lin = PlanLinearization(maps, o.Np, self.p, o.fast_mode, lazy=o.engine != "python")
            self._reference_functions.extend(self._plan_lin.functions)
        self._nl_call = build_terms_call(self)  # the one-call step of a nonlinear map without rows, or None
        # the u-held prediction re-discretized along the plan: the plant's own samples there (.iterated, .plan_sample)
        self._plan_sample = None
        if self._plan_lin is not None and o.prediction_hold == "u" and o.hold_update_tol is not None \
                and plan_sample_supported(maps) is None:
            self._plan_sample = PlanSample(maps, o.Ts, o.Np, self.p, o.fast_mode, lazy=o.engine != "python",
                                           substeps=self._sample_substeps(), preview=self.preview_model)
            self._reference_functions.extend(self._plan_sample.functions)
        # the C step where the options allow it (.c_engine), holding the workspace's buffers in its memory
        self._engine, self.engine_reason = build_engine(self)
        self.engine = "c" if self._engine is not None else "python"
        if self._engine is not None:
            self.ws = self.ws.bound(**engine_buffers(self, self._engine))
            if not (getattr(self._engine, "rows", False) or getattr(self._engine, "nonlinear", False)):
                self.hess.bind(self._engine.Hs)  # the box step re-linearizes H in C
        if self.pred.rediscretizes and not getattr(self._engine, "rows", False):
            _ = self.pred.hold_exp  # the Python re-discretization built now, not on the first step that needs it
        if self._engine is None:  # the Python step runs: its Functions compile now (in the background, where
            for ff in self._python_step_functions():  # the constructor runs concurrent_builds)
                ff.prepare()
        self.hess.keep_constructed()  # what reset() returns the Hessian to
        self.reset()

    def __reduce_ex__(self, protocol: object) -> tuple:
        """Not picklable or copyable (raises ConfigurationError): see the message."""
        raise ConfigurationError(
            f"{type(self).__name__} {self.name!r} cannot be pickled or copied: it holds compiled code and buffers "
            "bound to its own memory (a copy would share them). Build another one from the same inputs, "
            "MPCDFController(system, maps, options) or make_mpc_df(...); to send it to a worker, send the frozen "
            "options (MPCDFOptions) and build it there."
        )

    def _sample_substeps(self) -> int:
        """The RK4 substeps of the plant's samples in the residual and along the plan (computed once:
        :func:`~.plan_sample.sample_substeps`)."""
        if self._n_sample_substeps is None:
            self._n_sample_substeps = sample_substeps(self.system, self.options.Ts, self.p, self.ocp.x_lin)
        return self._n_sample_substeps

    def _reference_function(self, f: ca.Function) -> FastFunction:
        """A per-step Function of the Python step (``f``'s inputs by name, ``p`` set): built lazily when the
        options may give the step to a C kernel (``engine`` not ``"python"``), prepared by the constructor
        when the Python step runs after all, so that a controller whose C step is built compiles none of them
        (the C step generates its own from the same Functions, ``.function``)."""
        ff = FastFunction(f, mode=self.options.fast_mode, lazy=self.options.engine != "python")
        if "p" in ff.arg:
            ff.arg["p"][:] = self.p
        self._reference_functions.append(ff)
        return ff

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """Input u (nu,) [unit(u)] for the sample at t [s] (see the package docstring).

        ``x`` (nx,) the measured state; ``dbar`` (n_dbar_orders * nd,) the disturbances and their
        derivatives, derivative-major; ``preview`` (n_preview, n_dbar) the previewed dbar at the next
        samples (``n_preview`` is Np under the preview model, else 0: an empty (0, n_dbar) array). The
        returned array is a buffer of the controller, overwritten by the next step. Raises
        DimensionError for an x or dbar of another shape than the system's, or a preview of another
        shape than (Np, n_dbar) under the preview model.
        """
        if x.shape != self._x_shape or dbar.shape != self._dbar_shape:
            raise wrong_shape(self, x, dbar)
        if self._engine is not None:
            return self._step_c(t, x, dbar, preview)
        sf = self._sf
        if sf is None:
            return self._step_general(t, x, dbar, preview)
        return linear_step(self, sf, t, x, dbar, preview)

    _step_ff = property(lambda self: None if self._sf is None else self._sf.ff,
                        doc="The linear state map's per-step FastFunction (.hot_path), or None.")
    _fused = property(lambda self: self._sf is not None and self._sf.fused,
                      doc="The step function returns u too (an explicit input map).")

    def _python_step_functions(self) -> list[FastFunction]:
        """Every per-step FastFunction of the Python step: the controller's and its running prediction's."""
        return [*self._reference_functions, *self.pred.functions]

    def _make_qp(self) -> None:
        """The QP backend on the constructed problem (soft rows wrapped when there are any)."""
        o, p0 = self.options, self._qp_problem0
        problem = dataclasses.replace(p0, **{k: np.array(getattr(p0, k), copy=True) for k in
                                             ("H", "g", "lb", "ub", "A", "l", "u") if getattr(p0, k) is not None})
        if self.rows.layout.soft_mask.any():
            self.qp = SoftRowsQP(self.solver_name, problem, o.qp_settings(), self.rows.layout.soft_mask,
                                 *self._soft_weights())
            return
        try:
            self.qp = make_qp_solver(self.solver_name, problem, o.qp_settings())
        except SolverUnavailableError:
            if o.solver != "auto" or self.solver_name == DEFAULT_SOLVER:
                raise
            self.solver_name = DEFAULT_SOLVER  # "auto" chose boxqp, whose C could not be built here
            self.qp = make_qp_solver(self.solver_name, problem, o.qp_settings())

    def reset(self) -> None:
        """Restore the constructed state: a new :class:`~.state.StepState`, the running prediction back
        to ``problem.terms``, the warm starts, the workspace, the relinearized Hessian.

        A reset controller reproduces a freshly built one bitwise (to the QP backend's determinism).
        """
        st = self.state
        if st.H_moved:  # the nonlinear path changed H: back to the constructed one
            self.hess.restore()
        if st.k:  # the backend's workspace holds the last step's data: a new one on the constructed QP
            self._make_qp()
        else:
            self.qp.reset_warm_start()
        if self.pred.reset():  # the running prediction back to the constructed one: its consumers follow
            self._use_running_terms()
            self._after_condense()
        self.state = StepState()
        if self._engine is not None:
            self._engine.reset()
        self._guard.reset()
        self.ws.clear()
        self.timing[:] = 0.0

    # The running prediction (.prediction) and its consumers.
    terms = property(lambda self: self.pred.terms, doc="The running terms (:class:`~.problem.CondensedTerms`).")
    Ad = property(lambda self: self.pred.Ad, doc="The chain over one sample (nz, nz): the last hold for the horizon.")
    Bd = property(lambda self: self.pred.Bd, doc="The chain's input matrix over one sample (nz, nu).")
    Phi = property(lambda self: self.terms.Phi, doc="Z = Phi z + Psi V + drift: the free motion (Np*nz, nz).")
    Psi = property(lambda self: self.terms.Psi, doc="The plan's part of Z (Np*nz, Np*nu).")
    F = property(lambda self: self.terms.F, doc="g = F z + G dbar_pred + Gd dbar + g0: F (Np*nu, nz), unscaled.")
    G = property(lambda self: self.terms.G, doc="The preview's gradient matrix (Np*nu, Np*n_dbar), unscaled.")
    Gd = property(lambda self: self.terms.Gd, doc="The current disturbance's gradient matrix, unscaled.")
    g0 = property(lambda self: self.terms.g0, doc="The gradient's constant part, unscaled.")
    Fs = property(lambda self: self.terms.Fs, doc="F scaled (the decision scaling and cost scale).")
    Gs = property(lambda self: self.terms.Gs, doc="G scaled.")
    Gds = property(lambda self: self.terms.Gds, doc="Gd scaled.")
    g0s = property(lambda self: self.terms.g0s, doc="g0 scaled.")

    # The rows' constants (.rows: RowLayout) and the soft rows' penalty.
    n_state_rows = property(lambda self: self.rows.layout.n_state_rows, doc="State-constraint rows (nc Np).")
    n_force_rows = property(lambda self: self.rows.layout.n_force_rows, doc="Actuator rows.")
    force_limits = property(lambda self: self.rows.layout.force_limits, doc="The input limits are QP rows.")
    u_min = property(lambda self: self.rows.layout.u_min, doc="The input limits (nu,) [unit(u)], or None.")
    u_max = property(lambda self: self.rows.layout.u_max, doc="The input limits (nu,) [unit(u)], or None.")
    monotone_rows = property(lambda self: self.rows.layout.monotone,
                             doc="The exact actuator rows of a monotone input map (.monotone_rows), or None.")

    def _soft_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The soft rows' slack penalty in the scaled QP's units (:meth:`~.rows.QPRows.soft_weights`)."""
        return self.rows.soft_weights(self.options.soft_penalty, self.cost_scale)

    H = property(lambda self: self.hess.H, doc="The running unscaled Hessian (NU, NU) (.hessian).")
    Hs = property(lambda self: self.hess.Hs, doc="The running scaled Hessian the QP solves with (NU, NU).")

    # What each part does, bound as methods: module functions of the controller (``ctrl`` first) that read the
    # owners above and call their methods (tests/test_mpc_df_structure.py: they assign no attribute of it).
    # The per-step rows (.rows)
    _state_rows, _force_rows, _relinearize = state_rows, force_rows, relinearize
    # what follows the running prediction (.consumers)
    _use_running_terms, _update_hold = consumers.use_running_terms, consumers.update_hold
    _stage_feedback, _recondensed = consumers.stage_feedback, consumers.recondensed
    _after_condense, _write_g0s = consumers.after_condense, consumers.write_g0s
    _set_reference_terms, _refresh_reference_terms = consumers.set_reference_terms, consumers.refresh_reference_terms
    # the nonlinear state map's path (.nonlinear)
    _linearization_function, _linearize = nonlinear.linearization_function, nonlinear.linearize
    _read_preview, _ref_states = nonlinear.read_preview, nonlinear.ref_states
    _step_general, _step_iterated = nonlinear.step_general, nonlinear.step_iterated
    _offsets, _drift_z, _prediction = nonlinear.offsets, nonlinear.drift_z, nonlinear.prediction
    _relinearized_terms, _condensed_cost = nonlinear.relinearized_terms, nonlinear.condensed_cost
    # from the QP to the applied input (.apply)
    _shifted_plan, _solve_qp, _step_qp, _apply = apply.shifted_plan, apply.solve_qp, apply.step_qp, apply.apply_result
    _why_no_qp, _recover, _fallback, _fallback_target = (apply.why_no_qp, apply.recover, apply.fallback,
                                                         apply.fallback_target)
    _input_map, _nonfinite_u, _at_limits = apply.input_map, apply.nonfinite_u, apply.at_limits
    _off_singular, _target_law, _remember_u = apply.off_singular, apply.target_law, apply.remember_u
    _finish_screened, _finish_u = apply.finish_screened, apply.finish_u
    # the C step around its call (.c_engine)
    _step_c, _step_c_rows, _finish_rows_step = c_engine.step_c, c_engine.step_c_rows, c_engine.finish_rows_step
    _c_reference, _c_fallback, _c_last_qp = c_engine.c_reference, c_engine.c_fallback, c_engine.c_last_qp
    # read-only views (.inspection)
    qp_problem, condition_numbers = inspection.qp_problem, inspection.condition_numbers
    divergence_advice, describe = inspection.divergence_advice, inspection.describe
    __repr__, _force_rows_kind = inspection.controller_repr, inspection.force_rows_kind

    # The runtime state's public reads (the Controller protocol and the bench's counters).
    events = property(lambda self: self.state.events, doc="Events since the reset (:class:`~.state.StepState`).")
    last_status = property(lambda self: self.state.last_status, doc="The last step's status.")
    last_v = property(lambda self: self.state.last_v, doc="The last step's v(k) [unit(v)]; None before a step.")
    last_iterations = property(lambda self: self.state.last_iterations, doc="QP solves of the last step.")
    n_qp = property(lambda self: self.state.n_qp, doc="Backend solves since the reset.")
    n_unconstrained = property(lambda self: self.state.n_unconstrained, doc="Unconstrained steps since the reset.")
    n_iterations = property(lambda self: self.state.n_iterations, doc="QP solves of all steps since the reset.")
    n_fallbacks = property(lambda self: self.state.n_fallbacks, doc="Fallback steps since the reset.")
    n_recoveries = property(lambda self: self.state.n_recoveries, doc="All-soft recoveries since the reset.")
    n_hold_updates = property(lambda self: self.state.n_hold_updates,
                              doc="Re-discretizations of the hold since the reset (the C steps count theirs).")

    @property
    def fast_mode(self) -> str:
        """Evaluation path of the per-step CasADi calls in use: ``"compiled"`` or ``"buffer"``."""
        if self._engine is not None:
            return "compiled"  # the step's calls are the C kernel's
        ff = getattr(self, "_step_ff", None) or self._alpha_u
        return str(ff.mode)

    @property
    def last_qp(self) -> QPResult | None:
        """The QP result of the last step (scaled variables); None before the first step.

        After a step on the unconstrained path it is built on access from the plan: status
        SOLVED, 0 iterations, zero multipliers, ``backend_status = "unconstrained"``.
        """
        if self._engine is not None and self.state.k:
            return self._c_last_qp()
        if self.state.last_unconstrained:
            xs = self.ws.plan / self.Dv
            obj = float(0.5 * xs @ self.Hs @ xs + self.ws.gs @ xs)
            m = self.rows.A.shape[0]
            return QPResult(xs, QPStatus.SOLVED, 0, 0.0, obj, np.zeros(m), np.zeros(self.NU), "unconstrained")
        return self.state.last_qp

    @property
    def _u_out(self) -> np.ndarray:
        """The buffer holding the last returned u (nu,)."""
        return self.state.u_out if self.state.u_out is not None else self.ws.u
