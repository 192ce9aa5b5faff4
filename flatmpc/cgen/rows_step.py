"""MPC-DF's step with QP rows for a linear state map as one generated C library, one call per step (:mod:`.rows_qp`).

Call contract
-------------
``k = CompiledRowsStep(functions, nx, nu, n_dbar, n_p, Np, nc, n_stages, n_more, tol, p, force=dict(...),
residual=dict(...), condense=dict(...))`` generates the four CasADi Functions of the step with one
CodeGenerator (``functions``: ``holdjac`` the feedback's Jacobians along the plan ``(X, V, D, p) ->
U, Jx, Jd``, ``umap`` the input map with the decoupling check's screen ``(x, v, dbar, p) -> u,
screen``, ``alpha`` the input map's linearization ``(X, V, D, p) -> U, Jx, Jv``, ``sample`` the
plant's sample along the plan), compiles them with the vendored DAQP and
``templates/flatmpc_{softqp,force_qp,condense,residual,rows_ref,rows_step}.c`` into one cached library and
builds its objects (``force``: the keyword arguments of :class:`.force_qp.CompiledForceQP` after
``alpha``; ``residual``: those of :class:`.residual.CompiledResidual` after ``sample``; ``condense``:
those of :class:`.condense.CompiledCondense`). Its data are :attr:`fields`, writable numpy views of
the C state by name (:data:`FIELDS`; row-major, shapes in ``templates/flatmpc_rows_step.c``).
Per step, one C call (``flatmpc_rows_step_step``: the stage starts and the feedback along the shifted
plan, when it moved the stage hold re-discretized and the prediction re-condensed, the residual, the
rows, the QP and its re-linearization, the plan and u)::

    k.fields["x"][:] = x; k.fields["dbar"][:] = dbar; k.fields["dpred"][:] = preview
    flag = k.step()                     # DAQP's last flag (1, 2 solved; -500 non-finite data)
    k.fields["u"], k.fields["plan"]     # the input and the plan (on a solved QP)
    k.fields["info"]                    # QP solves, feedback moved, re-condensed, the exponential's doublings

With a reference (constant ``Q3``, ``R``, ``cost_scale`` written once, ``ref_flags[0] = 1``): before a step
whose reference moved, ``k.fields["ref"][:] = [Zref; Vref]; k.fields["ref_flags"][1] = 1``.

``begin`` / ``recondense`` / ``finish`` run the step's three parts one by one (tests).

A constant within-sample feedback (a linear plant: the Python step never re-discretizes its hold and adds no
residual): ``functions`` without ``holdjac`` and ``sample`` and ``residual=None`` build the same kernel with
``FLATMPC_RS_FIXED_HOLD`` defined (:data:`FIXED_HOLD`; ``fixed_hold`` is then True): its stage hold stays the
constructed one (fields ``Ad``, ``Bd``, ``E1``, ``E2``), ``begin`` computes z, the shifted plan and the drift
and never asks for a re-condensing, ``tol`` is not read; the unit holds neither the feedback's Jacobians nor
the residual's C.

``along="state"`` (``hold_update_along="state"``: the Python step's ``update_at_state``): ``holdjac`` is the
feedback's Jacobians at one point, ``(x, u, dbar, p) -> Jx, Jd``, without ``sample`` and with
``residual=None``; the kernel is built with ``FLATMPC_RS_STATE_HOLD`` (:data:`STATE_HOLD`): ``begin`` takes K
at x and the field ``u_last`` (the caller writes the last applied u there before each step, 0 before the
first), and a moved K is discretized once and held at every stage; no residual.
"""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np

from flatmpc.cgen.condense import CompiledCondense, condense_templates
from flatmpc.cgen.cstate import OwnedKernel, field_views
from flatmpc.cgen.force_qp import CompiledForceQP, casadi_source, force_qp_templates
from flatmpc.cgen.residual import CompiledResidual, residual_templates
from flatmpc.cgen.units import template
from flatmpc.errors import ConfigurationError

__all__ = ["ALONG", "FIELDS", "FIXED_HOLD", "STATE_HOLD", "STEP_TEXTS", "CompiledRowsStep", "hold_define"]

FIELDS = ("M", "N", "z0", "S", "Dr", "Phi", "Psi", "Fs", "Gs", "Gds", "g0s", "Gr", "W3", "Kz", "Kd", "a", "lo",
          "hi", "rs", "Astate", "Ad", "Bd", "E1", "E2", "holdK", "Hs", "plan", "Zr", "g_res", "K", "Jx", "Jd", "u",
          "x", "dbar", "dpred", "flags", "x_qp", "gs", "z", "Dv", "screen", "u_lo", "u_hi", "u_ok", "prof", "info",
          "ref", "ref_flags", "g_ref", "Q3", "R", "cost_scale", "u_last")
