"""Options of MPC-DF: :class:`MPCDFOptions`, :class:`StateConstraint` and their validation.

Call contract
-------------
``MPCDFOptions(Ts=..., Np=..., Q=..., R=..., ...)`` validates every field in its constructor
(types, finiteness, ranges, names of the solver, disturbance model, terminal cost and fast
mode) and raises :class:`~flatmpc.errors.ConfigurationError` (or a subclass) with the expected
and received value; shapes that need the system (Q over the states, one bound per input) are
checked by :meth:`~flatmpc.controllers.mpc_df.ocp.FlatOCP.build`. ``_LIMITED_SOLVER`` and ``_LIMITED_MAX_ITER``
are the backend and iteration cap the factories choose when the scenario has limits.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from flatmpc.compiled.fast import FastMode
from flatmpc.controllers.mpc_df.hold import HOLDS as _HOLDS
from flatmpc.controllers.mpc_df.hold import PredictionHold
from flatmpc.controllers.mpc_df.state_constraint import StateConstraint
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.qp import QPSettings, validate_solver_name
from flatmpc.references.base import check_reference

__all__ = ["DisturbanceModel", "MPCDFOptions", "StateConstraint", "TerminalCost", "WeightSpec"]

_LIMITED_SOLVER = "daqp"
"""QP backend when the scenario has limits (unless chosen): measured on the quarter car's highway_bump
scenario at Np = 20, ProxSuite needs ~450 ms per step on the softened QP (and hits MAX_ITER on
feasible ones), DAQP's active set 1-5 ms."""
_LIMITED_MAX_ITER = 100
"""QP iterations per attempt with limits from the scenario (a feasible step needs 2-20 on the quarter car;
an infeasible or cycling QP then costs about 10 solves instead of hundreds)."""

HoldUpdateAlong = Literal["state", "plan"]
_ALONG = ("state", "plan")
_LIMITED_HOLD_UPDATE_TOL = 0.05
"""hold_update_tol with limits from the scenario and a u-held prediction: on highway_bump (Np = 20) it
re-discretizes on 24 of 200 steps and the soft travel limit then holds (docs/limits.md)."""

DisturbanceModel = Literal["paper", "preview"]
_DIST_MODELS = ("paper", "preview")
TerminalCost = Literal["none", "dare", "bounded_dare", "auto"]
_TERMINAL_COSTS = ("none", "dare", "bounded_dare", "auto")
_FAST_MODES = ("auto", "buffer", "compiled")
Engine = Literal["auto", "c", "python"]
_ENGINES = ("auto", "c", "python")
Linearization = Literal["auto", "state", "plan"]
_LINEARIZATIONS = ("auto", "state", "plan")
StateMapPath = Literal["auto", "linear", "exact"]
_STATE_MAP_PATHS = ("auto", "linear", "exact")

WeightSpec = Mapping[str, float] | np.ndarray | Sequence[Sequence[float]]


def _as_float_tuple(v: float | Sequence[float] | None, what: str = "bound") -> tuple[float, ...] | None:
    if v is None:
        return None
    try:
        return tuple(float(x) for x in np.atleast_1d(np.asarray(v, dtype=float)).reshape(-1))
    except (TypeError, ValueError):
        raise ConfigurationError(
            f"MPCDFOptions.{what}: expected a number or one number per input, received {v!r}."
        ) from None


_INT_OPTIONS = ("Np", "max_iter", "relinearize_iter", "input_hard_stages", "input_limit_stages",
                "linearization_iterations")
_FLOAT_OPTIONS = ("Ts", "eps_abs", "eps_rel", "hessian_update_tol", "relinearize_tol", "linearization_tol")


def _constraints(field: str, seq: Sequence[Any]) -> tuple[StateConstraint, ...]:
    """``seq`` as a tuple of StateConstraint, or ConfigurationError naming the field and the entry's type."""
    out = tuple(seq)
    for c in out:
        if not isinstance(c, StateConstraint):
            raise ConfigurationError(
                f"MPCDFOptions.{field}: expected StateConstraint entries, received {type(c).__name__}. "
                "Wrap each as StateConstraint({'zs': 1, 'zu': -1}, lo, hi)."
            )
    return out


