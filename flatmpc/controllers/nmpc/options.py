"""NMPC options: the frozen :class:`NMPCOptions` dataclass, validated in its constructor.

Call contract: ``NMPCOptions(Q=..., R=..., **fields)`` checks every choice and number and stores
the arrays read-only (Q, R, terminal as given: diagonal or matrix; ``v_bounds``/``u_bounds`` as
(n_pairs, 2) [unit(v)], [unit(u)]); Ts in [s], Np and substeps in steps. Dimensions against the
system are checked by the controller, with :func:`_square` (weights to (n, n)).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal, get_args

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.references.base import check_reference

NMPCSolver = Literal["ipopt", "sqp"]
"""NLP solver: IPOPT (interior point, the reference) or CasADi's sqpmethod."""
NMPCQPSolver = Literal["qrqp", "osqp", "proxqp"]
"""CasADi conic plugin used by ``sqpmethod`` for its QP subproblems."""
Decision = Literal["auto", "v", "u"]
"""NLP decision per step: v (u_k = input_map(x_k, v_k, dbar_k), same OCP, well scaled) or u itself."""
BoundOn = Literal["v", "u", "both"]
"""Where the input bounds act: on v through ``flat_input`` (as MPC-DF), on u directly, or on both."""
SQPHessian = Literal["auto", "exact", "gauss-newton"]
"""The Hessian of sqpmethod's QPs: the Lagrangian's exact one, the cost's Gauss-Newton one (convex), or the first
with the second where it fails."""

_ArrayLike = Any  # numpy-style array-like (float, sequence, ndarray)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _check_choice(kind: str, value: str, literal: Any) -> None:
    valid = get_args(literal)
    if value not in valid:
        raise UnknownOptionError(kind, str(value), valid)


