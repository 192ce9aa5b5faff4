"""Steps 7-8 of MPC-DF's step with rows in C: actuator rows along a plan, the soft-row QP, the re-linearization.

Call contract
-------------
``CompiledForceQP(alpha, sizes..., qp data..., limits, Dv, fscale, p, relin_tol, settings)``
generates the input map's linearization ``alpha`` (the controller's ``mpcdf_alpha_lin_map(X, V, D,
p) -> U, Jx, Jv``, stages as columns) to C with CasADi's CodeGenerator, compiles it with the
vendored DAQP, ``templates/flatmpc_softqp.c`` and ``templates/flatmpc_force_qp.c`` into one cached
library, and sets the QP up on the controller's constructed data. Per use (the data flow of
:mod:`.rows_qp`, steps 7-8)::

    flag = k.first(x, Xfree, W3, D, Vlin, gs, lstate, ustate, H=None, Astate=None)   # rows along Vlin, one solve
    flag, n = k.relinearize(flag, n_more)            # while the plan moves, at most n_more more solves
                                                    # (none when no actuator row is active and the new
                                                    # rows hold at the solution: its point is known)
    k.x                                             # the QP's solution (NU,), scaled variables

Shapes: x (nx,), Xfree and the prediction x_i = Xfree_i + W3_i V (Np, nx) and (Np, nx, NU), D
(Np, n_dbar) dbar at the stage starts, Vlin and gs (NU,), the state rows' bounds (nr,) and rows
(nr, NU), H (NU, NU). ``penalty(q, h)`` and ``cold()`` as :class:`.rows_qp.CompiledSoftQP`.
DAQP's flags: 1 optimal, 2 optimal with a soft row relaxed, < 0 failure (-200: non-finite x).
"""

from __future__ import annotations

import ctypes
import re

import casadi as ca
import numpy as np

from flatmpc.cgen.cstate import OwnedKernel
from flatmpc.cgen.data import c_buffer as _buf
from flatmpc.cgen.rows_qp import softqp_texts
from flatmpc.cgen.units import template
from flatmpc.errors import ConfigurationError

__all__ = ["CompiledForceQP", "casadi_source", "force_qp_templates", "force_qp_texts"]

_CG = {"casadi_real": "double", "casadi_int": "int", "with_header": False, "with_mem": False}


def _dense(f: ca.Function) -> ca.Function:
    """``f`` with dense outputs (the C reads them at their dense positions; a Jacobian has structural zeros)."""
    if all(f.sparsity_out(i).is_dense() for i in range(f.n_out())):
        return f
    ins = [ca.MX.sym(f.name_in(i), *f.size_in(i)) for i in range(f.n_in())]
    return ca.Function(f.name(), ins, [ca.densify(o) for o in f.call(ins)], f.name_in(), f.name_out())


def casadi_source(named: dict[str, ca.Function]) -> str:
    """The C of several CasADi Functions from one CodeGenerator (their helpers shared, so that they fit one
    translation unit), each renamed to its key, with dense outputs (``double``, ``int``)."""
    cg = ca.CodeGenerator("flatmpc_kernel_cg", _CG)
    for f in named.values():
        cg.add(_dense(f))
    src = cg.dump()
    for new, f in sorted(named.items(), key=lambda kv: -len(kv[1].name())):
        src = re.sub(rf"\b{re.escape(f.name())}(?=\b|_work\b)", new, src)
    return _optimized(src)


_O2_OPEN = ('#if defined(__GNUC__) && !defined(__clang__)\n#pragma GCC push_options\n'
            '#pragma GCC optimize("O2", "tree-loop-vectorize")\n#endif\n'
            '#include <math.h>\n#include <string.h>\n'
            '#if defined(__GNUC__)\n#ifndef GCC_HASCLASSVISIBILITY\n#define GCC_HASCLASSVISIBILITY\n'
            '#define FLATMPC_CG_VISIBILITY\n#endif\n#pragma GCC visibility push(hidden)\n#endif\n')
_O2_CLOSE = ('#if defined(__GNUC__)\n#pragma GCC visibility pop\n#ifdef FLATMPC_CG_VISIBILITY\n'
             '#undef GCC_HASCLASSVISIBILITY\n#undef FLATMPC_CG_VISIBILITY\n#endif\n#endif\n'
             '#if defined(__GNUC__) && !defined(__clang__)\n#pragma GCC pop_options\n#endif\n')


