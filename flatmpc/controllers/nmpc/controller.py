"""The NMPC controller: options checked against the system, then step, fallback, events, plan.

:class:`NMPCController` ``(system, maps, options, p=None)`` implements the
:class:`~flatmpc.controllers.base.Controller` protocol: ``step(t [s], x (nx,), dbar (n_dbar,),
preview (n_preview, n_dbar)) -> u (nu,) [unit(u)]`` with ``n_dbar = nd * n_dbar_orders``. The NLP
is built by :mod:`~flatmpc.controllers.nmpc.transcription`, solved by
:mod:`~flatmpc.controllers.nmpc.solvers` from the guess of
:mod:`~flatmpc.controllers.nmpc.initial_guess`; a rejected solve falls back to the shifted
previous plan or the safe input (package docstring, "Per-step status").
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal

import casadi as ca
import numpy as np

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.nmpc.initial_guess import _InitialGuessMixin
from flatmpc.controllers.nmpc.options import NMPCOptions, _square
from flatmpc.controllers.nmpc.solvers import _SolverMixin
from flatmpc.controllers.nmpc.transcription import _signal_scale, _TranscriptionMixin
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import BoundReference
from flatmpc.system import FlatSystem


class NMPCController(_TranscriptionMixin, _SolverMixin, _InitialGuessMixin):
    """Multiple-shooting NMPC on the nonlinear model (see :mod:`flatmpc.controllers.nmpc`).

    Parameters
    ----------
    system : FlatSystem
        The plant model.
    maps : FlatnessMaps
        Its derived maps; ``flat_input`` defines v in the cost and the v bounds.
    options : NMPCOptions
        Horizon, weights, bounds, solver.
    p : numpy.ndarray, shape (np,), optional
        Model parameters (default ``system.p_default``).

    Attributes
    ----------
    name, n_preview, n_dbar_orders, last_v, last_status, events
        The :class:`~flatmpc.controllers.base.Controller` protocol.
    last_iterations : int
        Solver iterations of the last step (IPOPT or SQP iterations).
    last_solver_time : float
        Wall time of the last nlpsol call alone [s] (the solver is called through a CasADi
        ``Function.buffer``, which does not record ``t_wall_total``; this is measured around
        that call and excludes the Python work of the step).
    last_cost : float
        Optimal cost of the last step (the OCP objective in the package docstring), NaN after a
        fallback.
    last_return_status : str
        The solver's ``return_status`` string of the last step.
    last_stats : dict
        The solver's full ``stats()`` of the last step (timings per function, QP time, ...).
    solver : casadi.Function
        The ``nlpsol`` Function, built once.
    rollout : casadi.Function
        ``rollout(x0, U, dbar_nodes) -> X, V, J``: the prediction and the OCP cost of any input
        sequence U (nu, Np), with ``dbar_nodes`` (n_dbar, Np+1) the disturbance at t + k Ts.
    """


    flat_input_hold: bool = False  # computes u itself: the plant holds u (zero-order hold)
    terminal_option: str = ("a terminal weight on x(k+Np) (its option terminal, e.g. the DARE solution of the "
                            "linearization at the operating point)")
    """The option that adds a terminal weight, as the closed loop's warnings name it."""

    def __init__(
        self, system: FlatSystem, maps: FlatnessMaps, options: NMPCOptions, p: np.ndarray | None = None
    ) -> None:
        if not isinstance(options, NMPCOptions):
            raise ConfigurationError(
                f"NMPCController: expected options of type NMPCOptions, received {type(options).__name__}. "
                "Build them with NMPCOptions(Q=..., R=...)."
            )
        if maps is None:
            raise ConfigurationError(
                "NMPCController needs the system's flatness maps (v = flat_input(x, u, dbar) is in the cost); "
                "pass maps=derive_flatness(system)."
            )
        self.system, self.maps, self.options = system, maps, options
        self.terminal_cost = "none" if options.terminal is None else "weight"
        """``"none"``: the horizon ends without a terminal weight; ``"weight"``: with the option's ``terminal``."""
        o = options
        nx, nu, nd, Np = system.nx, system.nu, system.nd, o.Np
        self._nx, self._nu, self._nd, self._Np = nx, nu, nd, Np
        self.p = system.p_default.copy() if p is None else np.asarray(p, dtype=float).reshape(-1).copy()
        if self.p.shape != (system.n_p,):
            raise DimensionError(f"NMPCController: p must have shape ({system.n_p},), received {np.shape(p)}.")
        if maps.flat_input.size1_in(0) != nx or maps.flat_input.size1_out(0) != nu:
            raise DimensionError(
                f"NMPCController: maps.flat_input does not match the system ({nx} states, {nu} inputs); "
                "derive the maps from this system with derive_flatness(system)."
            )
        Qm = _square(o.Q, nx, "Q")
        Rm = _square(o.R, nu, "R", scalar_ok=True)
        if np.min(np.linalg.eigvalsh(Rm)) <= 0:
            raise ConfigurationError("NMPCOptions.R must be positive definite (every v needs a weight > 0).")
        Pm = np.zeros((nx, nx)) if o.terminal is None else _square(o.terminal, nx, "terminal")
        self.Q, self.R, self.P = Qm, Rm, Pm
        qnames = system.quantity_names
        for k in o.quantity_weights:
            if k not in qnames:
                raise UnknownOptionError("quantity in NMPCOptions.quantity_weights", k, qnames)
        self._q_idx = [qnames.index(k) for k in o.quantity_weights]
        self._q_w = np.array(list(o.quantity_weights.values()))
        self.reference: BoundReference | None = o.reference.bind(maps) if o.reference is not None else None

        def per_input(b: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
            if b.shape[0] == 1:
                b = np.tile(b, (nu, 1))
            if b.shape[0] != nu:
                raise DimensionError(
                    f"NMPCOptions.{what}: expected 1 or {nu} (low, high) pairs, received {b.shape[0]}. "
                    "Give one pair for all inputs or one per input."
                )
            return b[:, 0].copy(), b[:, 1].copy()

        self.v_min, self.v_max = per_input(o.v_bounds, "v_bounds")
        self.u_min, self.u_max = per_input(o.u_bounds, "u_bounds")
        self._bounded = {"v", "u"} if o.bound_on == "both" else {o.bound_on}  # the bounds in the NLP
        self._input_limits = (self.u_min, self.u_max) if "u" in self._bounded else (None, None)

        # --- protocol attributes
        self.name: str = str(o.name)
        self._fname = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", f"{system.name}_{self.name}"))
        self.n_dbar_orders: int = max(2, maps.n_dbar_orders) if nd > 0 else maps.n_dbar_orders
        self.n_preview: int = Np if (o.preview and nd > 0) else 0
        self.last_v: np.ndarray | None = None
        self.last_status: StepStatus = StepStatus.OK
        self.events: list[ControllerEvent] = []
        self.last_iterations: int = 0
        self.last_solver_time: float = math.nan
        self.last_cost: float = math.nan
        self.last_return_status: str = ""
        self.last_stats: dict[str, Any] = {}
        self._n_dbar = nd * self.n_dbar_orders  # the controller's dbar (>= the maps')
        self._n_dbar_maps = nd * maps.n_dbar_orders

        # --- decision parametrization and scales
        self.decision: Literal["u", "v"] = self._resolve_decision()
        self._xs = np.array([_signal_scale(s.range) for s in system.states])
        self._us = np.array([_signal_scale(s.range) for s in system.inputs])
        xu, uu, du = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("dbar", self._n_dbar_maps)
        dvdu = ca.Function("dvdu", [xu, uu, du], [ca.jacobian(maps.flat_input(xu, uu, du, ca.DM(self.p)), uu)])
        if self.reference is None:
            x_lin, u_lin = np.zeros(nx), np.zeros(nu)
        else:  # where the controller operates (the origin may be singular for the maps)
            x_lin, u_lin = self.reference.state_input(0.0, p=self.p)
        gain = np.linalg.norm(np.asarray(dvdu(x_lin, u_lin, np.zeros(self._n_dbar_maps)), dtype=float), axis=0)
        v_nominal = np.where(np.isfinite(gain) & (gain > 0), gain * self._us, 1.0)  # v that the input range moves
        vb = np.maximum(np.abs(np.where(np.isfinite(self.v_min), self.v_min, 0.0)),
                        np.abs(np.where(np.isfinite(self.v_max), self.v_max, 0.0)))
        self._vs = np.where(vb > 0, vb, v_nominal)
        finite = {"v": bool(np.any(np.isfinite(self.v_min) | np.isfinite(self.v_max))),
                  "u": bool(np.any(np.isfinite(self.u_min) | np.isfinite(self.u_max)))}
        # bounds on the decision itself are simple bounds; on the other quantity nonlinear constraints
        other = "u" if self.decision == "v" else "v"
        self._g_bound: str | None = other if (other in self._bounded and finite[other]) else None

        self._build(Qm, Rm, Pm)
        self._alloc()
        self.reset()


    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        """Forget warm starts, the fallback plan, events and last-step records."""
        self._u_last = None
        self.n_fallbacks = 0
        self.n_retries = 0
        self._have_plan = False
        self._plan_age = 0
        self._step = 0
        self._t = 0.0
        self._w[:] = 0.0
        self._lam_x[:] = 0.0
        self._lam_g[:] = 0.0
        self._plan_U[:] = 0.0
        self.events = []
        self.last_v = None
        self.last_status = StepStatus.OK
        self.last_iterations = 0
        self.last_solver_time = math.nan
        self.last_cost = math.nan
        self.last_return_status = ""

    def dbar_nodes(self, dbar: np.ndarray, preview: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The disturbance nodes (n_dbar, Np+1) at t + k Ts the prediction uses.

        Parameters
        ----------
        dbar : numpy.ndarray, shape (n_dbar,)
            Disturbance and derivatives at t (``n_dbar = nd * n_dbar_orders``).
        preview : numpy.ndarray, shape (n_preview, n_dbar)
            Preview rows (ignored, and may have zero rows, when ``preview=False``).
        out : numpy.ndarray, optional
            Array of shape (n_dbar, Np+1) to write into.
        """
        nb, Np = self._n_dbar, self._Np
        D = np.empty((nb, Np + 1), order="F") if out is None else out
        if nb == 0:
            return D
        dbar = np.asarray(dbar, dtype=float).reshape(-1)
        if dbar.shape != (nb,):
            raise DimensionError(
                f"{self.name}: dbar must have shape ({nb},) (nd * n_dbar_orders = {self._nd} * "
                f"{self.n_dbar_orders}), received {np.shape(dbar)}. Build dbar with the controller's n_dbar_orders."
            )
        if self.n_preview:
            pv = np.asarray(preview, dtype=float)
            if pv.shape != (Np, nb):
                raise DimensionError(
                    f"{self.name}: preview must have shape ({Np}, {nb}), received {pv.shape}. "
                    "Give the controller its n_preview rows of dbar at t + (j+1) Ts."
                )
            D[:, 0] = dbar
            D[:, 1:] = pv.T
        else:
            np.matmul(self._taylor, dbar, out=self._taylor_out)
            D[:, :] = self._taylor_out.reshape(Np + 1, nb).T
        return D

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """Solve the OCP at time t [s] from state x and return u [unit(u)], shape (nu,)."""
        self._t = float(t)
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self._nx,) or not np.all(np.isfinite(x)):
            raise DimensionError(f"{self.name}: x must be a finite array of shape ({self._nx},), received {x!r}.")
        self._P_x0[:] = x
        self.dbar_nodes(dbar, preview, out=self._P_D)
        if self._ref is not None:
            self._ref_fill(self._t)
        self._prepare_initial_guess(x)
        # the short (real-time) solve only from a plan converged on the previous step
        conv = self._solve_conv is not None and not (
            self.options.warm_start and self._have_plan and self._plan_age == 0)
        self.last_solver_time, self.last_iterations = 0.0, 0
        status, msg, res = self._converge() if conv else self._solve_with_retry(self._solve, self._solve_alt, rti=True)
        if status is StepStatus.FALLBACK and not conv and self._solve_conv is not None:
            self.n_retries += 1  # the short solve was rejected: converge from the same guess
            status, msg, res = self._converge()
        if self._solve_conv is None and not (self.options.warm_start and self._have_plan and self._plan_age == 0):
            status, msg, res = self._continue_cold(status, msg, res)
        w, lam_x, lam_g = res["x"], res["lam_x"], res["lam_g"]
        f = float(res["f"][0])
        # the singular guard protects u computed by the input map: every u with decision v, and the
        # safe input of a fallback; a u that is the NLP's own decision needs no decoupling
        from_map = self.decision == "v"
        if status is StepStatus.FALLBACK:
            if from_map and self._guard.singular(x, self._u_guess(), self._P_D[: self._n_dbar_maps, 0]):
                msg += self._singular_advice(x)
            self._event("nonfinite" if msg.startswith("solver returned non-finite") else "solver_failed", msg)
            self._u_out[:], mapped = self._fallback(x)
            from_map = from_map or mapped
            self.last_cost = math.nan
            ev = self._v_of
            ev.arg["x"][:], ev.arg["u"][:], ev.arg["dbar"][:] = x, self._u_out, self._P_D[: self._n_dbar_maps, 0]
            ev()
            self.last_v = ev.res["v"].copy()
        else:
            self._w[:], self._lam_x[:], self._lam_g[:] = w, lam_x, lam_g
            self._unpack.arg["w"][:], self._unpack.arg["par"][:] = w, self._par
            self._unpack()
            self._plan_U[:] = self._unpack.res["U"]
            self._have_plan, self._plan_age = True, 0
            self._u_out[:] = self._plan_U[:, 0]
            self.last_cost = f
            self.last_v = self._unpack.res["V"][:, 0].copy()
        guard = self._guard
        if not np.all(np.isfinite(self._u_out)):  # never hand out NaN
            self._u_out[:] = guard.safe_input(self._u_last)
            self._event("nonfinite", f"non-finite input replaced by the last one clipped, u = {self._u_out.tolist()}")
            status = StepStatus.FALLBACK
        elif from_map and guard._check is not None and guard.singular(x, self._u_out,
                                                                        self._P_D[: self._n_dbar_maps, 0]):
            guard.event_singular(self.events, self._step, self._t, x)
            self._u_out[:] = guard.safe_input(self._u_last)
            status = StepStatus.FALLBACK
        guard.clip(self._u_out, self.events, self._step, self._t)  # solver-tolerance overshoots: an event only
        self._u_last = self._u_out.copy()
        self.last_status = status
        self._step += 1
        return self._u_out

    # ------------------------------------------------------------------ helpers
    def _ref_fill(self, t: float) -> None:
        """x_ref, v_ref at t + k Ts into the NLP parameters (x_ref from the maps at the dbar nodes)."""
        r = self._ref
        r.update(t)
        nbm = self._n_dbar_maps
        D = self._P_D[:nbm].T if nbm else None  # (Np+1, n_dbar) rows of the maps' dbar at the nodes
        self._ref_states.fill(r.Z, D, self._ref_X)
        self._P_Xref[:, :] = self._ref_X.T
        self._P_Vref[:, :] = r.V[:-1].T

    def _u_guess(self) -> np.ndarray:
        """The input the singular check of a failed step is taken at: the last applied one, else 0."""
        return np.zeros(self._nu) if self._u_last is None else self._u_last

    def _singular_advice(self, x: np.ndarray) -> str:
        """What a solve that failed at a singular point of the input map should say (decision v)."""
        names = self.system.state_names
        point = ", ".join(f"{n} = {float(v):.4g}" for n, v in zip(names, x, strict=True))
        return (f"; the input map is singular at the measured state ({point}: the decoupling dy^(r)/du "
                "vanishes), where decision='v' makes the NLP evaluate u_0 = input_map(x, v_0) (inf/NaN). "
                f"Use decision='u' (flatmpc: --set {self.name}.decision=u), whose NLP needs no input map")

    def _fallback(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """The previous plan shifted by the steps since it was computed, while it covers the step.

        Before any plan, or once the plan is Np steps old (its horizon has run out), the safe
        input: u = input_map(x, v_ref(t), dbar) (v_ref = 0 without a reference), clipped into the
        limits (the v bounds clip v first), 0 clipped when that is not finite.

        Returns
        -------
        u : numpy.ndarray, shape (nu,)
            The input [unit(u)].
        from_map : bool
            True when u is the safe input computed by the input map (the singular guard applies).
        """
        self.n_fallbacks += 1
        if self._have_plan:
            self._plan_age += 1
            if self._plan_age < self._Np:
                k = self._plan_age
                self._event("fallback", f"using the plan of {k} step(s) ago, entry {k} of {self._Np}")
                return self._plan_U[:, k], False
        v = np.zeros(self._nu) if self._ref is None else np.array(self._ref.V[0], dtype=float)
        v = np.clip(v, self.v_min, self.v_max)
        nbm = self._n_dbar_maps
        u = np.asarray(self.maps.input_map(x, v, self._P_D[:nbm, 0], self.p), dtype=float).reshape(-1)
        u = self._guard.safe_input(u if u.shape == (self._nu,) else None)
        why = (f"the last plan is {self._plan_age} step(s) old (horizon {self._Np})" if self._have_plan
               else "no plan yet")
        self._event("fallback", f"{why}: the safe input u = {u.tolist()} (input map at v = "
                                f"{'v_ref' if self._ref is not None else '0'}, clipped to the limits; a singular "
                                "input map replaces it by the last input, with its own event)")
        return u, True

    def __repr__(self) -> str:
        o = getattr(self, "options", None)
        if o is None:
            return f"{type(self).__name__}(under construction)"
        return f"{type(self).__name__}({self.system.name!r}, solver={o.solver!r}, Ts={o.Ts:g}, Np={o.Np})"

    def describe(self) -> str:
        """One paragraph: solver, horizon, bounds and how the steps so far went (fallbacks, retries)."""
        o = self.options
        sqp = (f", {o.max_sqp_iter} SQP iteration(s) per step ({o.cold_sqp_iter} on cold starts), qpsol {o.qpsol}"
               if o.solver == "sqp"
               else f", IPOPT tol {o.tol:g}, {o.max_iter} iterations per solve ({o.cold_max_iter} on cold starts)")
        text = (f"{self.name}: multiple-shooting NMPC, Np = {o.Np}, Ts = {o.Ts:g} s, decision {self.decision}, "
                f"bounds on {o.bound_on}{sqp}.")
        if self._step:
            text += (f" {self._step} step(s): {self.n_fallbacks} fell back to an older plan or the safe input"
                     f" ({100.0 * self.n_fallbacks / self._step:.0f} %)")
            text += f", {self.n_retries} short solve(s) retried to convergence." if o.solver == "sqp" else "."
        return text

    def _event(self, kind: str, message: str) -> None:
        self.events.append(ControllerEvent(step=self._step, time=self._t, kind=kind, message=message))

    def plan(self) -> dict[str, np.ndarray]:
        """The current iterate by name, in physical units: ``X`` (nx, Np+1), ``U`` and ``V`` (nu, Np).

        After a step this is the solution of that step (before the next step shifts it).
        """
        self._unpack.arg["w"][:], self._unpack.arg["par"][:] = self._w, self._par
        self._unpack()
        return {k: self._unpack.res[k].copy() for k in ("X", "U", "V")}

    def evaluate(self, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray, U: np.ndarray, t: float = 0.0) -> float:
        """The OCP cost of the input sequence U (nu, Np) [unit(u)] from x, on the nonlinear model.

        Uses the same integrator, disturbance nodes and cost as the NLP (not its constraints), so
        the optimal cost of :meth:`step` is at most this for every U that satisfies the bounds.
        With a reference, it is read at t + k Ts (t [s], default 0) as in :meth:`step`.
        """
        D = self.dbar_nodes(dbar, preview)
        Um = np.asarray(U, dtype=float).reshape(self._nu, self._Np)
        if self._ref is None:
            return float(self.rollout(x, Um, D)[2])
        self.dbar_nodes(dbar, preview, out=self._P_D)
        self._ref_fill(float(t))
        return float(self.rollout(x, Um, D, self._P_Xref, self._P_Vref)[2])
