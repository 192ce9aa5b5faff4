"""The adapter interface every QP backend implements.

Call contract
-------------
An adapter is built once from a :class:`~flatmpc.qp.problem.QPProblem` (H and the box are
fixed for its lifetime) and :class:`~flatmpc.qp.problem.QPSettings`; per solve only the
per-step data change::

    solver = make_qp_solver("proxsuite", problem, settings)
    result = solver.solve(g)                          # new linear term
    result = solver.solve(g, x0=x_guess)              # explicit primal guess (accepts_x0 only)
    result = solver.solve(g, A=A_k, l=l_k, u=u_k)     # rows that change per step (same m)
    result = solver.solve(g, H=H_k)                   # a new Hessian (relinearized MPC only)

``g`` (n,), ``H`` (n, n), ``A`` (m, n), ``l``/``u`` (m,) replace the stored data and stay in force for later
solves; arrays are read, never kept (the adapter copies into its own buffers where it needs
to). ``x0`` is a primal guess used when ``settings.warm_start`` is set; only adapters with
``accepts_x0`` take one (the direct adapters warm-start from their own previous solve and
raise ConfigurationError when given x0). Shapes are not re-validated on the hot path beyond what is cheap.

Failures
--------
``solve`` never lets a backend failure escape as an exception and never reports a non-finite
point as solved: every subclass's ``solve`` is wrapped (:meth:`QPSolver.__init_subclass__`) so
that an exception raised inside the backend (anything but a flatmpc error, which is a caller
mistake such as a wrong shape) returns ``QPResult(status=FAILED, backend_status="exception:
<type>: <message>")`` with a nan ``x``, and a ``SOLVED`` result whose ``x`` or objective is not
finite becomes ``FAILED`` with ``backend_status="non-finite solution (<backend status>)"``. The
controller then takes its logged fallback. KeyboardInterrupt and SystemExit pass through.
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable
from typing import ClassVar

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, FlatMPCError, reraise_interrupt
from flatmpc.qp.problem import QPProblem, QPResult, QPSettings, QPStatus

__all__ = ["QPSolver"]


class QPSolver(abc.ABC):
    """Base class of the backend adapters (see the module docstring).

    Attributes
    ----------
    name : str
        The factory name of this backend (``"proxsuite"``, ``"daqp"``, ``"osqp"``, ...).
    path : str
        ``"direct"`` (the backend's own API) or ``"qpsolvers"``.
    accepts_x0 : bool
        Whether ``solve`` takes an explicit primal guess.
    settings : QPSettings
        The settings it was built with.
    """

    path: ClassVar[str] = "direct"
    accepts_x0: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: object) -> None:
        """Wrap the subclass's own ``solve`` in the failure guard (module docstring, Failures)."""
        super().__init_subclass__(**kwargs)
        raw = cls.__dict__.get("solve")
        if raw is not None and not getattr(raw, "_flatmpc_guarded", False):
            cls.solve = _guarded(raw)  # type: ignore[method-assign]

    def _failed(self, why: str) -> QPResult:
        """The FAILED result for a solve that raised inside the backend."""
        return QPResult(np.full(self.n, np.nan), QPStatus.FAILED, -1, 0.0, float("nan"), np.zeros(self.m),
                        np.zeros(self.n), why)

    def __init__(self, problem: QPProblem, settings: QPSettings | None = None) -> None:
        self.settings = settings if settings is not None else QPSettings()
        self._H = np.array(problem.H)
        self._lb, self._ub = np.array(problem.lb), np.array(problem.ub)
        self._g = np.array(problem.g)
        self._A = np.array(problem.A)
        self._l, self._u = np.array(problem.l), np.array(problem.u)
        self.n, self.m = problem.n, problem.m

    def _store(
        self,
        g: np.ndarray | None,
        A: np.ndarray | None,
        l: np.ndarray | None,
        u: np.ndarray | None,
        H: np.ndarray | None = None,
    ) -> None:
        """Copy the per-step data into the adapter's buffers (cheap shape checks)."""
        if H is not None:
            if H.shape != (self.n, self.n):
                raise DimensionError(f"{self.name}.solve: H must have shape ({self.n}, {self.n}), received {H.shape}.")
            self._H[:] = H
        if g is not None:
            if g.shape != (self.n,):
                raise DimensionError(f"{self.name}.solve: g must have shape ({self.n},), received {g.shape}.")
            self._g[:] = g
        if A is not None:
            if A.shape != (self.m, self.n):
                raise DimensionError(f"{self.name}.solve: A must have shape ({self.m}, {self.n}), received {A.shape}.")
            self._A[:] = A
        if l is not None:
            self._l[:] = l
        if u is not None:
            self._u[:] = u

    @property
    @abc.abstractmethod
    def name(self) -> str:
        """Factory name of the backend."""

    @abc.abstractmethod
    def solve(
        self,
        g: np.ndarray | None = None,
        *,
        x0: np.ndarray | None = None,
        A: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
        H: np.ndarray | None = None,
    ) -> QPResult:
        """Solve with the current data after replacing the given parts (module docstring)."""

    @abc.abstractmethod
    def reset_warm_start(self) -> None:
        """Forget everything carried from one solve to the next (warm start, active set).

        After it the next ``solve`` behaves as the first one after construction, so a reset
        controller reproduces a freshly built one (to the backend's determinism).
        """

    def current_problem(self) -> QPProblem:
        """The QP as it stands now (H, box and the last per-step data), for checks such as KKT."""
        return QPProblem(self._H, self._g, self._lb, self._ub, self._A, self._l, self._u)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, n={self.n}, m={self.m}, path={self.path!r})"


def _guarded(raw: Callable[..., QPResult]) -> Callable[..., QPResult]:
    """``raw`` (an adapter's solve) with backend exceptions and non-finite SOLVED results turned
    into FAILED results (module docstring, Failures), and an ``x0`` refused by adapters without
    ``accepts_x0`` (ConfigurationError); one Python frame and one finiteness sum."""
    solved = QPStatus.SOLVED

    @functools.wraps(raw)
    def solve(self: QPSolver, *args: object, **kwargs: object) -> QPResult:
        if kwargs.get("x0") is not None and not self.accepts_x0:
            raise ConfigurationError(
                f"{type(self).__name__}.solve: {self.name} takes no primal guess (it warm-starts from its own "
                "previous solve: solution or active set). Call solve without x0."
            )
        try:
            res = raw(self, *args, **kwargs)
        except FlatMPCError:
            raise
        except Exception as exc:  # a failure inside the backend: the controller falls back
            reraise_interrupt(exc)
            return self._failed(f"exception: {type(exc).__name__}: {str(exc)[:300]}")
        if res.status == solved:
            s = sum(res.x.tolist()) + res.objective
            if s - s != 0.0:  # nan or inf in x or in the objective
                res.backend_status = f"non-finite solution ({res.backend_status})"
                res.status = QPStatus.FAILED
        return res

    solve._flatmpc_guarded = True  # type: ignore[attr-defined]
    return solve
