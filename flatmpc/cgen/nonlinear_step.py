"""MPC-DF's step with QP rows for a nonlinear state map as one generated C library.

The data flow (``templates/flatmpc_nl_step.h``) is that of the Python reference
``controllers/mpc_df/iterated.py``: the state map linearized at the measured state, the chain's
iterations linearized along the plan (with the feedback along the plan tested against the last
step's; a moved feedback re-discretizes the chain per stage with the generated exponentials, again at
``Ts / 2^j`` and squared j times in C where their norm exceeds the generated squarings, as
``HoldExponential._squared`` in numpy, and re-condenses), the iterations on the plant's own samples
started from the lowest-merit plan and backtracked on the merit, the QP of each iteration with the
state and actuator rows (:mod:`.force_qp` over the vendored DAQP), the plan and the input map with its
decoupling screen.

Call contract
-------------
``k = CompiledNonlinearStep(functions, nx, nu, n_dbar, n_p, Np, nc, n_stages, iterations, lin_tol,
hold_tol, cost_scale, soft_penalty, opts, force)`` generates the Functions of ``functions`` with
one CodeGenerator, compiles them with ``templates/flatmpc_{softqp,force_qp,nl_step}.c`` and the
vendored DAQP into one cached library and builds the C object. ``functions``: ``lin`` ``(x, dbar,
p) -> z, Jx, Jd`` (the state map to flat coordinates and its Jacobians; S = Jx^-1 and Dr = -S Jd are
computed in C, at x and at every stage of the plan), ``ff`` ``(z, dbar, p) -> x`` (from_flat, one
stage), ``holdjac`` ``(X, V, D, p) -> U, Jx, Jd`` (the within-sample feedback's Jacobians along the
plan, stages as columns, or None), ``hexp`` ``(K, Kd, h, rate, d) -> Ad, Bd, E1, E2, Eb, norm`` (the
chain's hold exponential at every stage, :class:`controllers.mpc_df.hold_expm.HoldExponential`'s, or
None), ``acc`` ``(x, v, dbar2, p) -> x_next, A, B`` and ``accx`` ``(x, v,
dbar2, p) -> x_next`` (one sample of the plant with and without its Jacobians, dbar2 (2 n_dbar,) the stage's
dbar at its start and end, the disturbance moving inside the sample: :mod:`controllers.mpc_df.plan_sample`;
or None), ``alpha``
``(X, V, D, p) -> U, Jx, Jv`` (the input map's linearization), ``u`` ``(x, v, dbar, p) -> u`` (the input
map, one stage: the merit's inputs) and ``umap`` ``(x, v, dbar, p) -> u, screen``. One sample at a time
and one stage at a time: SX code called in a C loop (a mapped MX Function's generated code spent ~1.4 us
per stage around a 1 us sample on the maglev).
``opts``: the bits of :data:`OPTS`. ``force``: the keyword arguments of
:class:`.force_qp.CompiledForceQP` after ``alpha`` (the QP's constructed data, its soft rows).

Build: the generated C is rewritten before it is compiled, each change with the same results bitwise
(the closed loops' u on the maglev, CSTR and tanh motor): ``alpha`` and ``holdjac`` generated from their SX
expansion; the generated helpers hidden (no PLT call, inlined); ``casadi_fmin``/``casadi_fmax`` inline on
glibc x86-64; from_flat's body at -O2 (the library, over 100 kB, is built at -O1); the sizes compiled in
(``FLATMPC_NL_SIZES``) and the step's own loops at -O3 (``templates/flatmpc_nl_parts.h``).

Profile: the fields ``prof`` (:data:`PROFILE`, the last step's wall time [s] by phase and by part) and
``calls`` (:data:`CALLS`). Measured (maglev ``coil_start``, Np = 10, u in [0, 30] V, one closed loop, load 0.9
on the shared 2-core AMD EPYC): 16.2 us median per step, of it the plant's samples with their Jacobians along
1.01 plans 7.1 us and without along 2.0 plans 3.3 us, 1.01 QPs 3.4 us (DAQP 2.6 us), 4.0 merits 0.9 us;
from_flat along the plan 0.02 times per step (the steps that continue a converged plan skip the chain's
iterations, and their samples' iterations end after one QP where the next would settle:
``iterated._next_settles``; before that test 2.16 QPs and 2.15 Jacobian passes, 28.5-29.1 us). The samples
along a plan are computed once per plan: the first start, and the whole QP steps the next iteration linearizes
at, are sampled with their Jacobians (the merit takes their samples), the other plans tried without; a whole
step is tried without its Jacobian after a step whose iterations ended on that test (mostly so again). The
sample's generated code (an RK4 of SX operations, 1657 on the maglev, ~0.75 us a stage with its Jacobians) is
compute-bound: -O2 or -O3 run it no faster than -O1; its Jacobians by reverse mode (1164 operations) run in
0.65 us but differ from the Python reference's by rounding, which moves the iterations' merit test
(``MERIT_RTOL``) on a CSTR step.

Per step::

    k.fields["x"][:] = x; k.fields["dbar"][:] = dbar; k.fields["dpred"][:] = preview
    k.begin()                        # the whole step (0)
    flag, solves = k.fields["status"][:2]   # DAQP's flag of the result (1, 2 solved; NONFINITE: none)
    k.fields["u"], k.fields["plan"], k.fields["x_res"]   # u, the plan [unit(v)], the scaled QP solution

Fields (:data:`FIELDS`, row-major numpy views of the C state): the Python controller's arrays of
the same meaning (``Q3`` (Np, nx, nx), ``Rbar`` (NU, NU), ``a`` (nc, nx), ``Phi`` (Np, nz, nz), ``Psi``
(Np, nz, NU), ``holdK`` (Np, nu, nz), ``Kz`` (nu, nz), ``Ad``, ``Bd`` the chain's, ...).
"""

