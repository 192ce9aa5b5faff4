"""DAQP's C sources (vendored, ``vendor/daqp/``) as part of a generated translation unit.

Call contract
-------------
``daqp_texts()`` returns the vendored headers, sources and the glue ``flatmpc_daqp.c`` in the
order of one translation unit (headers before their users, for
:func:`flatmpc.compiled.codegen.one_translation_unit`, which drops the local includes). A
generated kernel calls the glue (``flatmpc_daqp.h``)::

    flatmpc_daqp_setup(&s, n, m, ms, H, f, A, bupper, blower, sense, primal_tol, iter_limit)  // once
    flag = flatmpc_daqp_solve(&s, mask, x, lam, &fval, &iter)   // per solve, mask = DAQP_UPDATE_*

the same sequence as the Python wheel's ``daqp.Model`` (``setup`` once, ``update`` of what
changed, ``solve``), which :class:`flatmpc.qp.daqp_direct.DaqpSolver` drives: the working set
of the last solve is kept (warm start). H is n x n, A is (m - ms) x n row-major, bounds
``[x(0:ms); A x]`` in ``blower``/``bupper`` (m), infinities as +-1e30.

``CompiledDaqp(n, m, ms)`` loads the sources alone (one cached library) with numpy buffers for
the data, for tests and measurements of the C solver against the wheel: write ``H``, ``f``,
``A``, ``bupper``, ``blower``, call ``setup()``, then ``solve(mask)`` after changing data.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from flatmpc.errors import ConfigurationError

__all__ = ["DAQP_DIR", "DAQP_UPDATE", "CompiledDaqp", "daqp_texts"]

DAQP_DIR = Path(__file__).with_name("vendor") / "daqp"
"""The vendored DAQP sources (README.md there: version, commit, licence)."""

DAQP_UPDATE = {"Rinv": 1, "M": 2, "v": 4, "d": 8, "sense": 16}
"""DAQP's update mask bits (constants.h): H, A, f, the bounds, the working set."""

_HEADERS = ("types.h", "constants.h", "factorization.h", "auxiliary.h", "daqp.h", "eq_elim.h", "utils.h",
            "daqp_prox.h", "bnb.h", "hierarchical.h", "avi.h", "presolve.h", "api.h", "flatmpc_daqp.h")
_SOURCES = ("api.c", "auxiliary.c", "avi.c", "bnb.c", "daqp.c", "daqp_prox.c", "eq_elim.c", "factorization.c",
            "hierarchical.c", "presolve.c", "utils.c", "flatmpc_daqp.c")


_OBJECTS = {"daqp_1": ("eq_elim.c", "utils.c", "daqp_prox.c", "factorization.c", "flatmpc_daqp.c"),
            "daqp_2": ("api.c", "auxiliary.c", "avi.c", "bnb.c", "daqp.c", "hierarchical.c", "presolve.c")}
"""The sources' separately cached objects (:mod:`flatmpc.compiled.objects`): two, both over
:data:`~flatmpc.compiled.toolchain.LARGE_SOURCE_BYTES` so that both compile at -O1 (the same IEEE
arithmetic: no flag changes a result), compiled beside the library's own units on two cores. Measured
on the shared 2-core AMD EPYC at load 1.4 (gcc 12): eq_elim.c alone (87 kB with the headers, -O2 by its
size) took 1.82 s and its old partner 0.63 s at -O1; together at -O1 1.35 s; the second 0.88 s."""
_OBJECT_OF = {src: name for name, srcs in _OBJECTS.items() for src in srcs}


def daqp_texts() -> list[str]:
    """The vendored headers, then the sources and the glue, as texts (module docstring).

    The headers are marked as :func:`~flatmpc.compiled.objects.object_headers` and each source as
    part of a :func:`~flatmpc.compiled.objects.separate_object` (``daqp_1``, ``daqp_2``): every
    library that holds them links the same cached objects instead of compiling DAQP again (the
    marks are comments: the joined text is the same C program).
    """
    from flatmpc.compiled.objects import object_headers, separate_object

    missing = [n for n in (*_HEADERS, *_SOURCES) if not (DAQP_DIR / n).is_file()]
    if missing:
        raise ConfigurationError(f"flatmpc's vendored DAQP sources are incomplete under {DAQP_DIR}: missing "
                                 f"{missing}. Reinstall flatmpc (the wheel ships them as package data).")
    return [*(object_headers((DAQP_DIR / n).read_text(), "daqp") for n in _HEADERS),
            *(separate_object(_OBJECT_OF[n], (DAQP_DIR / n).read_text(), ("daqp",)) for n in _SOURCES)]


