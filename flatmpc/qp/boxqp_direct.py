"""flatmpc's own dense primal active-set box-QP solver (the exported controller's C) through ctypes.

Call sequence::

    first use per process:  the C of flatmpc/cgen/templates (flatmpc_config.h, flatmpc_boxqp.h,
                            flatmpc_boxqp.c, inlined into one source) plus a small binding function is
                            compiled once per machine into flatmpc's compile cache and loaded
                            once per process (:func:`flatmpc.compiled.codegen.load_library`)
    constructor:            H copied into a Fortran-ordered buffer (the C reads column-major n*n),
                            the work arrays allocated, the call bound as a functools.partial over
                            preconverted ``c_void_p`` / ``c_int`` / ``c_double`` arguments
    per solve:              g copied into the adapter's buffer, one C call
                            ``flatmpc_boxqp_direct(n, H, g, lb, ub, x, max_iter, tol, work, &it, z, &obj)``

``flatmpc_boxqp_direct`` (the binding, defined here, not in the templates) calls
``flatmpc_boxqp_solve`` and then forms, in the same pass over H, the box multipliers
``z_i = -(H x + g)_i`` on the coordinates the solver left at a bound (0 on free ones: the
convention of :mod:`flatmpc.qp.problem`, ``H x + g + z = 0``, positive at an upper bound) and the
objective ``0.5 x'Hx + g'x``: n^2 flops, as much as one gradient of the solver.

Only box QPs (``problem.m == 0``); rows raise ConfigurationError (use ``solver="daqp"``). The
solver warm-starts from its own previous solution (the C clips its start point to the box and
fixes the clipped coordinates), so ``accepts_x0`` is False; with ``settings.warm_start = False``
every solve starts from 0, and :meth:`BoxQPSolver.reset_warm_start` restores that constructed
state. Infinite bounds are passed as they are (the C handles +-inf).

Tolerance: the C's multiplier tolerance is ``FLATMPC_QP_TOL = 1e-12`` (flatmpc_config.h), the
value the exported controller uses, so this backend takes the same active-set decisions as the
exported C on the same (scaled) QP. ``QPSettings.eps_abs`` is not used: it is an absolute residual
tolerance for iterative solvers (default 1e-9), whereas this method is exact up to round-off once
the active set is right and its tolerance only decides when a multiplier counts as negative; a
1e-9 there would accept wrong active sets on QPs whose gradients are that small.
``settings.max_iter`` -> ``max_iter`` (Newton steps); ``eps_rel`` and ``box_as_rows`` do not apply
and must be left at their defaults.

Statuses: ``FLATMPC_BOXQP_SOLVED`` -> SOLVED, ``MAX_ITER`` -> MAX_ITER, ``NOT_CONVEX`` (a free
block of H is not positive definite; with a finite box the QP is then bounded but not convex, so
DUAL_INFEASIBLE would claim too much) -> FAILED, ``NONFINITE`` (non-finite g) -> FAILED. A
non-finite x or objective reported as SOLVED becomes FAILED in the base class's guard.

Hot path (only g changes, warm start on): one g copy, the C call between two ``perf_counter``
reads, copies of x and z and the result; no numpy reductions.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.resources
import time

import numpy as np

from flatmpc.compiled import codegen
from flatmpc.errors import ConfigurationError, DimensionError, SolverUnavailableError
from flatmpc.qp.base import QPSolver
from flatmpc.qp.problem import QPProblem, QPResult, QPSettings, QPStatus

__all__ = ["QP_TOL", "BoxQPSolver", "boxqp_source"]

_perf = time.perf_counter

QP_TOL = 1e-12
"""Multiplier tolerance passed to the C (``FLATMPC_QP_TOL`` of flatmpc_config.h in double)."""

_STATUS = {0: QPStatus.SOLVED, 1: QPStatus.MAX_ITER, 2: QPStatus.FAILED, 3: QPStatus.FAILED}
_NAMES = {0: "boxqp SOLVED", 1: "boxqp MAX_ITER", 2: "boxqp NOT_CONVEX", 3: "boxqp NONFINITE"}
_TEMPLATE_FILES = ("flatmpc_config.h", "flatmpc_boxqp.h", "flatmpc_boxqp.c")

_BINDING = r"""
/* ---- flatmpc.qp.boxqp_direct binding ---- */
typedef char flatmpc_boxqp_direct_needs_double[sizeof(flatmpc_real) == sizeof(double) ? 1 : -1];
/* flatmpc_boxqp_solve, then z_i = -(H x + g)_i on the coordinates left at a bound (0 on free
 * ones) and *obj = 0.5 x'Hx + g'x; z = 0 and *obj = NAN when the data are not finite. */