from __future__ import annotations

import ctypes
import re

import casadi as ca
import numpy as np

from flatmpc.cgen.cstate import OwnedKernel, field_views
from flatmpc.cgen.force_qp import CompiledForceQP, casadi_source, force_qp_templates
from flatmpc.errors import ConfigurationError

__all__ = ["CALLS", "FIELDS", "NONFINITE", "OPTS", "PROFILE", "TEXTS", "CompiledNonlinearStep"]

FIELDS = ("p", "Dv", "Q3", "Rbar", "a", "lo", "hi", "width", "rscale", "umin", "umax", "vmin", "vmax", "Kz", "Ad",
          "Bd", "zeq", "Phi", "Psi", "holdK", "x", "dbar", "dpred", "refX", "refV", "Zref", "plan", "flags", "u",
          "screen", "u_ok", "u_lo", "u_hi", "z", "gs", "Hs", "x_res", "status", "K", "Jx", "Jd", "Dr_start", "S",
          "hexp_d", "hexp_c", "dhold", "prof", "calls")
"""The C state's fields in the order of ``flatmpc_nl_step.c``'s enum (``flags``: have_plan, and the plan is one the
samples' iterations converged to, the next step continues from it (``StepState.sampled_plan``); ``status``: the
result's flag, the QP solves, the code (0), the re-discretizations, those beyond the generated squarings;
``hexp_d``, ``hexp_c``: the hold exponential's balancing and (Ts, 1/Ts, the norm its squarings cover); ``dhold``
(n_dbar, n_dbar): the plant's samples' dbar_1 .. dbar_Np = dhold dbar without the preview
(``PlanSample.hold_map``); ``u_ok``: 1
when u is finite and within ``u_lo .. u_hi``; ``rscale``: every row's scale, the state rows' rewritten by each QP;
``width``: every row's limit width; ``prof``: the last step's wall time [s] (:data:`PROFILE`; zeros when built with
``-DFLATMPC_NO_PROFILE``); ``calls``: the last step's calls of its parts (:data:`CALLS`))."""

PROFILE = ("total", "start", "feedback", "rediscretize", "chain", "starts", "sampled", "output", "plan_lin",
           "sample_jac", "sample", "merit", "qp", "qp_solve")