def _optimized(src: str) -> str:
    """The generated C compiled at -O2 under GCC when it is at most
    :data:`~flatmpc.compiled.toolchain.LARGE_SOURCE_BYTES` itself, whatever the flags of the library it is part
    of (a library over that size is built at -O1, the rule's reason being GCC's cost on long generated
    functions, not these short ones); a larger one keeps the library's flags. Its internal helpers
    (``casadi_sq``, ``casadi_copy``, ...) are hidden so that they are inlined (a visible function of a shared
    library is not), the entry points (``CASADI_SYMBOL_EXPORT``) stay visible; the options are the step
    templates' own (their declarations of the entry points match). Measured on highway_bump (quarter car,
    Np 20, gcc 12): the residual along the plan 9.1 -> 7.2 us (the plant's sample), for about 0.5 s more
    compile (CPU) of the step's library."""
    from flatmpc.compiled.toolchain import LARGE_SOURCE_BYTES

    if len(src.encode()) > LARGE_SOURCE_BYTES:
        return src
    return _O2_OPEN + src + _O2_CLOSE


def force_qp_templates() -> list[str]:
    """The soft-row QP (with the vendored DAQP) and the rows' loop, after the generated functions."""
    return [*softqp_texts(), *(template(n) for n in ("flatmpc_force_qp.h", "flatmpc_force_qp.c"))]


def force_qp_texts(alpha: ca.Function) -> list[str]:
    """One translation unit's texts: ``alpha`` generated as ``flatmpc_rows_alpha``, the vendored DAQP,
    the soft-row QP and the rows' loop."""
    return [casadi_source({"flatmpc_rows_alpha": alpha}), *force_qp_templates()]


