"""The MPC-DF controller: construction, reset and the controller protocol.

Call contract
-------------
``MPCDFController(system, maps, options, p=None, name=None)`` does all the work once (package
docstring): weights, the condensed prediction and cost (:mod:`.condensing`), the linearization
of the state map, the quantity weights (:mod:`.quantities`), the scaling, the rows
(:mod:`.rows`), the QP backend, the per-step function (:mod:`.hot_path`) and the reference terms
(:mod:`.references`). ``step`` (:mod:`.hot_path`, :mod:`.nonlinear`) then returns u per sample;
``reset()`` restores the constructed state bitwise (to the QP backend's determinism). The class is
assembled from one mixin per part; they share the controller's attributes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from flatmpc.compiled.deferred import concurrent_builds
from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.limits_support import InputGuard, SoftRowsQP
from flatmpc.controllers.mpc_df.apply import ApplyMixin
from flatmpc.controllers.mpc_df.c_engine import CEngineMixin, auto_solver
from flatmpc.controllers.mpc_df.condensing import stage_weights
from flatmpc.controllers.mpc_df.hold import hold_discretization
from flatmpc.controllers.mpc_df.hot_path import HotPathMixin
from flatmpc.controllers.mpc_df.inspection import InspectionMixin
from flatmpc.controllers.mpc_df.nonlinear import NonlinearMapMixin
from flatmpc.controllers.mpc_df.nonlinear_compiled import CompiledNonlinearMixin
from flatmpc.controllers.mpc_df.options import MPCDFOptions, _per_input, _weight_matrix
from flatmpc.controllers.mpc_df.plan_sample import PlanSample
from flatmpc.controllers.mpc_df.plan_sample import supported as plan_sample_supported
from flatmpc.controllers.mpc_df.prediction import PredictionMixin
from flatmpc.controllers.mpc_df.quantities import flat_quantity_matrices
from flatmpc.controllers.mpc_df.references import ReferenceMixin
from flatmpc.controllers.mpc_df.rows import RowsMixin
from flatmpc.controllers.mpc_df.safeguard import fallback_laws
from flatmpc.controllers.mpc_df.terminal import bounded_cost_to_go, dare_cost_to_go, horizon_law_radius
from flatmpc.errors import ConfigurationError, DimensionError, SolverUnavailableError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.limits import Limits
from flatmpc.qp import QPResult, QPStatus, make_qp_solver
from flatmpc.qp.factory import DEFAULT_SOLVER
from flatmpc.references.base import BoundReference
from flatmpc.system import FlatSystem

__all__ = ["MPCDFController"]


class MPCDFController(CEngineMixin, HotPathMixin, CompiledNonlinearMixin, NonlinearMapMixin, PredictionMixin, RowsMixin,
                     ReferenceMixin, ApplyMixin, InspectionMixin):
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
        if not isinstance(options, MPCDFOptions):
            raise ConfigurationError(
                f"MPCDFController: options must be MPCDFOptions, received {type(options).__name__}. "
                "Build them with MPCDFOptions(Ts=..., Np=..., Q=..., R=...) or use make_mpc_df."
            )
        from flatmpc.flatness.maps import check_maps_match  # maps of another system: a clear error (issue 14)
        check_maps_match(system, maps, "MPCDFController")
        self.system, self.maps, self.options = system, maps, options
        o = options
        nx, nu = system.nx, system.nu
        self.nx, self.nu, self.Np = nx, nu, o.Np
        self.name = name or ("mpc-df-preview" if o.disturbance_model == "preview" else "mpc-df")
        self.p = system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
        if self.p.shape != (system.n_p,):
            raise DimensionError(f"MPCDFController: p must have shape ({system.n_p},), received {self.p.shape}.")
        self.n_dbar = maps.n_dbar
        # The simulator wants >= 1 order; a disturbance-free map has 0 (then dbar is sliced to n_dbar).
        self.n_dbar_orders = max(1, maps.n_dbar_orders)
        self._slice_dbar = maps.n_dbar_orders == 0 and system.nd > 0
        self.preview_model = o.disturbance_model == "preview"
        self.n_preview = o.Np if self.preview_model else 0
        self.linear = maps.state_map_kind == "linear"
        self.reference: BoundReference | None = o.reference.bind(maps) if o.reference is not None else None
        names = system.state_names

        # Weights and bounds.
        self.Q = _weight_matrix(o.Q, names, "Q")
        self.Qf = _weight_matrix(o.terminal, names, "terminal")
        r = np.asarray(o.R, dtype=float)
        if r.ndim == 0:
            r = np.full(nu, float(r))
        self.R = np.diag(r) if r.ndim == 1 else r
        if self.R.shape != (nu, nu):
            raise DimensionError(f"MPCDFOptions.R: expected 1, {nu} or ({nu}, {nu}) weights, received {r.shape}.")
        if np.min(np.linalg.eigvalsh(0.5 * (self.R + self.R.T))) <= 0:
            raise ConfigurationError("MPCDFOptions.R must be positive definite (the QP needs a strictly convex cost).")
        self.v_min, self.v_max = _per_input(o.v_min, nu, "v_min"), _per_input(o.v_max, nu, "v_max")
        NU = o.Np * nu
        self.NU = NU

        # Flat coordinates and the state map.
        self._lin = FastFunction(self._linearization_function(), mode=o.fast_mode)
        self._lin.arg["p"][:] = self.p
        if self.linear:
            S, Dr = maps.state_map_matrices(self.p)
            self._lin.arg["x"][:] = 0.0
            self._lin.arg["dbar"][:] = 0.0
            self._lin()
            self.M = self._lin.res["Jx"].copy()
            self.N = self._lin.res["Jd"].copy()
            self.z_offset = self._lin.res["z"].copy()
            self._has_offset = bool(np.any(self.z_offset != 0.0))
            self._check_linear(S, Dr)
        # linearize where the controller will operate: at the reference's state at t = 0
        x_lin = np.zeros(nx) if self.reference is None else np.asarray(self.reference.x(0.0, p=self.p), dtype=float)
        if not self.linear:
            z0 = np.zeros(nx)
            S, Dr = self._linearize(x_lin, np.zeros(self.n_dbar), z0)
            if not (np.all(np.isfinite(x_lin)) and np.all(np.isfinite(S)) and np.all(np.isfinite(Dr))):
                at = ", ".join(f"{n}={v:.4g}" for n, v in zip(names, x_lin, strict=True))
                where = "the flat origin (x = 0)" if self.reference is None else f"the reference at t = 0 ({at})"
                raise ConfigurationError(
                    f"MPCDFController: the state map of {system.name!r} is singular at {where}: its Jacobian "
                    "dz/dx cannot be inverted there, so the flat chain cannot be linearized. "
                    + ("Give the operating point as reference=Setpoint({...}) (flatmpc.references)."
                       if self.reference is None
                       else "Choose a reference inside the region where the maps are regular.")
                )
        self.S, self.Dr = np.asarray(S, dtype=float), np.asarray(Dr, dtype=float).reshape(nx, self.n_dbar)
        self._S_H = self.S.copy()
        nb = self.n_dbar

        # The chain over one sample under the options' hold (.hold); condensed below (.prediction).
        self.prediction_hold = o.prediction_hold  # the simulator warns when the plant holds the other input
        self.hold = hold_discretization(maps, o.Ts, o.prediction_hold, x_lin, np.zeros(nb), self.p, self.S, self.Dr)
        self._hold0 = self.hold
        self.Ad, self.Bd = self.hold.Ad, self.hold.Bd
        self.Rbar = np.kron(np.eye(o.Np), self.R)
        self._dall = np.zeros((o.Np + 1) * nb)  # [dbar; preview] for a u-held prediction's drift (per step)
        self._Zr: np.ndarray | None = None  # the one-sample model's residual along the plan (.prediction)
        self._g_res = np.zeros(NU)
        self._stage_hold = None  # the chain per stage along the plan, once re-discretized (.prediction)
        self._varies: bool | None = None  # whether dv/dx depends on (x, u): decided on first use (.prediction)

        # Weighted named quantities: q_k = Cz z_k + Cv v_k + Cd dbar_k + q0 (package docstring).
        qnames = system.quantity_names
        for k in o.quantities:
            if k not in qnames:
                raise UnknownOptionError("quantity in MPCDFOptions.quantities", k, qnames)
        nq = len(o.quantities)
        if nq and not self.linear:
            raise ConfigurationError(
                f"MPCDFOptions.quantities: quantity weights need a linear state map; {system.name!r} has a "
                f"{maps.state_map_kind} one (relinearized every step). Weight the states in Q, or use NMPC."
            )
        v_scale = np.where(np.isfinite(self.v_min) & np.isfinite(self.v_max),
                           np.maximum(np.abs(self.v_min), np.abs(self.v_max)), 1.0)
        self.Cz, self.Cv, self.Cd, self.q0 = flat_quantity_matrices(
            system, maps, tuple(o.quantities), self.p, v_scale=v_scale
        )
        self.Wq = np.diag(np.array(list(o.quantities.values()), dtype=float).reshape(nq))

        self.horizon_radius: float | None = None  # the unconstrained horizon law's |lambda|, when "auto" decided
        self.terminal_rho = 1.0  # the tail law's input-weight factor of terminal_cost="bounded_dare" (.terminal)
        self.terminal_cost = self._resolve_terminal_cost()
        if self.terminal_cost != "none":
            self.Qf = self.Qf + self._dare_terminal()
        self.Qbar = stage_weights(self.Q, self.Qf, o.Np)
        self._Q3 = np.stack([self.Qbar[i * nx : (i + 1) * nx, i * nx : (i + 1) * nx] for i in range(o.Np)])
        self._residual = self._plans_residual()  # the steps add the plant's sample along the plan (.prediction)
        self._condense()  # Phi, Psi, H, F, G, Gd, g0, the scaling and the scaled terms (.prediction)
        dv = self.Dv
        self._lbs = np.tile(self.v_min, o.Np) / dv
        self._ubs = np.tile(self.v_max, o.Np) / dv

        self._setup_rows()
        self.solver_name = o.solver if o.solver != "auto" else auto_solver(self)
        self._make_qp()
        self._guard = InputGuard(system, maps, self.u_min, self.u_max, self.name, self.p)
        self._u_last: np.ndarray | None = None
        # the stabilizing fallback laws (.safeguard): the flat chain's LQR, the plant's LQR at x_lin
        self._z_eq = np.zeros(nx)
        self._linearize(x_lin, np.zeros(nb), self._z_eq)
        self._laws = fallback_laws(system, maps, self.Q, self.R, o.Ts, self.S, self.Ad, self.Bd, x_lin, self.p,
                                   self.u_min, self.u_max)
        self._qp_recovery = None  # the all-soft QP, built on the first infeasible step (.apply)
        self._x_lo = np.array([sig.range[0] for sig in system.states], dtype=float)  # the maps' verified box
        self._x_hi = np.array([sig.range[1] for sig in system.states], dtype=float)

        # Input map.
        self._alpha_u = FastFunction(maps.input_map, mode=o.fast_mode)
        self._alpha_u.arg["p"][:] = self.p

        # Buffers.
        self._z = np.zeros(nx)
        self._gs = np.zeros(NU)
        self._dpred = np.zeros(o.Np * nb)
        self._plan = np.zeros(NU)
        self._v = self._plan[:nu]  # last_v: a view of the plan's first move
        self._u_buf = np.zeros(nu)
        self._u_ret = self._u_buf
        self.timing = np.zeros(4)
        self._qp_seconds = 0.0  # backend time of the current step (the nonlinear path's breakdown, .nonlinear)
        self._profile = bool(o.profile)

        # The per-step function (linear state maps): one FastFunction call from (x, dbar, preview)
        # to z, the scaled linear term gs, the unconstrained plan and its input (package docstring).
        self._fused = False
        self._step_ff: FastFunction | None = None
        if self.linear:
            self._build_step_function()
        self.unconstrained_path = bool(
            self.linear and o.unconstrained_fast_path and o.scaling and self._A.shape[0] == 0
        )
        self._setup_reference()
        # where a nonlinear state map is linearized: along the plan, iterated (.iterated), or at the state
        self.linearization = "state" if self.linear else (
            o.linearization if o.linearization != "auto" else ("plan" if (self._A.shape[0] or self.force_limits)
                                                               else "state"))
        self._plan_lin = None
        self._offsets_zero = False
        if self.linearization == "plan":
            from flatmpc.controllers.mpc_df.iterated import PlanLinearization

            self._plan_lin = PlanLinearization(maps, o.Np, self.p, o.fast_mode)
        self._build_nonlinear_terms()
        self._setup_hold_update()
        # the u-held prediction re-discretized along the plan: the plant's own samples there (.iterated, .plan_sample)
        self._plan_sample = None
        if self._plan_lin is not None and o.prediction_hold == "u" and o.hold_update_tol is not None \
                and plan_sample_supported(maps) is None:
            self._plan_sample = PlanSample(maps, o.Ts, o.Np, self.p, o.fast_mode)
        self._engine = None
        self._setup_engine()
        self.reset()

    def __reduce_ex__(self, protocol: object) -> tuple:
        """Not picklable or copyable (raises ConfigurationError): see the message."""
        raise ConfigurationError(
            f"{type(self).__name__} {self.name!r} cannot be pickled or copied: it holds compiled code and buffers "
            "bound to its own memory (a copy would share them). Build another one from the same inputs, "
            "MPCDFController(system, maps, options) or make_mpc_df(...); to send it to a worker, send the frozen "
            "options (MPCDFOptions) and build it there."
        )

    def _stage_weights_flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stage cost in flat coordinates: ``Qz = S' Q S + Cz' W Cz``, ``Rz = R + Cv' W Cv``, ``Nz = Cz' W Cv``."""
        S = self.S
        return (S.T @ self.Q @ S + self.Cz.T @ self.Wq @ self.Cz, self.R + self.Cv.T @ self.Wq @ self.Cv,
                self.Cz.T @ self.Wq @ self.Cv)

    def _resolve_terminal_cost(self) -> str:
        """``terminal_cost``, with ``"auto"`` decided: ``"bounded_dare"`` where soft rows meet a finite v box and
        the unconstrained horizon law does not stabilize the chain (spectral radius >= 1, :mod:`.terminal`),
        else ``"none"``."""
        o = self.options
        if o.terminal_cost != "auto":
            return o.terminal_cost
        boxed = bool(np.any(np.isfinite(self.v_min)) or np.any(np.isfinite(self.v_max)))
        if not (o.soft_constraints and boxed):
            return "none"
        Qz, Rz, Nz = self._stage_weights_flat()
        PN = self.S.T @ (self.Q + self.Qf) @ self.S
        self.horizon_radius = horizon_law_radius(self.Ad, self.Bd, Qz, Rz, Nz, PN, o.Np)
        return "bounded_dare" if self.horizon_radius >= 1.0 else "none"

    def _dare_terminal(self) -> np.ndarray:
        """``S^-T P S^-1 - Q``: the terminal weight that makes x(k+Np)'s weight the DARE's P [weight on x].

        P solves the discrete Riccati equation of the chain (Ad, Bd) with the stage cost in flat
        coordinates ``z' Qz z + 2 z' Nz v + v' Rz v``: ``Qz = S' Q S + Cz' W Cz``, ``Rz = R + Cv' W
        Cv``, ``Nz = Cz' W Cv`` (the quantities' dbar part is a disturbance and left out). The
        horizon's cost is ``sum_{k=0}^{Np-1} l(z_k, v_k) + x_Np' (Q + Q_f) x_Np`` up to the
        constant ``x_0' Q x_0`` (the state cost runs over x_1 .. x_Np), so the terminal weight
        that makes it the infinite-horizon cost is ``Q_f = S^-T P S^-1 - Q`` (PSD for Cz = 0).
        ``"bounded_dare"``: the soft rows' quadratic penalty in Qz and the input weight scaled until
        the tail law stays inside the v box (:mod:`.terminal`; the factor in ``terminal_rho``).
        """
        S = self.S
        Qz, Rz, Nz = self._stage_weights_flat()
        try:
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError as exc:
            raise ConfigurationError(
                f"MPCDFOptions.terminal_cost={self.terminal_cost!r}: the state map's Jacobian S is singular "
                f"at the operating point ({exc}). Use terminal_cost='none', or a reference where the maps are regular."
            ) from exc
        if self.terminal_cost == "bounded_dare":
            rows, weights, starts = self._soft_rows_flat(S)
            v_half = 0.5 * (self.v_max - self.v_min)  # inf where a side is unbounded
            P, self.terminal_rho = bounded_cost_to_go(self.Ad, self.Bd, Qz, Rz, Nz, rows, weights, v_half, starts)
        else:
            P = dare_cost_to_go(self.Ad, self.Bd, Qz, Rz, Nz)
        P = Si.T @ P @ Si - self.Q
        return 0.5 * (P + P.T)

    def _soft_rows_flat(self, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The soft rows in flat coordinates: rows a' S (m, nz), l2 / width^2 (m,), one-width starts (nz, m).

        A row's start is the smallest state deviation (each state in units of its range's
        magnitude) that puts the row one limit width beyond its limit: ``x = width D^2 a / (a' D^2
        a)``, mapped to flat coordinates with S^-1.
        """
        names = self.system.state_names
        cons = self.options.soft_constraints
        l2 = float(self.options.soft_penalty[1])
        d2 = np.array([max(abs(lo), abs(hi)) if math.isfinite(max(abs(lo), abs(hi))) else 1.0
                       for lo, hi in (sig.range for sig in self.system.states)], dtype=float) ** 2
        a = np.array([sc.vector(names) for sc in cons], dtype=float).reshape(-1, self.nx)
        width = np.array([Limits.soft_scale(sc.lo, sc.hi) for sc in cons], dtype=float)
        x_start = (a * d2).T * (width / np.maximum(np.einsum("ij,ij->i", a * d2, a), 1e-300))
        return a @ S, l2 / width**2, np.linalg.solve(S, x_start)

    def _check_linear(self, S: np.ndarray, Dr: np.ndarray) -> None:
        """The Jacobians of to_flat must invert state_map_matrices (both describe one affine map)."""
        err = np.max(np.abs(self.M @ S - np.eye(self.nx)))
        err_d = np.max(np.abs(self.M @ np.asarray(Dr).reshape(self.nx, -1) + self.N), initial=0.0)
        scale_d = max(1.0, np.max(np.abs(self.N), initial=0.0))
        if err > 1e-8 or err_d > 1e-8 * scale_d:
            raise ConfigurationError(
                f"MPCDFController: maps.state_map_matrices() is not the inverse of to_flat's Jacobian "
                f"(|M S - I| = {err:.2e}, |M Dr + N| = {err_d:.2e}); the maps are inconsistent. Re-derive them."
            )

    def _make_qp(self) -> None:
        """The QP backend on the constructed problem (soft rows wrapped when there are any)."""
        o, p0 = self.options, self._qp_problem0
        problem = dataclasses.replace(p0, **{k: np.array(getattr(p0, k), copy=True) for k in
                                             ("H", "g", "lb", "ub", "A", "l", "u") if getattr(p0, k) is not None})
        if self._soft_mask.any():
            self.qp = SoftRowsQP(self.solver_name, problem, o.qp_settings(), self._soft_mask, *self._soft_weights())
            return
        try:
            self.qp = make_qp_solver(self.solver_name, problem, o.qp_settings())
        except SolverUnavailableError:
            if o.solver != "auto" or self.solver_name == DEFAULT_SOLVER:
                raise
            self.solver_name = DEFAULT_SOLVER  # "auto" chose boxqp, whose C could not be built here
            self.qp = make_qp_solver(self.solver_name, problem, o.qp_settings())

    def reset(self) -> None:
        """Restore the constructed state: plan, warm starts, events, counters, the relinearized Hessian.

        A reset controller reproduces a freshly built one bitwise (to the QP backend's determinism).
        """
        if not hasattr(self, "_initial"):  # the first call, from the constructor: remember that state
            self._initial = {k: np.array(getattr(self, k), copy=True) for k in ("_S_H", "H", "Hs", "_W")}
            self.qp.reset_warm_start()
        else:
            if self._H_moved:  # the nonlinear path changed H: back to the constructed one
                for k, val in self._initial.items():
                    setattr(self, k, val.copy())
            if self._k:  # the backend's workspace holds the last step's data: a new one on the constructed QP
                self._make_qp()
            else:
                self.qp.reset_warm_start()
        had_residual = self._Zr is not None
        self._Zr = None
        if self.hold is not self._hold0 or self._stage_hold is not None or had_residual:
            # re-discretized while running (.prediction): back to the constructed one
            self.hold = self._hold0
            self._stage_hold = None
            self._hold_K = self._initial_hold_K()
            self._condense()
            self._after_condense()
        self.n_hold_updates = 0
        self._H_moved = False
        self._H_pending = False
        if self._engine is not None:
            self._engine.reset()
        self._u_last = None
        self._pred_cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._guard.reset()
        self._z[:] = 0.0
        self._gs[:] = 0.0
        self._dpred[:] = 0.0
        self.timing[:] = 0.0
        self.last_v: np.ndarray | None = None
        self.last_status = StepStatus.OK
        self.events: list[ControllerEvent] = []
        self._last_qp: QPResult | None = None
        self._last_unconstrained = False
        self._plan[:] = 0.0
        self._have_plan = False
        self._k = 0
        self.n_fallbacks = 0
        self.n_recoveries = 0
        self._x_step: np.ndarray | None = None  # the nonlinear path's measured state of the step (.apply)
        self.last_iterations = 0  # QP solves of the last step's linearization iterations (.iterated)
        self.n_iterations = 0
        self._fallback_run = 0
        self.n_unconstrained = 0
        self.n_qp = 0

    @property
    def fast_mode(self) -> str:
        """Evaluation path of the per-step CasADi calls in use: ``"compiled"`` or ``"buffer"``."""
        ff = getattr(self, "_step_ff", None) or self._alpha_u
        return str(ff.mode)

    @property
    def last_qp(self) -> QPResult | None:
        """The QP result of the last step (scaled variables); None before the first step.

        After a step on the unconstrained path it is built on access from the plan: status
        SOLVED, 0 iterations, zero multipliers, ``backend_status = "unconstrained"``.
        """
        if self._engine is not None and self._k:
            return self._c_last_qp()
        if self._last_unconstrained:
            xs = self._plan / self.Dv
            obj = float(0.5 * xs @ self.Hs @ xs + self._gs @ xs)
            m = self._A.shape[0]
            return QPResult(xs, QPStatus.SOLVED, 0, 0.0, obj, np.zeros(m), np.zeros(self.NU), "unconstrained")
        return self._last_qp

    @property
    def _u_out(self) -> np.ndarray:
        """The buffer holding the last returned u (nu,)."""
        return self._u_ret