def _bounds_pairs(b: Any, what: str) -> np.ndarray:
    arr = np.asarray(b, dtype=float)
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr.reshape(1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise DimensionError(
            f"NMPCOptions.{what}: expected (low, high) or one (low, high) pair per input, received shape "
            f"{np.shape(b)}. Give e.g. {what}=(-3000.0, 3000.0)."
        )
    if np.any(np.isnan(arr)) or np.any(arr[:, 0] >= arr[:, 1]):
        raise ConfigurationError(
            f"NMPCOptions.{what}: need low < high (no NaN), received {arr.tolist()}. Swap or widen the bounds."
        )
    return _readonly(arr)


@dataclass(frozen=True)
class NMPCOptions:
    """Options of :class:`NMPCController` (validated here; dimensions checked by the controller).

    Parameters
    ----------
    Q : array-like
        State weight [1/unit(x)^2]: (nx, nx) symmetric PSD, or its diagonal (nx,).
    R : array-like
        Weight on the auxiliary input v [1/unit(v)^2]: scalar, (nu,) diagonal or (nu, nu) SPD.
    Ts : float
        Sample time [s] (the step the plant holds u over).
    Np : int
        Prediction horizon [steps].
    substeps : int
        RK4 substeps per step; use the plant's (the simulator's default is 4).
    terminal : array-like or None
        Extra weight P on x_Np (shape as Q); None for none.
    quantity_weights : mapping of quantity name to weight
        Diagonal weights W on the system's named quantities at the nodes (x_k, u_k, d_k),
        k = 0 .. Np-1 [1/unit(q)^2] (package docstring); names are checked by the controller.
    bound_on : {"v", "u", "both"}
        Bounds on v through the nonlinear ``flat_input`` map (MPC-DF's constraint), on u, or on
        both (v bounds and input limits together: the decision's are simple bounds, the other's
        constraints on the quantity computed from the NLP variables).
    v_bounds, u_bounds : (low, high) or sequence of pairs
        Bounds on v [unit(v)] and u [unit(u)] per input; only the ones selected by ``bound_on``
        are used, the other must stay at its default (+-inf), so no bound is silently ignored.
    solver : {"ipopt", "sqp"}
        NLP solver (see the package docstring, :mod:`flatmpc.controllers.nmpc`).
    qpsol : {"qrqp", "osqp", "proxqp"}
        QP solver of the SQP; only with ``solver="sqp"``.
    hessian : {"auto", "exact", "gauss-newton"}
        The SQP's Hessian (``solver="sqp"``). ``"exact"``: the Lagrangian's, with the dynamics' second
        derivatives (Newton's convergence); on a model whose forces are not convex in the state (tanh friction,
        hardening springs, saturating gains) its QPs can be indefinite, which qrqp cannot solve.
        ``"gauss-newton"``: the cost's, each quadratic term ``e' M e`` contributing ``2 J_e' M J_e`` (J_e its
        Jacobian in the decision), the constraints' curvature left out (as acados' SQP-RTI for least-squares
        costs): positive semidefinite, every QP convex, but only linear convergence. ``"auto"`` (default): each
        solve (the real-time iteration, the converging one) with the exact Hessian and, when it fails, again from
        the same guess with Gauss-Newton's. Measured: a linear-motor stage with tanh friction and a saturating
        force fell back on 200 of 200 steps with the exact Hessian ("Non_Regular_Sensitivities"), on 1 with
        "auto", at IPOPT's closed-loop cost; the tanh motor's speed-limit scenario on 10 with "exact" and
        "auto", on 103 with Gauss-Newton alone.
    max_iter : int
        IPOPT iteration limit per solve.
    cold_max_iter : int
        IPOPT iterations a cold start may spend (no plan converged on the previous step: the first
        step, after :meth:`~NMPCController.reset` or a fallback, ``warm_start=False``): a solve that
        stops at ``max_iter`` there continues from its last iterate, ``max_iter`` iterations at a
        time, up to this many in the step. A warm-started step converges in a few iterations; a cold
        one far from the target may need several hundred (measured: 220-950 on a three-wheel robot
        at a 3 rad heading, which fell back on every step with 200 and so never got a plan).
    tol : float
        IPOPT convergence tolerance (``tol``; ``acceptable_tol`` is 1e3 times it).
    max_sqp_iter : int
        SQP iterations per step: 1 is the real-time iteration (no line search), more converges.
    cold_sqp_iter : int
        SQP iterations (with line search) of the converging solve that ``solver="sqp"`` runs when
        ``max_sqp_iter`` iterations cannot be trusted: on a cold start (first step, after
        :meth:`~NMPCController.reset`, ``warm_start=False``), on the step after a fallback, and
        as a retry in the same step when the short solve is rejected. A real-time iteration
        contracts only near a converged plan; from a cold start one Newton step leaves a large
        shooting gap (measured: 2e-2 on a pendulum from rest), so every step fell back.
    sqp_tol : float
        SQP primal and dual infeasibility tolerances (``tol_pr``, ``tol_du``).
    qp_tol : float
        Tolerance handed to the QP solver (qrqp ``constr_viol_tol``/``dual_inf_tol``, OSQP
        ``eps_abs``/``eps_rel``, ProxQP ``eps_abs``).
    preview : bool
        Use the disturbance preview in the prediction (True: the road ahead is known);
        False: Taylor extrapolation of the measured dbar.
    warm_start : bool
        Start each solve from the shifted previous primal and dual solution (False: from the
        measured state held over the horizon and zero input, zero duals).
    feasibility_tol : float
        Largest scaled constraint violation accepted from a not fully converged solve before
        the step falls back to the previous plan.
    rti_feasibility_tol : float
        The same for one real-time iteration (``solver="sqp"``, ``max_sqp_iter=1``): its single
        Newton step leaves a second-order shooting gap that the next steps close.
    decision : {"auto", "v", "u"}
        The input parametrization of the NLP (the OCP is the same): ``"v"`` optimizes v_k and
        applies u_k = input_map(x_k, v_k, dbar_k) held over the step (v bounds become simple
        bounds and the cost's R block is diagonal; the (x, u) form is badly conditioned on the
        quarter car, where v = L^(4) moves by 6e3 per newton of u, and qrqp cycles on it);
        ``"u"`` optimizes u with v = flat_input(x_k, u_k, dbar_k); ``"auto"``: v when the input
        map is explicit (linear/affine kinds), else u; the factories (``make_nmpc_ipopt``, ``_sqp``)
        take u too where the scenario starts on the singular set of the decoupling (a propeller or a
        series motor at rest), where the v form's u_0 = input_map(x_0, v_0) is undefined.
    solver_options : mapping
        Extra options merged into the CasADi plugin options (IPOPT options go under
        ``{"ipopt": {...}}``), for experiments.
    name : str or None
        Controller name (default ``"nmpc-ipopt"`` / ``"nmpc-sqp"``).
    reference : Reference, optional
        What to track (:mod:`flatmpc.references`); the cost then weighs ``x_k - x_ref_k`` and
        ``v_k - v_ref_k`` over the whole horizon and a cold start begins on the reference (package
        docstring, "References"). None (default): the cost weighs x and v themselves (regulation).

    Raises
    ------
    UnknownOptionError
        ``solver``, ``qpsol``, ``hessian`` or ``bound_on`` is not one of the valid choices.
    ConfigurationError
        A number is out of range, or a bound is given for the quantity ``bound_on`` does not
        select.
    """

    Q: _ArrayLike
    R: _ArrayLike
    Ts: float = 0.005
    Np: int = 5
    substeps: int = 4
    terminal: _ArrayLike | None = None
    quantity_weights: Mapping[str, float] = field(default_factory=dict)
    bound_on: BoundOn = "v"
    v_bounds: _ArrayLike = (-math.inf, math.inf)
    u_bounds: _ArrayLike = (-math.inf, math.inf)
    solver: NMPCSolver = "ipopt"
    qpsol: NMPCQPSolver = "qrqp"
    hessian: SQPHessian = "auto"
    max_iter: int = 200
    cold_max_iter: int = 1000
    tol: float = 1e-10
    max_sqp_iter: int = 1
    cold_sqp_iter: int = 100
    sqp_tol: float = 1e-10
    qp_tol: float = 1e-8
    preview: bool = True
    warm_start: bool = True
    feasibility_tol: float = 1e-6
    rti_feasibility_tol: float = 1e-2
    decision: Decision = "auto"
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    name: str | None = None
    reference: Any = None
    soft_limits: tuple[tuple[str, str, int, float, float], ...] = ()
    soft_penalty: tuple[float, float] = (1e4, 1e6)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        check_reference(self.reference, "NMPCOptions.reference")
        _check_choice("NMPC solver", self.solver, NMPCSolver)
        _check_choice("NMPC QP solver (qpsol)", self.qpsol, NMPCQPSolver)
        _check_choice("NMPC SQP hessian", self.hessian, SQPHessian)
        _check_choice("NMPC bound_on", self.bound_on, BoundOn)
        _check_choice("NMPC decision", self.decision, Decision)
        if isinstance(self.Ts, bool) or not (isinstance(self.Ts, (int, float)) and self.Ts > 0
                                             and math.isfinite(self.Ts)):
            raise ConfigurationError(f"NMPCOptions.Ts must be a finite float > 0 [s], received {self.Ts!r}.")
        for k in ("Np", "substeps", "max_iter", "cold_max_iter", "max_sqp_iter", "cold_sqp_iter"):
            val = getattr(self, k)
            if (isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating))
                    or not math.isfinite(val) or int(val) != val or val < 1):
                raise ConfigurationError(f"NMPCOptions.{k} must be a positive integer, received {val!r}.")
            set_(k, int(val))
        for k in ("tol", "sqp_tol", "qp_tol", "feasibility_tol", "rti_feasibility_tol"):
            val = getattr(self, k)
            if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)) or not (
                    val > 0 and math.isfinite(val)):
                raise ConfigurationError(f"NMPCOptions.{k} must be finite and > 0, received {val!r}.")
        if self.solver != "sqp" and self.hessian != "auto":
            raise ConfigurationError(
                f"NMPCOptions.hessian={self.hessian!r} only applies to solver='sqp' (IPOPT uses the exact Hessian), "
                f"received solver={self.solver!r}. Drop hessian or set solver='sqp'."
            )
        if self.solver != "sqp" and self.qpsol != "qrqp":
            raise ConfigurationError(
                f"NMPCOptions.qpsol={self.qpsol!r} only applies to solver='sqp', received solver={self.solver!r}. "
                "Drop qpsol or set solver='sqp'."
            )
        set_("Q", _readonly(np.atleast_1d(np.asarray(self.Q, dtype=float))))
        set_("R", _readonly(np.atleast_1d(np.asarray(self.R, dtype=float))))
        if self.terminal is not None:
            set_("terminal", _readonly(np.atleast_1d(np.asarray(self.terminal, dtype=float))))
        for k in ("Q", "R", "terminal"):
            a = getattr(self, k)
            if a is not None and (a.ndim > 2 or not np.all(np.isfinite(a))):
                raise ConfigurationError(f"NMPCOptions.{k} must be a finite vector or matrix, received {a.tolist()}.")
        set_("v_bounds", _bounds_pairs(self.v_bounds, "v_bounds"))
        set_("u_bounds", _bounds_pairs(self.u_bounds, "u_bounds"))
        unused = {"v": "u_bounds", "u": "v_bounds"}.get(self.bound_on)
        if unused is not None and np.any(np.isfinite(getattr(self, unused))):
            raise ConfigurationError(
                f"NMPCOptions.{unused} is set but bound_on={self.bound_on!r} ignores it. Set bound_on="
                f"{'u' if unused == 'u_bounds' else 'v'!r} or 'both', or leave {unused} at (-inf, inf)."
            )
        qw = dict(self.quantity_weights)
        for k, w in qw.items():
            if not (isinstance(w, (int, float, np.floating, np.integer)) and math.isfinite(w) and w >= 0):
                raise ConfigurationError(
                    f"NMPCOptions.quantity_weights: the weight of {k!r} must be finite and >= 0, received {w!r}."
                )
        set_("quantity_weights", MappingProxyType({k: float(w) for k, w in qw.items()}))
        set_("preview", bool(self.preview))
        set_("warm_start", bool(self.warm_start))
        set_("solver_options", MappingProxyType(dict(self.solver_options)))
        if self.name is None:
            set_("name", f"nmpc-{self.solver}")


def _square(a: np.ndarray, n: int, what: str, *, scalar_ok: bool = False) -> np.ndarray:
    """A (n, n) weight from a scalar, a diagonal or a matrix; checks symmetry and PSD."""
    if a.ndim == 1 and (a.size == n or (scalar_ok and a.size == 1)):
        m = np.diag(np.broadcast_to(a, (n,)).astype(float))
    elif a.shape == (n, n):
        m = np.array(a, dtype=float)
    else:
        raise DimensionError(
            f"NMPCOptions.{what}: expected shape ({n},) or ({n}, {n}){' or a scalar' if scalar_ok else ''}, "
            f"received {a.shape}. Give the diagonal or the full matrix."
        )
    if not np.allclose(m, m.T, rtol=1e-12, atol=0.0):
        raise ConfigurationError(f"NMPCOptions.{what} must be symmetric. Symmetrize it: (W + W.T) / 2.")
    if np.min(np.linalg.eigvalsh(m)) < -1e-12 * max(1.0, float(np.max(np.abs(m)))):
        raise ConfigurationError(f"NMPCOptions.{what} must be positive semidefinite. Check the weights' signs.")
    return m