def _check_number(name: str, val: Any, *, integer: bool) -> None:
    """ConfigurationError unless ``val`` is a finite real number (an integer value when ``integer``)."""
    ok = (not isinstance(val, (bool, np.bool_)) and isinstance(val, (int, float, np.integer, np.floating))
          and math.isfinite(val) and (not integer or float(val).is_integer()))
    if not ok:
        kind = "an integer" if integer else "a finite number"
        raise ConfigurationError(f"MPCDFOptions.{name} must be {kind}, received {val!r}. Give a finite "
                                 f"{'integer' if integer else 'number'} (see the MPCDFOptions docstring).")


@dataclass(frozen=True)
class MPCDFOptions:
    """Options of :class:`MPCDFController` (validated here; shapes checked against the system in
    the controller's constructor).

    Parameters
    ----------
    Ts : float
        Control sample time [s].
    Np : int
        Prediction horizon [steps].
    Q : mapping of state name to weight, or array (nx, nx)
        Stage weight on the physical states [1/unit(x)^2]; names not given get 0.
    R : float, sequence of float, or array (nu, nu)
        Weight on v [1/unit(v)^2]; a scalar applies to every v_i.
    v_min, v_max : float or sequence of float
        Bounds on every v_i over the horizon [unit(v)] (may be +-inf).
    terminal : mapping or array (nx, nx), optional
        Extra weight on x(k+Np).
    terminal_cost : {"none", "dare", "bounded_dare", "auto"}
        ``"dare"`` adds the unconstrained infinite-horizon cost-to-go to the terminal weight:
        P from the discrete Riccati equation of (Ad, Bd, S' Q S, R), mapped to x as
        ``S^-T P S^-1`` (S at the origin, or at the reference's state at t = 0, for nonlinear
        maps). With it the unconstrained MPC
        equals the LQR of the stage cost for any Np (standard terminal-cost MPC). ``"none"``
        (the paper's cost) leaves only ``terminal``. ``"bounded_dare"``: the same with the soft
        rows' quadratic penalty (``l2 / width^2`` on each row, as if beyond its limit) in the stage
        cost and R scaled by the smallest power of 10 for which the tail law ``v = -K z`` stays
        inside the v box from a state one limit width beyond each soft row
        (:mod:`flatmpc.controllers.mpc_df.terminal`; the factor in ``terminal_rho``): the cost of a
        plan that winds up the chain against the box. ``"auto"``: ``"bounded_dare"`` where soft
        rows meet a finite v box and the unconstrained horizon law (this cost, this Np) does not
        stabilize the chain (closed-loop spectral radius >= 1), else ``"none"``; the factories
        give ``"auto"`` when the scenario has soft rows and a finite v box (docs/limits.md). The
        choice made is ``MPCDFController.terminal_cost``.
    disturbance_model : {"paper", "preview"}
        Drop Dr from the prediction as the paper does, or predict with the previewed dbar. With a
        reference on a nonlinear state map, ``"paper"`` holds the current dbar over the horizon in the
        cost's prediction and in x_ref = from_flat(z_ref, dbar) alike (offset-free under a constant
        disturbance; :class:`~flatmpc.controllers.mpc_df.references.ReferenceTracker`). The plant's
        samples along the plan (:mod:`~flatmpc.controllers.mpc_df.plan_sample`) move d inside each
        sample: the preview's Hermite polynomial, or under ``"paper"`` the first sample's Taylor
        polynomial of dbar, its end value held after it (docs/limits.md, "A disturbance that moves").
    solver : str
        QP backend (:mod:`flatmpc.qp.factory`): ``"auto"`` (default: :func:`~flatmpc.controllers.
        mpc_df.c_engine.auto_solver`, ``"boxqp"`` for a box-only QP of at most
        :data:`~flatmpc.controllers.mpc_df.c_engine.BOXQP_MAX_NU` variables when a C compiler is
        available, else :data:`flatmpc.qp.factory.DEFAULT_SOLVER`, ``"daqp"``: the fastest that
        pass the KKT check on every recorded box-active QP, ``benchmarks/README.md``), ``"boxqp"``,
        ``"daqp"``, ``"proxsuite"`` (direct), ``"osqp"``, ``"quadprog"``, ``"piqp"``,
        ``"clarabel"``, ``"proxqp"`` (qpsolvers)... The one in use is
        ``MPCDFController.solver_name``.
    eps_abs, eps_rel, max_iter : float, float, int
        Solver tolerances on the scaled QP (:class:`flatmpc.qp.QPSettings`).
    warm_start : bool
        Warm-start each solve (direct backends: from their previous solution; qpsolvers
        backends: from the shifted previous plan).
    box_as_rows : bool
        ProxSuite only: box as ``C = I`` rows (see :class:`flatmpc.qp.QPSettings`).
    state_constraints : sequence of StateConstraint
        Linear constraints on predicted states (package docstring).
    u_min, u_max : float or sequence of float, optional
        Actuator limits [unit(u)], linearized along the previous plan (package docstring).
    scaling : bool
        Scale decision variables and cost (True). False exists to show that the unscaled QP
        fails the KKT check; do not use it for control.
    hessian_update_tol : float
        Nonlinear state maps: rebuild H when ``max|S - S_H| > tol * max|S_H|`` (0: whenever S
        changes).
    fast_mode : {"auto", "buffer", "compiled"}
        Evaluation path of the maps' FastFunctions and of the per-step function.
    quantities : mapping of quantity name to weight
        Diagonal weights W on the system's named quantities [1/unit(q)^2], stage cost
        ``q_k' W q_k`` at k = 0 .. Np-1 (package docstring). Each weighted quantity must be linear
        in (z, v, dbar) (checked at construction, :func:`flat_quantity_matrices`; a nonlinear
        one raises ConfigurationError naming it), and the state map must be linear.
    unconstrained_fast_path : bool
        Linear state map, no rows, ``scaling=True``: skip the QP backend whenever the
        unconstrained minimizer ``-Hs^-1 gs`` lies inside the box (then it is the QP's solution,
        exactly). False always calls the backend.
    profile : bool
        Record the per-step breakdown in :attr:`MPCDFController.timing` (``perf_counter_ns``
        around each part; False leaves ``timing`` at zero and skips the clock reads).
    reference : Reference, optional
        What to track (:mod:`flatmpc.references`: a ``Setpoint`` or a ``FlatTrajectory``), read
        over the whole horizon every step (package docstring, "References"); None (default)
        regulates the flat outputs to the origin.
    soft_constraints : sequence of StateConstraint
        Like ``state_constraints`` but soft: one slack per row and stage with the exact penalty
        ``soft_penalty`` = (l1, l2) on the excess relative to the limit's width [cost units].
    relinearize_iter, relinearize_tol : int, float
        Input-limit rows: at most ``relinearize_iter`` solves per step, re-linearizing along the
        new plan while it moves by more than ``relinearize_tol`` (relative, max-norm).
    input_limit_stages : int or None
        Stages i = 0 .. n-1 whose input limits ``u_min <= u_i <= u_max`` are QP rows; None
        (default): every stage of the horizon, the same constraint set as NMPC's.
    engine : {"auto", "c", "python"}
        Who runs the step. ``"c"``: the whole step (flat coordinates, condensed gradient and, for
        nonlinear state maps, Hessian, the box QP, the input map) is one call of C code generated
        for this controller (:mod:`flatmpc.controllers.mpc_df.c_engine`, the code ``flatmpc
        export`` writes), with ``solver="boxqp"`` and box bounds on v only (references included);
        a configuration it does not support raises ConfigurationError with the reason. ``"auto"``
        (default): the C step where supported and a C compiler is available, else the Python
        step (the reason is kept in ``MPCDFController.engine_reason``). ``"python"``: always the
        Python step (every backend, rows, references).
    prediction_hold : {"v", "u"}
        The input the prediction holds over each sample (:mod:`flatmpc.controllers.mpc_df.hold`).
        ``"v"`` (default, the paper's): the flat chain with v held, exact when the plant's input
        map runs continuously with v held (``input_hold="inner_loop"``). ``"u"``: the plant holds
        u (``input_hold="zoh"``); the chain is discretized with v moving inside the sample as the
        held u makes it (linearized at the operating point), and with the previewed disturbance's
        change over the sample (``"preview"``). The factories (``make_mpc_df``, the registry,
        ``Experiment``) choose the one matching the scenario's ``input_hold``.
    hold_update_tol : float or None
        ``prediction_hold="u"`` only. None (default): the within-sample feedback K is evaluated
        once, at the operating point. A number: at every step K is evaluated anew
        (``hold_update_along``), and when it moved by more than this (relative to the largest
        entry of its column) the chain is re-discretized and the condensed terms and the QP's
        Hessian are rebuilt (:mod:`flatmpc.controllers.mpc_df.prediction`; the C steps with QP rows
        do the same, linear and nonlinear state maps, and the export writes them; the box-QP C step
        does not, so it runs the Python step). For plants whose damping or stiffness varies with the
        state under binding limits (docs/limits.md measures it); a nonlinear state map needs
        ``linearization="plan"`` and ``hold_update_along="plan"``.
    hold_update_along : {"plan", "state"}
        Where ``hold_update_tol`` evaluates K: ``"plan"`` (default), at every stage's state and
        input along the prediction of the shifted previous plan (a chain that varies over the
        horizon), with the plant's own sample integrated there and the model's residual added to
        the prediction (when the disturbance is known over the horizon); ``"state"``, at the
        measured state and the last applied u, one K for the whole horizon (cheaper; less exact
        where the state moves the feedback within the horizon).
    input_hard_stages : int or None
        Of those, the first ones are hard; None (default): all of them, as NMPC's bounds. Later
        stages beyond a given number are soft with the exact penalty (in units of the limit's
        width, one slack each), so that a v box cannot make them infeasible; measured on
        highway_bump at Np = 100 the slacks cost 57 ms per step against 18 ms with hard rows, for
        the same closed loop (the penalty is exact there).
    state_map_path : {"auto", "linear", "exact"}
        How the step sees a linear state map. ``"linear"``: its matrices, precomputed (the linear path:
        one condensed problem, the C step with rows). ``"exact"``: as a nonlinear map, re-linearized along
        the plan with the iterations and the merit of ``linearization`` (slower; every kind of map).
        ``"auto"`` (default): ``"linear"`` for a linear map, offset or not. The linear path's actuator rows
        are exact where the input map is affine, or monotone in one affine combination of (x, v, dbar)
        (:mod:`~flatmpc.controllers.mpc_df.monotone_rows`: two tanks fed by an equal-percentage valve,
        s = 1 + ln(Q / Qmax) / ln(Rv), J equal to NMPC's to 1e-10; 35038 exact); else they are the input map
        linearized along the previous plan, without the exact path's merit. The exact path's law at a
        singular start does not leave it where the linear path's input reach does (a resistor heater,
        P = V^2 / R, from V = 0: at rest exact, at its 340 K setpoint linear, as NMPC). Nonlinear maps
        always run exact.
    linearization : {"auto", "state", "plan"}
        Nonlinear state maps: where the state map is linearized for the prediction
        (:mod:`flatmpc.controllers.mpc_df.iterated`). ``"state"``: once, at the measured state, one S
        for the whole horizon. ``"plan"``: every stage at its own point of the plan, iterated
        (re-linearized along the new plan and re-solved) up to ``linearization_iterations`` times
        while the plan moves by more than ``linearization_tol`` (relative, max-norm).
        ``"auto"`` (default): ``"plan"`` when the QP has rows (limits), else ``"state"`` (the
        one-call compiled step). Linear state maps are exact either way (one solve).
    linearization_iterations : int
        The iteration budget of ``"plan"`` (>= 1; 1 is the real-time iteration). Default 3. With
        ``prediction_hold="u"`` and ``hold_update_tol`` the chain's iterations are followed by as many
        on the plant's own samples (:mod:`flatmpc.controllers.mpc_df.plan_sample`): up to twice
        this many QP solves per step.
    linearization_tol : float
        The convergence test of ``"plan"`` (> 0; the samples' iterations also end where the next one,
        estimated from the last one's contraction, would pass it: ``iterated._next_settles``). Default 1e-3.
    chain_every_step : bool
        With the plant's samples' iterations: False (default) runs the chain's iterations only on a
        step that does not continue a plan the samples' iterations converged to on the step before
        (the first step, after a recovery or a fallback, after iterations that ran out of budget);
        the others start from the shifted previous plan (or the flat LQR law's plan, whichever has
        the lower merit). True runs them on every step (about twice the QP solves; measured on the
        CSTR, the tanh motor, the maglev and the fluid heater at Np = 10 and 20: the same closed-loop
        cost to 1e-5).
    merit_multipliers : bool
        With the plant's samples' iterations: weigh a hard row's excess in their merit by twice the QPs'
        largest hard-row multiplier (the exact penalty at its smallest weight, from no weight until a QP
        has one) instead of ``soft_penalty``. It lets a plan riding a limit, which the QP's rows hold to
        first order and the samples exceed to second, take its steps (the Maratos effect): measured
        against NMPC-IPOPT, a chemostat-like bioreactor's J +13.3 % -> +1.3 %, the CSTR at Np = 20
        +3.0 % -> +0.001 %; but the maglev's coil start at Np = 50 +2.9 % -> +16 % (steps whose samples
        ask beyond the coil's voltage limit, which the plant clips, are taken). Default False.
    """

    Ts: float
    Np: int
    Q: WeightSpec
    R: float | Sequence[float] | np.ndarray
    v_min: float | Sequence[float] = -np.inf
    v_max: float | Sequence[float] = np.inf
    terminal: WeightSpec | None = None
    terminal_cost: TerminalCost = "none"
    disturbance_model: DisturbanceModel = "paper"
    solver: str = "auto"
    eps_abs: float = 1e-9
    eps_rel: float = 0.0
    max_iter: int = 1000
    warm_start: bool = True
    box_as_rows: bool = False
    state_constraints: tuple[StateConstraint, ...] = ()
    u_min: float | Sequence[float] | None = None
    u_max: float | Sequence[float] | None = None
    scaling: bool = True
    hessian_update_tol: float = 0.0
    fast_mode: FastMode = "auto"
    quantities: Mapping[str, float] = dataclasses.field(default_factory=dict)
    unconstrained_fast_path: bool = True
    profile: bool = False
    reference: Any = None
    soft_constraints: tuple[StateConstraint, ...] = ()
    soft_penalty: tuple[float, float] = (1e4, 1e6)
    relinearize_iter: int = 4
    relinearize_tol: float = 1e-3
    input_hard_stages: int | None = None
    input_limit_stages: int | None = None
    engine: Engine = "auto"
    prediction_hold: PredictionHold = "v"
    hold_update_tol: float | None = None
    hold_update_along: HoldUpdateAlong = "plan"
    state_map_path: StateMapPath = "auto"
    linearization: Linearization = "auto"
    linearization_iterations: int = 3
    linearization_tol: float = 1e-3
    chain_every_step: bool = False
    merit_multipliers: bool = False

    def __post_init__(self) -> None:
        check_reference(self.reference, "MPCDFOptions.reference")
        for k in _INT_OPTIONS + _FLOAT_OPTIONS:  # type and finiteness first: NaN/inf/str never reach int()
            if k in ("input_limit_stages", "input_hard_stages") and getattr(self, k) is None:
                continue
            _check_number(k, getattr(self, k), integer=k in _INT_OPTIONS)
        for k in ("relinearize_iter", "input_hard_stages", "input_limit_stages", "linearization_iterations"):
            if getattr(self, k) is not None:
                object.__setattr__(self, k, int(getattr(self, k)))
        for k in ("input_hard_stages", "input_limit_stages"):
            val = getattr(self, k)
            if val is not None and not 1 <= val <= int(self.Np):
                raise ConfigurationError(
                    f"MPCDFOptions.{k} must be an integer in 1..Np = {int(self.Np)} or None (every stage), received "
                    f"{val!r}. Give a stage count within the horizon, or None for all of them."
                )
        ls, hs = self.input_limit_stages, self.input_hard_stages
        if ls is not None and hs is not None and hs > ls:
            raise ConfigurationError(
                f"MPCDFOptions.input_hard_stages ({hs}) exceeds input_limit_stages ({ls}): only stages with limit "
                "rows can be hard. Lower input_hard_stages, or raise input_limit_stages."
            )
        if (ls is not None or hs is not None) and self.u_min is None:
            raise ConfigurationError(
                "MPCDFOptions.input_limit_stages / input_hard_stages apply to input-limit rows, but no u_min/u_max "
                f"is given (received input_limit_stages={ls!r}, input_hard_stages={hs!r}). Give the limits (u_min, "
                "u_max, or Signal/Scenario limits), or leave both None."
            )
        for k in ("soft_constraints", "state_constraints"):
            object.__setattr__(self, k, _constraints(k, getattr(self, k)))
        l1, l2 = (float(v) for v in self.soft_penalty)
        if not (np.isfinite(l1) and np.isfinite(l2) and l1 > 0 and l2 > 0):
            raise ConfigurationError(f"MPCDFOptions.soft_penalty: need finite l1, l2 > 0, received {(l1, l2)}.")
        object.__setattr__(self, "soft_penalty", (l1, l2))
        if self.relinearize_iter < 1:  # an integer by now (_check_number, then int above)
            raise ConfigurationError(
                f"MPCDFOptions.relinearize_iter must be an integer >= 1, received {self.relinearize_iter!r}."
            )
        if not (np.isfinite(self.relinearize_tol) and self.relinearize_tol > 0):
            raise ConfigurationError(f"MPCDFOptions.relinearize_tol must be > 0, received {self.relinearize_tol!r}.")
        if not (isinstance(self.Ts, (int, float)) and np.isfinite(self.Ts) and self.Ts > 0):
            raise ConfigurationError(f"MPCDFOptions.Ts must be a finite sample time > 0 [s], received {self.Ts!r}.")
        if int(self.Np) != self.Np or self.Np < 1:
            raise ConfigurationError(f"MPCDFOptions.Np must be a positive integer, received {self.Np!r}.")
        object.__setattr__(self, "Np", int(self.Np))
        if self.disturbance_model not in _DIST_MODELS:
            raise UnknownOptionError("MPC-DF disturbance_model", str(self.disturbance_model), _DIST_MODELS)
        if self.terminal_cost not in _TERMINAL_COSTS:
            raise UnknownOptionError("MPC-DF terminal_cost", str(self.terminal_cost), _TERMINAL_COSTS)
        if self.fast_mode not in _FAST_MODES:
            raise UnknownOptionError("MPC-DF fast_mode", str(self.fast_mode), _FAST_MODES)
        if self.engine not in _ENGINES:
            raise UnknownOptionError("MPC-DF engine", str(self.engine), _ENGINES)
        if self.prediction_hold not in _HOLDS:
            raise UnknownOptionError("MPC-DF prediction_hold", str(self.prediction_hold), _HOLDS)
        if self.hold_update_tol is not None:
            _check_number("hold_update_tol", self.hold_update_tol, integer=False)
            if self.hold_update_tol < 0:
                raise ConfigurationError(
                    f"MPCDFOptions.hold_update_tol must be >= 0 (relative) or None, received {self.hold_update_tol!r}. "
                    "Give a relative tolerance such as 0.05, or None to keep K at the operating point."
                )
            if self.prediction_hold != "u":
                raise ConfigurationError(
                    f"MPCDFOptions.hold_update_tol={self.hold_update_tol!r} re-discretizes a u-held prediction, but "
                    f"prediction_hold is {self.prediction_hold!r} (the default, the paper's, is 'v'). Set "
                    "prediction_hold='u', or leave hold_update_tol None."
                )
            object.__setattr__(self, "hold_update_tol", float(self.hold_update_tol))
        if self.state_map_path not in _STATE_MAP_PATHS:
            raise UnknownOptionError("MPC-DF state_map_path", str(self.state_map_path), _STATE_MAP_PATHS)
        if self.linearization not in _LINEARIZATIONS:
            raise UnknownOptionError("MPC-DF linearization", str(self.linearization), _LINEARIZATIONS)
        if self.linearization_iterations < 1:
            raise ConfigurationError(
                f"MPCDFOptions.linearization_iterations must be an integer >= 1, received "
                f"{self.linearization_iterations!r}."
            )
        if not self.linearization_tol > 0:
            raise ConfigurationError(
                f"MPCDFOptions.linearization_tol must be > 0, received {self.linearization_tol!r}."
            )
        if self.hold_update_along not in _ALONG:
            raise UnknownOptionError("MPC-DF hold_update_along", str(self.hold_update_along), _ALONG)
        if self.solver != "auto":
            validate_solver_name(self.solver)
        QPSettings(self.eps_abs, self.eps_rel, self.max_iter, self.warm_start, self.box_as_rows)
        if self.box_as_rows and self.solver != "proxsuite":
            raise ConfigurationError(
                f"MPCDFOptions.box_as_rows applies to solver='proxsuite' only, received solver={self.solver!r}. "
                "Leave box_as_rows False."
            )
        vmin, vmax = _as_float_tuple(self.v_min, "v_min"), _as_float_tuple(self.v_max, "v_max")
        object.__setattr__(self, "v_min", vmin)
        object.__setattr__(self, "v_max", vmax)
        if len(vmin) != len(vmax) and 1 not in (len(vmin), len(vmax)):
            raise DimensionError(f"MPCDFOptions: v_min has {len(vmin)} entries, v_max {len(vmax)}; give equal lengths.")
        if np.any(np.asarray(vmin) >= np.asarray(vmax)) or np.any(np.isnan(vmin)) or np.any(np.isnan(vmax)):
            raise ConfigurationError(f"MPCDFOptions: need v_min < v_max, received {vmin} and {vmax}.")
        umin, umax = _as_float_tuple(self.u_min, "u_min"), _as_float_tuple(self.u_max, "u_max")
        object.__setattr__(self, "u_min", umin)
        object.__setattr__(self, "u_max", umax)
        if (umin is None) != (umax is None):
            raise ConfigurationError("MPCDFOptions: give both u_min and u_max (use -inf/inf for a one-sided limit).")
        if umin is not None and np.any(np.asarray(umin) >= np.asarray(umax)):
            raise ConfigurationError(f"MPCDFOptions: need u_min < u_max, received {umin} and {umax}.")
        if not (np.isfinite(self.hessian_update_tol) and self.hessian_update_tol >= 0):
            raise ConfigurationError(
                f"MPCDFOptions.hessian_update_tol must be finite and >= 0, received {self.hessian_update_tol}."
            )
        r = np.asarray(self.R, dtype=float)
        if np.any(~np.isfinite(r)) or (r.ndim < 2 and np.any(r <= 0)):
            raise ConfigurationError(f"MPCDFOptions.R must be finite and > 0, received {self.R!r}.")
        if not isinstance(self.quantities, Mapping):
            raise ConfigurationError(
                f"MPCDFOptions.quantities: expected a mapping quantity name -> weight, received "
                f"{type(self.quantities).__name__}. Give e.g. {{'chassis_acceleration': 1.0}}."
            )
        qw = {}
        for k, w in self.quantities.items():
            if not (isinstance(w, (int, float, np.floating, np.integer)) and np.isfinite(w) and w >= 0):
                raise ConfigurationError(
                    f"MPCDFOptions.quantities: the weight of {k!r} must be finite and >= 0 [1/unit^2], received {w!r}."
                )
            qw[str(k)] = float(w)
        object.__setattr__(self, "quantities", MappingProxyType(qw))
        for k in ("unconstrained_fast_path", "profile", "warm_start", "scaling", "chain_every_step",
                  "merit_multipliers"):
            if not isinstance(getattr(self, k), (bool, np.bool_)):
                raise ConfigurationError(f"MPCDFOptions.{k} must be a bool, received {getattr(self, k)!r}.")

    def qp_settings(self) -> QPSettings:
        """The QP backend settings these options imply; one solve's time limit is the sample time Ts."""
        return QPSettings(self.eps_abs, self.eps_rel, self.max_iter, self.warm_start, self.box_as_rows,
                          time_limit=self.Ts)

