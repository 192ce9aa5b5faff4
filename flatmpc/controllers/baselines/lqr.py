"""The LQR baseline: ``u = -K x`` on the plant linearized and discretized (ZOH), or on the error to a reference.

Call contract
-------------
``LQRController(system, options, p=None, maps=None)`` implements
:class:`~flatmpc.controllers.base.Controller`: K (nu, nx) is computed once in the constructor
from the discrete algebraic Riccati equation of (Ad, Bd) (:mod:`~flatmpc.controllers.baselines.linear`)
with the weights of :class:`LQROptions`; ``step(t, x, dbar, preview)`` returns u of shape (nu,),
``-K x``, or ``u_ref - K (x - x_ref)`` with a reference read through the flatness maps at zero
disturbance, clipped to ``options.u_limits``. ``make_lqr(system, maps, scenario, **overrides)``
is its registry factory: Ts, Q, the reference and the input limits from the scenario, then
``controller_options["lqr"]``, then the overrides (it derives the maps when a reference needs
them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.controllers.baselines.common import (
    ULimits,
    _Base,
    _check_limits,
    _is_real,
    _limit_arrays,
    _scenario_u_limits,
    options_from,
)
from flatmpc.controllers.baselines.linear import discretize, dlqr, linearize
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import BoundReference, HorizonReader, ReferenceStates, check_reference
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem


@dataclass(frozen=True)
class LQROptions:
    """Options of :class:`LQRController`.

    Parameters
    ----------
    Ts : float
        Sample time of the exact (ZOH) discretization [s].
    Q : mapping of state name to weight
        Diagonal state weights [1/unit^2]; states not named get 0 (from the scenario's
        ``cost.Q``).
    R_u : float, sequence of float or None
        Input weight(s) [1/unit(u)^2]. None (default): Bryson's rule with the actuator's range,
        ``1 / u_max^2`` with u_max the largest magnitude of each input's declared
        ``Signal.range`` (1/3000^2 N^-2 for the quarter car), so a state error of its
        acceptable size costs as much as the full actuator force.
    quantity_weights : mapping of quantity name to weight, optional
        Extra weights on performance quantities, linearized at the origin (e.g.
        ``{"chassis_acceleration": w}`` penalizes zs''^2, which feeds through u; this gives
        the cross term N of the cost). Empty by default.
    u_limits : (float, float), sequence of (float, float), or None
        Clip u to [u_min, u_max] (status SATURATED when clipped), one pair for every input or one
        pair per input (in the system's input order); None: no clipping.
    reference : Reference, optional
        Track it: ``u = u_ref - K (x - x_ref)``, the plant linearized at the reference's
        (x_ref, u_ref) at t = 0 (needs the flatness maps); None: regulate x to 0.
    """

    Ts: float
    Q: Mapping[str, float]
    R_u: float | tuple[float, ...] | None = None
    quantity_weights: Mapping[str, float] = dataclasses.field(default_factory=dict)
    u_limits: ULimits | None = None
    reference: Any = None

    def __post_init__(self) -> None:
        check_reference(self.reference, "LQROptions.reference")
        if not (_is_real(self.Ts) and np.isfinite(self.Ts) and self.Ts > 0):
            raise ConfigurationError(f"LQROptions.Ts: expected a sample time > 0 [s], received {self.Ts!r}.")
        for where, weights in (("Q", self.Q), ("quantity_weights", self.quantity_weights)):
            for k, w in weights.items():
                if not (_is_real(w) and np.isfinite(w) and w >= 0):
                    raise ConfigurationError(
                        f"LQROptions.{where}[{k!r}]: expected a finite weight >= 0, received {w!r}."
                    )
        object.__setattr__(self, "Q", MappingProxyType(dict(self.Q)))
        object.__setattr__(self, "quantity_weights", MappingProxyType(dict(self.quantity_weights)))
        if self.R_u is not None:
            r = np.atleast_1d(np.asarray(self.R_u, dtype=float))
            if r.ndim != 1 or np.any(~np.isfinite(r)) or np.any(r <= 0):
                raise ConfigurationError(
                    f"LQROptions.R_u: expected weight(s) > 0 [1/unit(u)^2], received {self.R_u!r}."
                )
            object.__setattr__(self, "R_u", float(r[0]) if r.size == 1 else tuple(r.tolist()))
        object.__setattr__(self, "u_limits", _check_limits(self.u_limits, "LQROptions"))


class LQRController(_Base):
    """Discrete LQR on the plant linearized at the origin: ``u = -K x``.

    The cost is ``sum_k x' Q x + u' R u + q' W q`` with q the linearized quantities
    (``q ~ Cq x + Dq u``), so ``Q_tot = Q + Cq' W Cq``, ``R_tot = R + Dq' W Dq`` and the cross
    term ``N = Cq' W Dq``; K solves the discrete algebraic Riccati equation
    (:func:`scipy.linalg.solve_discrete_are`) for (Ad, Bd) from the exact ZOH discretization.
    The stage cost is applied at the samples (no integration of the cost over the step).

    Parameters
    ----------
    system : FlatSystem
        The controlled system.
    options : LQROptions
        Weights, sample time and optional clipping.
    p : numpy.ndarray, optional
        Parameters of the linearization (default ``system.p_default``).
    maps : FlatnessMaps, optional
        The flatness maps; required with ``options.reference`` (x_ref, u_ref come from them).

    Attributes
    ----------
    K : numpy.ndarray, shape (nu, nx)
        The feedback gain [input unit per state unit].
    Ad, Bd : numpy.ndarray
        The discretized linear model.
    closed_loop_poles : numpy.ndarray
        Eigenvalues of Ad - Bd K (inside the unit circle).
    """

    name = "lqr"

    def __init__(
        self, system: FlatSystem, options: LQROptions, p: np.ndarray | None = None, maps: FlatnessMaps | None = None
    ) -> None:
        super().__init__(system)
        if not isinstance(options, LQROptions):
            raise ConfigurationError(f"LQRController: expected LQROptions, received {type(options).__name__}.")
        self.options = options
        _limit_arrays(options.u_limits, system.nu, "LQROptions")  # checked here, not at the first step
        nx, nu = system.nx, system.nu
        p_vec = system.p_default if p is None else np.asarray(p, dtype=float)
        self.reference: BoundReference | None = None
        x_lin, u_lin = np.zeros(nx), np.zeros(nu)
        if options.reference is not None:
            if maps is None:
                raise ConfigurationError(
                    "LQRController: a reference needs the flatness maps (x_ref, u_ref come from them); pass "
                    "maps=derive_flatness(system)."
                )
            self.reference = options.reference.bind(maps)
            x_lin, u_lin = self.reference.state_input(0.0, p=p_vec)
            if not (np.all(np.isfinite(x_lin)) and np.all(np.isfinite(u_lin))):
                raise ConfigurationError(
                    f"LQRController: the reference's state and input at t = 0 are not finite (x_ref = {x_lin}, "
                    f"u_ref = {u_lin}); choose a reference inside the maps' valid region."
                )
        for k in options.Q:
            if k not in system.state_names:
                raise UnknownOptionError("state in LQROptions.Q", k, system.state_names)
        Q = np.diag([float(options.Q.get(n, 0.0)) for n in system.state_names])
        if options.R_u is None:
            umax = np.array([max(abs(s.range[0]), abs(s.range[1])) for s in system.inputs])
            R = np.diag(1.0 / umax**2)
        else:
            r = np.atleast_1d(np.asarray(options.R_u, dtype=float))
            if r.size not in (1, nu):
                raise DimensionError(f"LQROptions.R_u: expected 1 or {nu} weights, received {r.size}.")
            R = np.diag(np.broadcast_to(r, (nu,)).astype(float))
        N = np.zeros((nx, nu))
        if options.quantity_weights:
            names = system.quantity_names
            for k in options.quantity_weights:
                if k not in names:
                    raise UnknownOptionError("quantity in LQROptions.quantity_weights", k, names)
            idx = [names.index(k) for k in options.quantity_weights]
            qexpr = ca.vertcat(*[system.quantities[i].expression for i in idx])
            lin = ca.Function("qlin", [system.x, system.u, system.d, system.p],
                              [ca.jacobian(qexpr, system.x), ca.jacobian(qexpr, system.u)])
            Cq, Dq = (np.array(m, dtype=float) for m in lin(x_lin, u_lin, np.zeros(system.nd), p_vec))
            W = np.diag(list(options.quantity_weights.values()))
            Q = Q + Cq.T @ W @ Cq
            R = R + Dq.T @ W @ Dq
            N = Cq.T @ W @ Dq
        A, B, _ = linearize(system, p, x_lin, u_lin)
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            raise ConfigurationError(
                f"LQRController: the linearization of {system.name!r} at x = {x_lin}, u = {u_lin} is not finite "
                "(the dynamics are singular there). Give a reference=Setpoint(...) at the operating point."
            )
        Ad, Bd = discretize(A, B, options.Ts)
        try:
            self.K, P = dlqr(Ad, Bd, Q, R, N)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ConfigurationError(
                f"LQRController: the discrete Riccati equation has no stabilizing solution for these weights "
                f"({exc}). Weight every unstable or undamped mode in Q (or quantity_weights)."
            ) from None
        self.Ad, self.Bd, self.P = Ad, Bd, P
        self.closed_loop_poles = np.linalg.eigvals(Ad - Bd @ self.K)
        if np.max(np.abs(self.closed_loop_poles)) >= 1.0:
            raise ConfigurationError(
                f"LQRController: the closed loop is not stable (max |pole| = "
                f"{np.max(np.abs(self.closed_loop_poles)):.6f}); check the weights."
            )
        self._negK = -self.K
        self._ref: HorizonReader | None = None
        if self.reference is not None:
            self._ref = HorizonReader(self.reference, options.Ts, np.zeros(1))
            self._ref_states = ReferenceStates(self.reference.maps, p_vec, "buffer")
            from flatmpc.compiled.fast import FastFunction

            self._ref_u = FastFunction(self.reference.maps.input_map, mode="buffer")
            self._ref_u.arg["p"][:] = p_vec
            self._x_ref = np.zeros((1, nx))
            self._u_ref = self._ref_u.res["u"]
            self._e = np.zeros(nx)
            self._ref_point()

    def _ref_point(self) -> None:
        """x_ref, u_ref at zero disturbance from the reader's z_ref, v_ref into buffers."""
        r = self._ref
        self._ref_states.fill(r.Z, None, self._x_ref)
        self._ref_u.arg["x"][:] = self._x_ref[0]
        self._ref_u.arg["v"][:] = r.V[0]
        self._ref_u()

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """u = -K x, or u_ref - K (x - x_ref) with a reference; shape (nu,) [input units]."""
        if self._ref is None:
            np.dot(self._negK, x, out=self._u)
        else:
            if self._ref.update(t):
                self._ref_point()
            np.subtract(x, self._x_ref[0], out=self._e)
            np.dot(self._negK, self._e, out=self._u)
            self._u += self._u_ref
        self._clip(self.options.u_limits, t)
        return self._u

    def describe(self) -> str:
        """One line: the gain's poles and what is tracked."""
        what = "x = 0" if self.reference is None else f"{self.reference!r} (u = u_ref - K (x - x_ref))"
        pole = float(np.max(np.abs(self.closed_loop_poles)))
        return f"{self.name}: discrete LQR on {self.system.name}, max |pole| {pole:.4f}, tracking {what}"


def make_lqr(system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any) -> LQRController:
    """Registry factory of :class:`LQRController`: Ts and Q from the scenario, then
    ``controller_options["lqr"]``, then ``overrides``."""
    base = {"Ts": scenario.Ts, "Q": dict(scenario.cost.Q), "reference": scenario.reference,
            **_scenario_u_limits(system, scenario, "lqr")}
    opts = options_from(LQROptions, "lqr", base, scenario.controller_options.get("lqr", {}), overrides)
    if opts.reference is not None and maps is None:
        from flatmpc.flatness import derive_flatness

        maps = derive_flatness(system)
    return LQRController(system, opts, maps=maps)