"""The C state's fields in the order of ``flatmpc_rows_step.c``'s enum (``flags``: have_plan, Zr_valid,
H_pending, has_drift; ``u_ok``: 1 when u is finite and within ``u_lo .. u_hi``; ``prof``: the last
step's wall time [s] of the feedback along the plan (begin up to the move test), the residual, gs and
the rows' inputs, the first rows + QP, the re-linearizations, the plan and u, the re-discretization
and re-condensing; ``info``: the last step's QP solves, 1 when the feedback moved, 1 when it
re-condensed, the exponential's largest doublings). The reference (``templates/flatmpc_rows_ref.h``):
``ref`` = [Zref (Np nx): z_ref at t + i Ts, i = 1..Np; Vref (Np nu): v_ref at t + (i + 1/2) Ts], written by
the caller when it moves; ``ref_flags`` (on, moved: set by the caller with a new ``ref``, cleared by the
step); ``g_ref`` the scaled reference terms of gs (computed by the step when moved or re-condensed); ``Q3``
(Np, nx, nx), ``R`` (nu, nu), ``cost_scale`` the cost's constants they take, written once). ``u_last``
(nu,): the last applied u, read by the kernel built ``along="state"``."""

STEP_TEXTS = ("flatmpc_clock.h", "flatmpc_rows_ref.h", "flatmpc_rows_ref.c", "flatmpc_rows_step.h",
              "flatmpc_rows_step.c")
"""The step's own files in ``templates/``, after the QP's, the residual's and the condensing's (the unit's order)."""

FIXED_HOLD = "#define FLATMPC_RS_FIXED_HOLD 1"
"""The line that builds the step for a constant within-sample feedback (module docstring), before the step's
files in the unit."""


STATE_HOLD = "#define FLATMPC_RS_STATE_HOLD 1"
"""The line that builds the step for one feedback over the horizon at the measured state (``along="state"``)."""

ALONG = ("plan", "state")
"""Where a varying feedback is evaluated: at the stages of the shifted plan, or once at x and the last u."""


def hold_define(line: str) -> str:
    """A define line (:data:`FIXED_HOLD`, :data:`STATE_HOLD`) as a text of a library build: a header of the step's
    object (group ``"rows"``, :mod:`.units`), so that only that object is compiled apart for it."""
    from flatmpc.cgen.units import HEADER_GROUPS
    from flatmpc.compiled.objects import object_headers

    return object_headers(line + "\n", HEADER_GROUPS["flatmpc_rows_step.h"])


NEED_HOLD = 1
"""``begin``'s code when the feedback along the plan moved by more than the tolerance."""
NONFINITE = -500
"""``finish``'s flag for non-finite flat coordinates or QP data (no QP solved)."""


def _fixed_hold(functions: dict[str, ca.Function], residual: dict | None, along: str) -> bool:
    """Whether the arguments ask for the kernel of a constant feedback (module docstring); raises
    ConfigurationError for a mix (the feedback's Jacobians without the residual's sample, or the reverse)."""
    if along not in ALONG:
        raise ConfigurationError(f"CompiledRowsStep: along must be one of {', '.join(map(repr, ALONG))}; received "
                                 f"{along!r}.")
    varying = [k for k in ("holdjac", "sample") if k in functions] + (["residual"] if residual is not None else [])
    if along == "state":
        if varying != ["holdjac"]:
            raise ConfigurationError(
                "CompiledRowsStep: the step with one feedback at the measured state (along='state') takes the "
                f"function 'holdjac' and neither 'sample' nor the residual's arguments; received {varying}.")
        return False
    if varying and len(varying) < 3:
        raise ConfigurationError(
            "CompiledRowsStep: the step re-discretized along the plan takes the functions 'holdjac' and 'sample' "
            f"and the residual's arguments, the step of a constant feedback none of them; received {varying}. Pass "
            "all three, or none.")
    return not varying


