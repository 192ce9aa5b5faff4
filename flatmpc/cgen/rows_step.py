"""MPC-DF's step with QP rows for a linear state map as one generated C library (steps 1-3, 5-9 of :mod:`.rows_qp`).

Call contract
-------------
``k = CompiledRowsStep(functions, nx, nu, n_dbar, n_p, Np, nc, n_stages, n_more, tol, has_drift, p,
force=dict(...), residual=dict(...))`` generates the four CasADi Functions of the step with one
CodeGenerator (``functions``: ``holdjac`` the feedback's Jacobians along the plan ``(X, V, D, p) ->
U, Jx, Jd``, ``umap`` the input map with the decoupling check's screen ``(x, v, dbar, p) -> u,
screen``, ``alpha`` the input map's linearization ``(X, V, D, p) -> U, Jx, Jv``, ``sample`` the
plant's sample along the plan), compiles
them with the vendored DAQP and ``templates/flatmpc_{softqp,force_qp,residual,rows_step}.c`` into one
cached library and builds its objects (``force``: the keyword arguments of
:class:`.force_qp.CompiledForceQP` after ``alpha``; ``residual``: those of
:class:`.residual.CompiledResidual` after ``sample``). Its data are :attr:`fields`, writable numpy
views of the C state by name (:data:`FIELDS`; row-major, shapes in ``templates/flatmpc_rows_step.c``).
Per step::

    k.fields["x"][:] = x; k.fields["dbar"][:] = dbar; k.fields["dpred"][:] = preview
    code = k.begin()              # 0 continue, 1 the feedback moved: fields K, Jx, Jd hold it
    # (code 1: the caller re-discretizes, re-condenses and writes the new prediction's fields)
    flag, solves = k.finish(accepted)   # DAQP's last flag (1, 2 solved; -500 non-finite data), QP solves
    k.fields["u"], k.fields["plan"]     # the input and the plan (on a solved QP)
"""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np

from flatmpc.cgen.force_qp import CompiledForceQP, casadi_source, force_qp_templates
from flatmpc.cgen.residual import CompiledResidual, residual_templates
from flatmpc.errors import ConfigurationError

__all__ = ["FIELDS", "CompiledRowsStep"]

FIELDS = ("M", "N", "z0", "S", "Dr", "Phi", "Psi", "Pd", "Fs", "Gs", "Gds", "g0s", "Gr", "W3", "Kz", "Kd", "a", "lo",
          "hi", "rs", "Astate", "Ad", "Bd", "E1", "E2", "holdK", "Hs", "plan", "Zr", "g_res", "K", "Jx", "Jd", "u",
          "x", "dbar", "dpred", "flags", "x_qp", "gs", "z", "Dv", "screen", "u_lo", "u_hi", "u_ok", "prof")
"""The C state's fields in the order of ``flatmpc_rows_step.c``'s enum (``flags``: have_plan, Zr_valid,
H_pending; ``u_ok``: 1 when u is finite and within ``u_lo .. u_hi``; ``prof``: the last step's wall
time [s] of the feedback along the plan (begin up to the move test), the residual, gs and the rows'
inputs, the first rows + QP, the re-linearizations, the plan and u)."""

NEED_HOLD = 1
"""``begin``'s code when the feedback along the plan moved by more than the tolerance."""
NONFINITE = -500
"""``finish``'s flag for non-finite flat coordinates or QP data (no QP solved)."""


class CompiledRowsStep:
    """The step's C library and its state (module docstring)."""

    def __init__(self, functions: dict[str, ca.Function], nx: int, nu: int, n_dbar: int, n_p: int, Np: int,
                 nc: int, n_stages: int, n_more: int, tol: float, has_drift: bool, p: np.ndarray,
                 force: dict, residual: dict) -> None:
        from flatmpc.cgen.render import TEMPLATES
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        src = casadi_source({"flatmpc_step_holdjac": functions["holdjac"], "flatmpc_step_umap": functions["umap"],
                             "flatmpc_rows_alpha": functions["alpha"], "flatmpc_res_sample": functions["sample"]})
        texts = [src, *force_qp_templates(), *residual_templates(),
                 *((TEMPLATES / n).read_text() for n in ("flatmpc_rows_step.h", "flatmpc_rows_step.c"))]
        lib, why = load_library(one_translation_unit(*texts), "the MPC-DF step with rows")
        if lib is None:
            raise ConfigurationError(f"CompiledRowsStep: {why}")
        fq = CompiledForceQP(functions["alpha"], library=lib, **force)
        rs = CompiledResidual(functions["sample"], library=lib, **residual)
        pp = np.ascontiguousarray(np.asarray(p, dtype=float).reshape(-1))
        self._p = pp if pp.size else np.zeros(1)
        lib.flatmpc_rows_step_new.restype = ctypes.c_void_p
        k = lib.flatmpc_rows_step_new(nx, nu, n_dbar, pp.size, Np, nc, n_stages, int(n_more), ctypes.c_double(tol),
                                      int(bool(has_drift)), fq.release(), rs.release(),
                                      ctypes.c_void_p(self._p.ctypes.data))
        if not k:
            raise ConfigurationError("CompiledRowsStep: out of memory.")
        self._lib, self._k = lib, ctypes.c_void_p(k)
        self.library = str(lib._name)
        """The shared library's path (in the compiled cache)."""
        lib.flatmpc_rows_step_field.restype = ctypes.c_void_p
        self.fields: dict[str, np.ndarray] = {}
        """Writable views of the C state by name (:data:`FIELDS`)."""
        n = ctypes.c_int()
        for i, name in enumerate(FIELDS):
            addr = lib.flatmpc_rows_step_field(self._k, i, ctypes.byref(n))
            self.fields[name] = np.frombuffer((ctypes.c_double * max(n.value, 1)).from_address(addr))[: n.value]
        self._solves = ctypes.c_int()
        self._m, self._NU, self._n_force = Np * nc + n_stages * nu, Np * nu, n_stages * nu

    def begin(self) -> int:
        """Steps 1-3 (module docstring): 0, or :data:`NEED_HOLD` when the feedback along the plan moved."""
        return int(self._lib.flatmpc_rows_step_begin(self._k))

    def finish(self, accepted: bool) -> tuple[int, int]:
        """``(DAQP's last flag, QP solves)`` of the rest of the step (module docstring)."""
        f = self._lib.flatmpc_rows_step_finish(self._k, int(bool(accepted)), ctypes.byref(self._solves))
        return int(f), int(self._solves.value)

    def cold(self) -> None:
        """Forget the QP's working set (a cold start at the next solve)."""
        self._lib.flatmpc_rows_step_cold(self._k)

    def force_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The QP's current rows ``(A (m, NU), l, u, scale)``, copies (state rows first, then the actuator rows;
        ``scale``: the actuator rows' divisors, each one's u-unit row / scale)."""
        m, NU = self._m, self._NU
        A, lo, hi, sc = np.zeros((m, NU)), np.zeros(m), np.zeros(m), np.zeros(max(self._n_force, 1))
        vp = ctypes.c_void_p
        self._lib.flatmpc_rows_step_rows(self._k, vp(A.ctypes.data), vp(lo.ctypes.data), vp(hi.ctypes.data),
                                         vp(sc.ctypes.data))
        return A, lo, hi, sc[: self._n_force]

    def __del__(self) -> None:
        k = getattr(self, "_k", None)
        if k is not None:
            self._lib.flatmpc_rows_step_free(k)