_SIZEOF = "\nunsigned long flatmpc_daqp_sizeof(void) { return (unsigned long)sizeof(flatmpc_daqp_t); }\n"


class CompiledDaqp:
    """The vendored DAQP compiled alone, on numpy buffers (module docstring).

    Parameters
    ----------
    n, m, ms : int
        Variables, constraints (bounds and rows), simple bounds (the first ``ms`` of x).
    primal_tol : float
        DAQP's primal feasibility tolerance (the adapter's ``eps_abs``).
    iter_limit : int
        DAQP's iteration limit.
    """

    def __init__(self, n: int, m: int, ms: int, primal_tol: float = 1e-6, iter_limit: int = 1000) -> None:
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        lib, why = load_library(one_translation_unit(*daqp_texts()) + _SIZEOF, "the vendored DAQP")
        if lib is None:
            raise ConfigurationError(f"CompiledDaqp: {why}")
        lib.flatmpc_daqp_sizeof.restype = ctypes.c_ulong
        self._ws = np.zeros(int(lib.flatmpc_daqp_sizeof()) // 8 + 2)
        self.n, self.m, self.ms = n, m, ms
        self.H = np.zeros((n, n))
        self.f = np.zeros(n)
        self.A = np.zeros((max(m - ms, 1), n))
        self.bupper = np.full(m, 1e30)
        self.blower = np.full(m, -1e30)
        self.sense = np.zeros(m, dtype=np.intc)
        self.x = np.zeros(n)
        self.lam = np.zeros(max(m, 1))
        self._fval = ctypes.c_double()
        self._iter = ctypes.c_int()
        self._lib = lib
        self._tol, self._iters = float(primal_tol), int(iter_limit)
        p = ctypes.c_void_p
        self._p = p(self._ws.ctypes.data)
        self._ptrs = [p(a.ctypes.data) for a in (self.H, self.f, self.A, self.bupper, self.blower, self.sense)]

    def setup(self) -> int:
        """DAQP's setup on the current buffers; returns its flag (< 0: failed, e.g. H not positive definite)."""
        lib = self._lib
        return int(lib.flatmpc_daqp_setup(self._p, self.n, self.m, self.ms, *self._ptrs,
                                          ctypes.c_double(self._tol), self._iters))

    def solve(self, mask: int = 0) -> tuple[int, int]:
        """``(exit flag, iterations)`` of one solve after the data named by ``mask`` changed (x, lam: buffers)."""
        flag = self._lib.flatmpc_daqp_solve(self._p, int(mask), ctypes.c_void_p(self.x.ctypes.data),
                                            ctypes.c_void_p(self.lam.ctypes.data), ctypes.byref(self._fval),
                                            ctypes.byref(self._iter))
        return int(flag), int(self._iter.value)

    def soft_weights(self, rho_l: np.ndarray | None = None, rho_u: np.ndarray | None = None,
                     w_l: np.ndarray | None = None, w_u: np.ndarray | None = None) -> None:
        """DAQP's weights of the soft constraints, one entry per constraint (``daqp.Model.soft_weights``):
        ``rho`` the reciprocal quadratic and ``w`` the linear weight of each side, in the problem's scale;
        None keeps a weight. Call after ``setup`` (which forgets them)."""
        arrays = [None if a is None else np.ascontiguousarray(a, dtype=float).reshape(self.m)
                  for a in (rho_l, rho_u, w_l, w_u)]
        ptrs = [None if a is None else ctypes.c_void_p(a.ctypes.data) for a in arrays]
        if not self._lib.daqp_set_soft_weights(self._p, *ptrs):  # the workspace is the glue struct's first field
            raise ConfigurationError("CompiledDaqp.soft_weights: DAQP was built without individual soft weights "
                                     "(DAQP_SOFT_WEIGHTS) or has no constraints.")

    @property
    def fval(self) -> float:
        """The objective of the last solve."""
        return float(self._fval.value)

    def __del__(self) -> None:
        lib = getattr(self, "_lib", None)
        if lib is not None:
            lib.flatmpc_daqp_free(self._p)