"""The entries of the field ``prof``: the step, its phases in order (the linearization at x and the chain along the
shifted plan; the feedback along the plan and its test; the re-discretization with the chain along the plan again;
the chain's iterations; the starts of the samples' iterations; those iterations; u), then the parts the phases
share (from_flat and the state map's Jacobian along a plan; the plant's samples with and without their Jacobians;
the merits; the QPs, condensed cost and rows included; their actuator rows and DAQP solves)."""

CALLS = ("plan_lin", "sample_jac", "sample", "merit", "qp")
"""The entries of the field ``calls``: the parts of :data:`PROFILE` of the same names, counted."""

OPTS = {"hold": 1, "sampled": 2, "reference": 4, "law": 8, "preview": 16, "soft_state": 32, "every_step": 64,
        "merit_rho": 128}
"""The bits of ``opts``: the feedback along the plan, the plant's samples, a reference, a flat LQR law, the
preview model, soft state rows, the chain's iterations on every step (``MPCDFOptions.chain_every_step``), the
samples' merit weighing the hard rows by their multipliers (``MPCDFOptions.merit_multipliers``)."""

NONFINITE = -500

TEXTS = ("flatmpc_clock.h", "flatmpc_nl_step.h", "flatmpc_nl_parts.h", "flatmpc_nl_step.c")
"""The step's own files in ``templates/``, after the QP's (their order in the translation unit)."""


_GCC = "#if defined(__GNUC__) && !defined(__clang__)\n"
_PUSH_O2 = _GCC + '#pragma GCC push_options\n#pragma GCC optimize("O2")\n#endif\n'
_POP = _GCC + "#pragma GCC pop_options\n#endif\n"


def _at_o2(src: str, name: str) -> str:
    """``src`` with the generated body of the exported function ``name`` built at -O2 under GCC.

    A library of this size is built at -O1 (its compile time); from_flat, evaluated at every stage of two or
    three plans per step, is a long straight-line function that -O2 runs in 0.71 instead of 0.96 us on the
    maglev (its safeguarded Newton iterations unrolled, 2153 instructions), for about 1 s more of compile
    time. The same code, the same results (no floating-point reordering at -O2). ``src`` unchanged where
    the body is not found."""
    call = re.search(rf"CASADI_SYMBOL_EXPORT int {re.escape(name)}\([^)]*\)\s*\{{\s*return (\w+)\(", src)
    if call is None:
        return src
    start = src.find(f"static int {call.group(1)}(")
    end = src.find("\n}\n", start)
    if start < 0 or end < 0:
        return src
    end += 3
    return src[:start] + _PUSH_O2 + src[start:end] + _POP + src[end:]


_HIDDEN_OPEN = ("#include <float.h>\n#include <limits.h>\n#include <math.h>\n#include <stddef.h>\n#include <stdio.h>\n"
                "#include <stdlib.h>\n#include <string.h>\n#if defined(__GNUC__)\n#ifndef GCC_HASCLASSVISIBILITY\n"
                "#define GCC_HASCLASSVISIBILITY\n#define FLATMPC_NL_VISIBILITY\n#endif\n"
                "#pragma GCC visibility push(hidden)\n#endif\n")
_HIDDEN_CLOSE = ("#if defined(__GNUC__)\n#pragma GCC visibility pop\n#ifdef FLATMPC_NL_VISIBILITY\n"
                 "#undef GCC_HASCLASSVISIBILITY\n#undef FLATMPC_NL_VISIBILITY\n#endif\n#endif\n")


_MINMAX = {"fmin": "y < x ? y : (x == x ? x : y)", "fmax": "y > x ? y : (x == x ? x : y)"}


def _inline_minmax(src: str) -> str:
    """``src`` with its ``casadi_fmin``/``casadi_fmax`` bodies written inline where the C library is glibc on
    x86-64: libm's call (not inlined by GCC without -ffinite-math-only) replaced by the comparison it makes,
    bitwise the same for every input (on equal operands, signed zeros too, x; a NaN operand: the other;
    checked against glibc 2.36 over zeros, NaN, infinities, subnormals and 10^6 random pairs). Elsewhere
    libm's call stays."""
    for name, expr in _MINMAX.items():
        src = src.replace(f"#else\n  return {name}(x, y);\n#endif",
                          f"#elif defined(__GLIBC__) && defined(__x86_64__)\n  return {expr};\n"
                          f"#else\n  return {name}(x, y);\n#endif")
    return src