int flatmpc_boxqp_direct(int n, const flatmpc_real* H, const flatmpc_real* g, const flatmpc_real* lb,
                         const flatmpc_real* ub, flatmpc_real* x, int max_iter, flatmpc_real tol,
                         const flatmpc_boxqp_work* w, int* iterations, flatmpc_real* z, flatmpc_real* obj) {
  int i, j;
  flatmpc_real f = 0;
  int rc = flatmpc_boxqp_solve(n, H, g, lb, ub, x, max_iter, tol, w, iterations);
  if (rc == FLATMPC_BOXQP_NONFINITE) {
    for (i = 0; i < n; ++i) z[i] = 0;
    *obj = NAN;
    return rc;
  }
  for (i = 0; i < n; ++i) {
    flatmpc_real s = g[i];
    for (j = 0; j < n; ++j) s += H[i + j * n] * x[j];
    z[i] = w->fixed[i] ? -s : 0;
    f += x[i] * (0.5 * (s - g[i]) + g[i]);
  }
  *obj = f;
  return rc;
}
"""


class _Work(ctypes.Structure):
    """``flatmpc_boxqp_work`` of flatmpc_boxqp.h (five pointers)."""

    _fields_ = [(k, ctypes.c_void_p) for k in ("L", "grad", "step", "free_idx", "fixed")]


def boxqp_source() -> str:
    """The one C source compiled for this backend: the three template files as one translation
    unit (:func:`flatmpc.compiled.codegen.one_translation_unit`), plus the binding."""
    root = importlib.resources.files("flatmpc") / "cgen" / "templates"
    return codegen.one_translation_unit(*((root / name).read_text() for name in _TEMPLATE_FILES)) + "\n" + _BINDING


def _unavailable(reason: str, fix: str) -> SolverUnavailableError:
    from flatmpc.qp.factory import solver_names  # the factory imports this module

    return SolverUnavailableError(
        "QP solver",
        "boxqp",
        [s for s in solver_names() if s != "boxqp"],
        hint=f"The boxqp backend compiles its C solver once per machine and cannot: {reason}. {fix}".rstrip(),
    )


_FIX = "Install gcc (or clang) or set CC to a C compiler (and FLATMPC_CACHE_DIR to a writable folder if the " \
       "cache is the problem); or use solver='daqp'."


def _library() -> ctypes.CDLL:
    """The loaded solver library, built into the compile cache on first use on this machine
    (:func:`flatmpc.compiled.codegen.load_library`: loaded once per process).

    Raises
    ------
    SolverUnavailableError
        No C compiler, or the build or the load failed (the message has the reason and the fix).
    """
    lib, why = codegen.load_library(boxqp_source(), "the boxqp C solver")
    if lib is None:
        raise _unavailable(str(why), _FIX)
    return lib


def _ptr(a: np.ndarray) -> ctypes.c_void_p:
    return ctypes.c_void_p(a.ctypes.data)


class BoxQPSolver(QPSolver):
    """flatmpc's box-QP solver, direct (see the module docstring).

    Parameters
    ----------
    problem : QPProblem
        A box QP (``m == 0``); H and the box are fixed, g may change per solve (H too, through
        ``solve(g, H=H_k)``).
    settings : QPSettings, optional
        ``max_iter`` -> the C's ``max_iter`` (Newton steps); ``warm_start`` starts each solve from
        the previous solution (else from 0). ``eps_abs`` is not used (module docstring,
        Tolerance); ``eps_rel`` and ``box_as_rows`` must be left at their defaults.

    Raises
    ------
    ConfigurationError
        The problem has general rows, or eps_rel / box_as_rows are set.
    SolverUnavailableError
        The C solver cannot be compiled or loaded (no compiler, failed build).
    """

    def __init__(self, problem: QPProblem, settings: QPSettings | None = None) -> None:
        super().__init__(problem, settings)
        if self.m > 0:
            raise ConfigurationError(
                f"BoxQPSolver: general constraint rows are not supported (expected m = 0, received m = {self.m}); "
                "boxqp solves box-constrained QPs only. Use solver=\"daqp\" for QPs with rows."
            )
        s = self.settings
        if s.eps_rel != QPSettings.eps_rel or s.box_as_rows != QPSettings.box_as_rows:
            raise ConfigurationError(
                "BoxQPSolver: eps_rel and box_as_rows have no meaning for boxqp (an active-set method on the box); "
                f"received eps_rel={s.eps_rel}, box_as_rows={s.box_as_rows}. Leave them at their defaults."
            )
        lib = _library()
        n = self.n
        self._H = np.asfortranarray(self._H)  # the C reads H column-major; _store writes into it
        self._x = np.zeros(n)
        self._zb = np.zeros(n)
        self._L = np.zeros(n * n)
        self._grad = np.zeros(n)
        self._step = np.zeros(n)
        self._free = np.zeros(n, dtype=np.intc)
        self._fixed = np.zeros(n, dtype=np.int8)
        self._work = _Work(*(a.ctypes.data for a in (self._L, self._grad, self._step, self._free, self._fixed)))
        self._it = ctypes.c_int(0)
        self._obj = ctypes.c_double(0.0)
        self._call = functools.partial(
            lib.flatmpc_boxqp_direct,
            ctypes.c_int(n), _ptr(self._H), _ptr(self._g), _ptr(self._lb), _ptr(self._ub), _ptr(self._x),
            ctypes.c_int(int(s.max_iter)), ctypes.c_double(QP_TOL), ctypes.c_void_p(ctypes.addressof(self._work)),
            ctypes.byref(self._it), _ptr(self._zb), ctypes.byref(self._obj),
        )
        self._keep = lib  # the partial holds the function; keep the library handle alive with it
        self._warm = bool(s.warm_start)
        self._gshape = (n,)
        self._y_empty = np.zeros(0)

    def reset_warm_start(self) -> None:
        """Back to the constructed state: start point 0 and cleared work arrays."""
        for a in (self._x, self._zb, self._L, self._grad, self._step, self._free, self._fixed):
            a.fill(0)

    @property
    def name(self) -> str:
        """``"boxqp"``."""
        return "boxqp"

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
        """One C call with the current data after replacing the given parts (module docstring)."""
        if g is not None and A is None and l is None and u is None and H is None and self._warm:
            # the MPC hot path: only the linear term changes
            if g.shape != self._gshape:
                raise DimensionError(f"boxqp.solve: g must have shape ({self.n},), received {g.shape}.")
            self._g[:] = g
        else:
            if (A is not None and A.shape[0]) or (l is not None and l.size) or (u is not None and u.size):
                raise ConfigurationError(
                    "BoxQPSolver.solve: general constraint rows are not supported (boxqp solves box QPs only). "
                    "Use solver=\"daqp\" for QPs with rows."
                )
            self._store(g, A, l, u, H)
            if not self._warm:
                self._x.fill(0.0)
        t0 = _perf()
        rc = self._call()
        elapsed = _perf() - t0
        return QPResult(self._x.copy(), _STATUS.get(rc, QPStatus.FAILED), self._it.value, elapsed,
                        self._obj.value, self._y_empty, self._zb.copy(), _NAMES.get(rc, str(rc)))