class CompiledRowsStep(OwnedKernel):
    """The step's C library and its state (module docstring)."""

    _FREE = "flatmpc_rows_step_free"

    def __init__(self, functions: dict[str, ca.Function], nx: int, nu: int, n_dbar: int, n_p: int, Np: int,
                 nc: int, n_stages: int, n_more: int, tol: float | None, p: np.ndarray, force: dict,
                 residual: dict | None, condense: dict, along: str = "plan") -> None:
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        self.fixed_hold = _fixed_hold(functions, residual, along)
        """True: built for a constant within-sample feedback (module docstring)."""
        self.along = along
        """Where a varying feedback is evaluated (:data:`ALONG`)."""
        names = {"flatmpc_step_umap": "umap", "flatmpc_rows_alpha": "alpha"}
        if along == "state":
            names.update(flatmpc_step_holdjac="holdjac")
        elif not self.fixed_hold:
            names.update(flatmpc_step_holdjac="holdjac", flatmpc_res_sample="sample")
        src = casadi_source({n: functions[role] for n, role in names.items()})
        no_residual = self.fixed_hold or along == "state"
        define = FIXED_HOLD if self.fixed_hold else STATE_HOLD
        texts = [src, *force_qp_templates(), *condense_templates(nx, nu, n_dbar),
                 *([*residual_templates()[:1], hold_define(define)] if no_residual else residual_templates()),
                 *(template(n) for n in STEP_TEXTS)]  # the sizes (FLATMPC_CD_*) before the residual
        lib, why = load_library(one_translation_unit(*texts), "the MPC-DF step with rows")
        if lib is None:
            raise ConfigurationError(f"CompiledRowsStep: {why}")
        fq = CompiledForceQP(functions["alpha"], library=lib, **force)
        rs = None if no_residual else CompiledResidual(functions["sample"], library=lib, **residual)
        cd = CompiledCondense(library=lib, **condense)
        pp = np.ascontiguousarray(np.asarray(p, dtype=float).reshape(-1))
        self._p = pp if pp.size else np.zeros(1)
        lib.flatmpc_rows_step_new.restype = ctypes.c_void_p
        k = lib.flatmpc_rows_step_new(nx, nu, n_dbar, pp.size, Np, nc, n_stages, int(n_more),
                                      ctypes.c_double(0.0 if tol is None else tol), fq.release(),
                                      None if rs is None else rs.release(), cd.release(),
                                      ctypes.c_void_p(self._p.ctypes.data))
        if not k:
            raise ConfigurationError("CompiledRowsStep: out of memory.")
        self._lib, self._k = lib, ctypes.c_void_p(k)
        self.library = str(lib._name)
        """The shared library's path (in the compiled cache)."""
        self.fields: dict[str, np.ndarray] = field_views(lib.flatmpc_rows_step_field, self._k, FIELDS)
        """Writable views of the C state by name (:data:`FIELDS`)."""
        self._solves = ctypes.c_int()
        self._m, self._NU, self._n_force = Np * nc + n_stages * nu, Np * nu, n_stages * nu

        self._step = lib.flatmpc_rows_step_step
        self._step.argtypes = [ctypes.c_void_p]

    def step(self) -> int:
        """One whole step on the input fields (module docstring): DAQP's last flag, or :data:`NONFINITE`."""
        return self._step(self._k)

    def begin(self) -> int:
        """Steps 1-3 (module docstring): 0, or :data:`NEED_HOLD` when the feedback along the plan moved."""
        return int(self._lib.flatmpc_rows_step_begin(self._k))

    def recondense(self) -> bool:
        """Step 4 at the fields K, Jx, Jd (after a ``begin`` that returned :data:`NEED_HOLD`): the stage hold
        and the condensed prediction into the fields; False (nothing changed) when the hold is not finite."""
        return bool(self._lib.flatmpc_rows_step_recondense(self._k))

    def finish(self, accepted: bool) -> tuple[int, int]:
        """``(DAQP's last flag, QP solves)`` of the rest of the step (module docstring)."""
        f = self._lib.flatmpc_rows_step_finish(self._k, int(bool(accepted)), ctypes.byref(self._solves))
        return int(f), int(self._solves.value)

    def cold(self) -> None:
        """Forget the QP's working set (a cold start at the next solve)."""
        self._lib.flatmpc_rows_step_cold(self._k)

    def keep_rows(self, on: bool) -> None:
        """False: DAQP's M formed for every row at every solve, True (the default): a solve after new actuator
        rows forms their part only, the same solve bit for bit (``flatmpc_force_qp_keep_rows``; for tests)."""
        self._lib.flatmpc_rows_step_keep_rows(self._k, int(bool(on)))

    def unconstrained_first(self, on: bool) -> None:
        """True (the default): a solve whose unconstrained minimizer is strictly inside every bound returns it
        without calling DAQP (the QP's unique solution, zero multipliers); False: DAQP at every solve
        (``flatmpc_force_qp_unconstrained_first``; for tests)."""
        self._lib.flatmpc_rows_step_unconstrained_first(self._k, int(bool(on)))

    @property
    def unconstrained_solves(self) -> int:
        """The solves decided without DAQP (:meth:`unconstrained_first`) since the construction."""
        f = self._lib.flatmpc_rows_step_unconstrained_solves
        f.restype = ctypes.c_long
        return int(f(self._k))

    def force_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The QP's current rows ``(A (m, NU), l, u, scale)``, copies (state rows first, then the actuator rows;
        ``scale``: the actuator rows' divisors, each one's u-unit row / scale)."""
        m, NU = self._m, self._NU
        A, lo, hi, sc = np.zeros((m, NU)), np.zeros(m), np.zeros(m), np.zeros(max(self._n_force, 1))
        vp = ctypes.c_void_p
        self._lib.flatmpc_rows_step_rows(self._k, vp(A.ctypes.data), vp(lo.ctypes.data), vp(hi.ctypes.data),
                                         vp(sc.ctypes.data))
        return A, lo, hi, sc[: self._n_force]