def _hidden(src: str) -> str:
    """``src`` (generated C) with its helpers (``casadi_sq``, ``casadi_fmin``, ...) hidden under GCC: calls to
    them no longer go through the shared library's PLT and inline (from_flat calls ``casadi_sq`` 52 times and
    ``casadi_fmin``, ``casadi_fmax`` 50 times each a stage); its exported Functions keep their default
    visibility (``CASADI_SYMBOL_EXPORT``). The C library's headers generated code includes come first, with
    their own (a libc function declared hidden would not link)."""
    return _HIDDEN_OPEN + src + "\n" + _HIDDEN_CLOSE


EXPAND_MAX_INSTRUCTIONS = 20000
"""The largest SX expansion :func:`_expanded` takes instead of the MX Function (instructions).

Expanding unrolls the MX's maps over the horizon: an input map with a bracketed Newton inside (a
servo valve's square-root law) became 367k instructions for Np = 30, 14 MB of C that gcc did not
compile in 600 s, where the MX Function's loops generate 1.2 MB. Below the cap the expansion saves
the MX call overhead (0.3-0.4 us per call on the maglev, whose expansion has 1.5k instructions).
"""


def _expanded(f: ca.Function) -> ca.Function:
    """An MX Function expanded to SX (its generated code without the MX call overhead) when the expansion
    has at most :data:`EXPAND_MAX_INSTRUCTIONS` instructions, else ``f``."""
    if not f.is_a("MXFunction"):
        return f
    try:
        g = f.expand()
    except Exception:  # a part SX cannot hold (a rootfinder): the MX code as it is
        return f
    return g if g.n_instructions() <= EXPAND_MAX_INSTRUCTIONS else f


def _zeros_like(name: str, ins: list[tuple[int, int]], outs: list[tuple[int, int]]) -> ca.Function:
    """A Function of the given shapes returning zeros (the place of a part this configuration lacks)."""
    args = [ca.MX.sym(f"a{i}", *s) for i, s in enumerate(ins)]
    return ca.Function(name, args, [ca.MX.zeros(*s) for s in outs])