class CompiledForceQP(OwnedKernel):
    """Steps 7-8 in C (module docstring).

    Parameters
    ----------
    alpha : casadi.Function
        ``(X (nx, Np), V (nu, Np), D (n_dbar, Np), p) -> U (nu, Np), Jx (nu, nx Np), Jv (nu, nu Np)``.
    nx, nu, n_dbar, Np, n_stages : int
        Sizes; ``n_stages`` the stages with actuator rows.
    soft : numpy.ndarray of bool, shape (m,)
        The soft rows of the QP (state rows first, then the actuator rows).
    q, h : numpy.ndarray, shape (n_soft,)
        Their penalty.
    problem : QPProblem-like
        The constructed QP (``H, g, lb, ub, A, l, u``; NU variables, m rows).
    u_min, u_max : numpy.ndarray, shape (nu,)
        The input limits [unit(u)].
    Dv : numpy.ndarray, shape (NU,)
        The decision scaling.
    fscale : numpy.ndarray or None
        Fixed actuator row scales (n_stages nu,), or None: each row's largest entry.
    p : numpy.ndarray
        The model parameters.
    relin_tol, primal_tol : float
        Re-linearization tolerance; DAQP's primal tolerance.
    iter_limit : int
        DAQP's iteration limit.
    library : ctypes.CDLL, optional
        A loaded library that holds these sources already (a larger kernel's); else they are built.
    """

    _FREE = "flatmpc_force_qp_free"

    def __init__(self, alpha: ca.Function, nx: int, nu: int, n_dbar: int, Np: int, n_stages: int, soft: np.ndarray,
                 q: np.ndarray, h: np.ndarray, problem: object, u_min: np.ndarray, u_max: np.ndarray,
                 Dv: np.ndarray, fscale: np.ndarray | None, p: np.ndarray, relin_tol: float, primal_tol: float,
                 iter_limit: int, library: ctypes.CDLL | None = None, x_lo: np.ndarray | None = None,
                 x_hi: np.ndarray | None = None) -> None:
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        lib = library
        if lib is None:
            lib, why = load_library(one_translation_unit(*force_qp_texts(alpha)), "the actuator rows' QP (DAQP)")
            if lib is None:
                raise ConfigurationError(f"CompiledForceQP: {why}")
        NU = Np * nu
        mask = np.asarray(soft, dtype=bool).reshape(-1)
        m = mask.size
        nr = m - n_stages * nu
        self.nx, self.nu, self.nb, self.Np, self.NU, self.nr, self.m = nx, nu, n_dbar, Np, NU, nr, m
        self._soft = np.flatnonzero(mask).astype(np.intc)
        ns = self._soft.size
        vp = ctypes.c_void_p
        P = problem
        keep = [self._soft, _buf(q, ns, "q"), _buf(h, ns, "h"), _buf(P.H, NU * NU, "H"), _buf(P.g, NU, "g"),
                _buf(P.lb, NU, "lb"), _buf(P.ub, NU, "ub"), _buf(P.A, m * NU, "A"), _buf(P.l, m, "l"),
                _buf(P.u, m, "u"), _buf(u_min, nu, "u_min"), _buf(u_max, nu, "u_max"), _buf(Dv, NU, "Dv")]
        fs = None if fscale is None else _buf(fscale, n_stages * nu, "fscale")
        pp = np.ascontiguousarray(np.asarray(p, dtype=float).reshape(-1))
        lib.flatmpc_force_qp_new.restype = ctypes.c_void_p
        k = lib.flatmpc_force_qp_new(nx, nu, n_dbar, pp.size, Np, n_stages, nr, ns,
                                     *(vp(a.ctypes.data) for a in keep), None if fs is None else vp(fs.ctypes.data),
                                     vp(pp.ctypes.data) if pp.size else None, ctypes.c_double(relin_tol),
                                     ctypes.c_double(primal_tol), int(iter_limit))
        if not k:
            raise ConfigurationError("CompiledForceQP: DAQP's setup failed on the constructed QP (H not positive "
                                     "definite?) or memory ran out.")
        self._lib, self._k = lib, vp(k)
        if x_lo is not None and x_hi is not None:  # the maps' box: the input map's linearization clipped to it
            lo, hi = _buf(x_lo, nx, "x_lo"), _buf(x_hi, nx, "x_hi")
            if not lib.flatmpc_force_qp_box(self._k, vp(lo.ctypes.data), vp(hi.ctypes.data)):
                raise ConfigurationError("CompiledForceQP: out of memory.")
        self.x = np.zeros(NU)
        """The QP's solution (NU,), scaled variables, a buffer."""
        self._w3: np.ndarray | None = None  # W3 of the last first(), read in place by the C kernel
        self._solves = ctypes.c_int()

    def first(self, x: np.ndarray, Xfree: np.ndarray, W3: np.ndarray, D: np.ndarray, Vlin: np.ndarray,
              gs: np.ndarray, lstate: np.ndarray, ustate: np.ndarray, H: np.ndarray | None = None,
              Astate: np.ndarray | None = None) -> int:
        """Rows along Vlin and one solve (module docstring); returns DAQP's exit flag."""
        nx, Np, NU, nr = self.nx, self.Np, self.NU, self.nr
        arrs = [_buf(x, nx, "x"), _buf(Xfree, Np * nx, "Xfree"), _buf(W3, Np * nx * NU, "W3"),
                _buf(D, Np * self.nb, "D") if self.nb else np.zeros(1), _buf(Vlin, NU, "Vlin"), _buf(gs, NU, "gs")]
        Hc = None if H is None else _buf(H, NU * NU, "H")
        Ac = None if Astate is None or not nr else _buf(Astate, nr * NU, "Astate")
        lo, hi = (_buf(lstate, nr, "lstate"), _buf(ustate, nr, "ustate")) if nr else (np.zeros(1), np.zeros(1))
        vp = ctypes.c_void_p
        self._w3 = arrs[2]  # the C kernel reads W3 in place until the re-linearization
        return int(self._lib.flatmpc_force_qp_first(
            self._k, *(vp(a.ctypes.data) for a in arrs), None if Hc is None else vp(Hc.ctypes.data),
            None if Ac is None else vp(Ac.ctypes.data), vp(lo.ctypes.data), vp(hi.ctypes.data),
            vp(self.x.ctypes.data)))

    def relinearize(self, flag: int, n_more: int) -> tuple[int, int]:
        """``(last exit flag, solves made)`` of at most ``n_more`` re-linearized solves after ``flag``."""
        f = self._lib.flatmpc_force_qp_relinearize(self._k, int(flag), int(n_more),
                                                   ctypes.c_void_p(self.x.ctypes.data), ctypes.byref(self._solves))
        return int(f), int(self._solves.value)

    def exact_skip(self, on: bool) -> None:
        """``on`` (the default): the re-linearization skips a re-solve whose point is known (no actuator row
        active, the new rows hold at the solution; ``templates/flatmpc_force_qp.h``); off: it re-solves."""
        self._lib.flatmpc_force_qp_exact_skip(self._k, int(bool(on)))

    def unconstrained_first(self, on: bool) -> None:
        """``on``: a solve whose unconstrained minimizer is strictly inside every bound returns it without calling
        DAQP; off (the default of this kernel alone; the step with rows turns it on): DAQP at every solve
        (``templates/flatmpc_force_qp.h``)."""
        self._lib.flatmpc_force_qp_unconstrained_first(self._k, int(bool(on)))

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The QP's current rows ``(A (m, NU), l (m,), u (m,))``, copies (state rows first)."""
        A, lo, hi = np.zeros((self.m, self.NU)), np.zeros(self.m), np.zeros(self.m)
        vp = ctypes.c_void_p
        self._lib.flatmpc_force_qp_rows(self._k, vp(A.ctypes.data), vp(lo.ctypes.data), vp(hi.ctypes.data), None)
        return A, lo, hi

    def penalty(self, q: np.ndarray, h: np.ndarray) -> None:
        """New soft penalty (n_soft,), in effect from the next solve."""
        qq, hh = _buf(q, self._soft.size, "q"), _buf(h, self._soft.size, "h")
        self._lib.flatmpc_force_qp_penalty(self._k, ctypes.c_void_p(qq.ctypes.data), ctypes.c_void_p(hh.ctypes.data))

    def cold(self) -> None:
        """Forget the working set (DAQP set up again on the current data)."""
        self._lib.flatmpc_force_qp_cold(self._k)
