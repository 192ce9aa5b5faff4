"""The QP data, settings and result shared by every backend adapter.

Call contract
-------------
A convex QP in the form every adapter solves::

    minimize    0.5 x' H x + g' x
    subject to  lb <= x <= ub            (box; entries may be -inf / +inf)
                l  <= A x <= u           (optional general rows; entries may be +-inf)

=========  ===========  ==================================================================
field      shape        meaning
=========  ===========  ==================================================================
H          (n, n)       symmetric positive definite Hessian
g          (n,)         linear term
lb, ub     (n,)         box bounds on x
A          (m, n)       general constraint rows (m may be 0)
l, u       (m,)         bounds of the rows
x          (n,)         primal solution
y          (m,)         multipliers of the rows, ``y = y_upper - y_lower``
z          (n,)         multipliers of the box, ``z = z_upper - z_lower``
=========  ===========  ==================================================================

Sign convention of the multipliers (the one ProxSuite and qpsolvers use): the KKT
stationarity condition reads ``H x + g + A' y + z = 0``; a positive multiplier belongs to an
active upper bound, a negative one to an active lower bound.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError

__all__ = ["QPProblem", "QPResult", "QPSettings", "QPStatus"]


def _vec(a: object, n: int, what: str, fill: float) -> np.ndarray:
    if a is None:
        return np.full(n, fill)
    v = np.array(a, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise DimensionError(f"QPProblem.{what}: expected shape ({n},), received {np.shape(a)}.")
    return v


@dataclass(frozen=True, eq=False)
class QPProblem:
    """A convex QP ``min 0.5 x'Hx + g'x  s.t.  lb <= x <= ub, l <= A x <= u``.

    Parameters
    ----------
    H : array_like, shape (n, n)
        Symmetric positive definite Hessian (symmetrized as ``(H + H')/2``).
    g : array_like, shape (n,)
        Linear term.
    lb, ub : array_like, shape (n,), optional
        Box bounds (default -inf / +inf).
    A : array_like, shape (m, n), optional
        General constraint rows (default: none, m = 0).
    l, u : array_like, shape (m,), optional
        Bounds of the rows (default -inf / +inf).

    Raises
    ------
    DimensionError
        A shape does not match n or m.
    ConfigurationError
        H or g is not finite, or a lower bound exceeds its upper bound.
    """

    H: np.ndarray
    g: np.ndarray
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None
    A: np.ndarray | None = None
    l: np.ndarray | None = None
    u: np.ndarray | None = None

    def __post_init__(self) -> None:
        H = np.array(self.H, dtype=float)
        if H.ndim != 2 or H.shape[0] != H.shape[1] or H.shape[0] == 0:
            raise DimensionError(f"QPProblem.H: expected a square (n, n) array with n >= 1, received {H.shape}.")
        n = H.shape[0]
        if not np.all(np.isfinite(H)):
            raise ConfigurationError("QPProblem.H has non-finite entries; check how the Hessian was built.")
        H = 0.5 * (H + H.T)
        g = _vec(self.g, n, "g", 0.0)
        if not np.all(np.isfinite(g)):
            raise ConfigurationError("QPProblem.g has non-finite entries; check the linear term.")
        lb, ub = _vec(self.lb, n, "lb", -np.inf), _vec(self.ub, n, "ub", np.inf)
        if np.any(lb > ub):
            raise ConfigurationError(f"QPProblem: need lb <= ub, received lb={lb.tolist()}, ub={ub.tolist()}.")
        if self.A is None:
            A = np.zeros((0, n))
        else:
            A = np.array(self.A, dtype=float)
            if A.ndim != 2 or A.shape[1] != n:
                raise DimensionError(f"QPProblem.A: expected shape (m, {n}), received {A.shape}.")
            if not np.all(np.isfinite(A)):
                raise ConfigurationError("QPProblem.A has non-finite entries.")
        m = A.shape[0]
        lo, up = _vec(self.l, m, "l", -np.inf), _vec(self.u, m, "u", np.inf)
        if np.any(lo > up):
            raise ConfigurationError(f"QPProblem: need l <= u, received l={lo.tolist()}, u={up.tolist()}.")
        for k, v in (("H", H), ("g", g), ("lb", lb), ("ub", ub), ("A", A), ("l", lo), ("u", up)):
            v.setflags(write=False)
            object.__setattr__(self, k, v)

    @property
    def n(self) -> int:
        """Number of variables."""
        return self.H.shape[0]

    @property
    def m(self) -> int:
        """Number of general constraint rows."""
        return self.A.shape[0]

    def objective(self, x: np.ndarray) -> float:
        """``0.5 x'Hx + g'x`` at x."""
        return float(0.5 * x @ self.H @ x + self.g @ x)

    def with_data(
        self,
        g: np.ndarray | None = None,
        A: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
    ) -> QPProblem:
        """A copy with some of the per-step data (g, A, l, u) replaced."""
        return QPProblem(
            self.H,
            self.g if g is None else g,
            self.lb,
            self.ub,
            self.A if A is None else A,
            self.l if l is None else l,
            self.u if u is None else u,
        )


class QPStatus(enum.IntEnum):
    """Outcome of one QP solve, mapped from each backend's own codes."""

    SOLVED = 0
    """Converged to the requested tolerances."""
    INACCURATE = 1
    """The backend returned a point it flags as not fully converged (e.g. closest feasible)."""
    MAX_ITER = 2
    """Iteration limit reached."""
    PRIMAL_INFEASIBLE = 3
    """The constraints cannot be satisfied."""
    DUAL_INFEASIBLE = 4
    """The problem is unbounded (H not positive definite on the feasible set)."""
    FAILED = 5
    """Any other failure (numerical error, exception in the backend, non-finite x)."""


@dataclass(frozen=True)
class QPSettings:
    """Backend-independent solver settings (each adapter maps them to its own names).

    Parameters
    ----------
    eps_abs : float
        Absolute tolerance on the primal and dual residuals (ProxSuite ``eps_abs``, OSQP
        ``eps_abs``, DAQP ``primal_tol``; active-set solvers solve exactly up to round-off).
    eps_rel : float
        Relative tolerance on the residuals (ProxSuite/OSQP ``eps_rel``).
    max_iter : int
        Iteration limit.
    warm_start : bool
        Start each solve from the given primal guess (the shifted previous solution in MPC)
        where the backend supports it.
    box_as_rows : bool
        ProxSuite only: pass the box bounds as ``C = I`` rows instead of ProxSuite's native
        box-constraint support. Measured equal within noise in ``benchmarks/bench_mpc_df.py``
        (quarter car: 60 vs 59 us per solve); the native box (False) is the default.
    time_limit : float or None
        The time one solve may take [s] (an MPC's deadline, its sample time), or None. An
        iterative backend (ProxSuite) caps its iterations from it; active-set and direct
        backends finish in a bounded number of steps and ignore it.
    """

    eps_abs: float = 1e-9
    eps_rel: float = 0.0
    max_iter: int = 1000
    warm_start: bool = True
    box_as_rows: bool = False
    time_limit: float | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.eps_abs) and self.eps_abs > 0):
            raise ConfigurationError(f"QPSettings.eps_abs must be finite and > 0, received {self.eps_abs}.")
        if not (np.isfinite(self.eps_rel) and self.eps_rel >= 0):
            raise ConfigurationError(f"QPSettings.eps_rel must be finite and >= 0, received {self.eps_rel}.")
        if int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise ConfigurationError(f"QPSettings.max_iter must be a positive integer, received {self.max_iter}.")
        if self.time_limit is not None and not (np.isfinite(self.time_limit) and self.time_limit > 0):
            raise ConfigurationError(
                f"QPSettings.time_limit must be a finite time > 0 [s] or None, received {self.time_limit!r}."
            )


@dataclass(eq=False, slots=True)
class QPResult:
    """One solve's outcome (a slotted dataclass: built once per solve on the hot path).

    Attributes
    ----------
    x : numpy.ndarray, shape (n,)
        Primal solution (the backend's last iterate when not SOLVED).
    status : QPStatus
        Mapped status.
    iterations : int
        Iterations the backend reports (-1 when it reports none).
    solve_time : float
        Wall time of the backend call(s) of this solve, measured around them [s].
    objective : float
        ``0.5 x'Hx + g'x`` at x as the backend reports it (nan when x is not finite).
    y : numpy.ndarray, shape (m,)
        Multipliers of the general rows (see the module docstring for signs).
    z : numpy.ndarray, shape (n,)
        Multipliers of the box bounds.
    backend_status : str
        The backend's own status code or name, for messages.
    """

    x: np.ndarray
    status: QPStatus
    iterations: int
    solve_time: float
    objective: float
    y: np.ndarray
    z: np.ndarray
    backend_status: str = ""

    @property
    def ok(self) -> bool:
        """True when the status is SOLVED (adapters set FAILED when x is not finite)."""
        return self.status == QPStatus.SOLVED