class CompiledNonlinearStep(OwnedKernel):
    """The step's C library and its state (module docstring)."""

    _FREE = "flatmpc_nl_step_free"

    def __init__(self, functions: dict[str, ca.Function | None], nx: int, nu: int, n_dbar: int, n_p: int, Np: int,
                 nc: int, n_stages: int, iterations: int, lin_tol: float, hold_tol: float, cost_scale: float,
                 soft_penalty: tuple[float, float], opts: int, force: dict) -> None:
        from flatmpc.cgen.render import TEMPLATES
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        if nx > 64:
            raise ConfigurationError(f"CompiledNonlinearStep: at most 64 states, received {nx}.")
        nb = n_dbar
        fns = dict(functions)
        if fns.get("holdjac") is None:
            fns["holdjac"] = _zeros_like("nl_no_holdjac", [(nx, Np), (nu, Np), (nb, Np), (n_p, 1)],
                                         [(nu, Np), (nu, nx * Np), (nu, nb * Np)])
        n_hexp = 1
        if fns.get("hexp") is None:
            fns["hexp"] = _zeros_like("nl_no_hexp", [(nu, nx * Np), (nu, nb * Np), (1, 1), (1, 1), (1, 1)],
                                      [(nx, nx * Np), (nx, nu * Np), (nx, nb * Np), (nx, nb * Np), (1, Np), (1, 1)])
        else:
            n_hexp = int(fns["hexp"].size1_in(4))
        if fns.get("acc") is None:
            fns["acc"] = _zeros_like("nl_no_acc", [(nx, 1), (nu, 1), (2 * nb, 1), (n_p, 1)],
                                     [(nx, 1), (nx, nx), (nx, nu)])
            fns["accx"] = _zeros_like("nl_no_accx", [(nx, 1), (nu, 1), (2 * nb, 1), (n_p, 1)], [(nx, 1)])
        # both are serial maps over the stages (C loops); expanded to SX they copy the stage's code Np times,
        # which pays below EXPAND_MAX_INSTRUCTIONS only (an exponential heater's Newton input map at Np = 20:
        # 6 MB of C and 7 minutes of cc expanded, 1 MB as the loop)
        for name in ("alpha", "holdjac"):
            fns[name] = _expanded(fns[name])
        src = casadi_source({"flatmpc_nl_lin": fns["lin"], "flatmpc_nl_ff": fns["ff"],
                             "flatmpc_nl_holdjac": fns["holdjac"], "flatmpc_nl_hexp": fns["hexp"],
                             "flatmpc_nl_acc": fns["acc"],
                             "flatmpc_nl_accx": fns["accx"], "flatmpc_nl_u": fns["u"], "flatmpc_nl_umap": fns["umap"],
                             "flatmpc_rows_alpha": fns["alpha"]})
        sizes = (f"#define FLATMPC_NL_SIZES 1\n#define FLATMPC_NL_NX {nx}\n#define FLATMPC_NL_NU {nu}\n"
                 f"#define FLATMPC_NL_NB {nb}\n#define FLATMPC_NL_NP {Np}\n#define FLATMPC_NL_NC {nc}\n"
                 f"#define FLATMPC_NL_NK {n_stages}\n")  # the step's loops over them unroll (flatmpc_nl_parts.h)
        texts = [_hidden(_inline_minmax(_at_o2(src, "flatmpc_nl_ff"))), *force_qp_templates(), sizes,
                 *((TEMPLATES / n).read_text() for n in TEXTS)]
        lib, why = load_library(one_translation_unit(*texts), "the MPC-DF step with rows (nonlinear state map)")
        if lib is None:
            raise ConfigurationError(f"CompiledNonlinearStep: {why}")
        fq = CompiledForceQP(fns["alpha"], library=lib, **force)
        soft = np.flatnonzero(np.asarray(force["soft"], dtype=bool)).astype(np.intc)
        self._soft = soft if soft.size else np.zeros(1, dtype=np.intc)
        lib.flatmpc_nl_step_new.restype = ctypes.c_void_p
        l1, l2 = soft_penalty
        d = ctypes.c_double
        k = lib.flatmpc_nl_step_new(nx, nu, nb, n_p, Np, nc, n_stages, int(soft.size),
                                    ctypes.c_void_p(self._soft.ctypes.data), int(iterations), d(lin_tol),
                                    d(hold_tol), d(cost_scale), d(l1), d(l2), int(opts), n_hexp, fq.release())
        if not k:
            raise ConfigurationError("CompiledNonlinearStep: out of memory.")
        self._lib, self._k = lib, ctypes.c_void_p(k)
        self.library = str(lib._name)
        """The shared library's path (in the compiled cache)."""
        self.fields: dict[str, np.ndarray] = field_views(lib.flatmpc_nl_step_field, self._k, FIELDS)
        """Writable views of the C state by name (:data:`FIELDS`)."""
        self.begin = _bind(lib.flatmpc_nl_step_begin, self._k)
        """``begin()``: the step (module docstring); returns 0."""
        self._m, self._NU, self._n_force = Np * nc + n_stages * nu, Np * nu, n_stages * nu

    def cold(self) -> None:
        """Forget the QP's working set (a cold start at the next solve)."""
        self._lib.flatmpc_nl_step_cold(self._k)

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last QP's rows ``(A (m, NU), l, u, scale)``, copies (state rows first; ``scale``: the actuator
        rows' divisors)."""
        m, NU = self._m, self._NU
        A, lo, hi, sc = np.zeros((m, NU)), np.zeros(m), np.zeros(m), np.zeros(max(self._n_force, 1))
        vp = ctypes.c_void_p
        self._lib.flatmpc_nl_step_rows(self._k, vp(A.ctypes.data), vp(lo.ctypes.data), vp(hi.ctypes.data),
                                       vp(sc.ctypes.data))
        return A, lo, hi, sc[: self._n_force]



def _bind(fn: ctypes._CFuncPtr, ptr: ctypes.c_void_p):  # type: ignore[name-defined]
    """``fn`` with its state pointer bound: one ctypes call, no argument conversion on the step's path."""
    import functools

    return functools.partial(fn, ptr)
