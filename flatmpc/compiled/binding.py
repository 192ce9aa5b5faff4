"""The binding layer of a generated CasADi Function: its C entry points and the ctypes evaluator over them.

Call contract
-------------
``generate_source(f) -> str``: ``casadi.CodeGenerator`` output for ``f`` (``casadi_real`` = double,
``casadi_int`` = long long) plus the binding layer: ``flatmpc_eval(ctx)``, :data:`N_SLOTS`
zero-argument entry points ``flatmpc_eval_<k>()`` reading their context from a static slot, and
``flatmpc_set_error`` (a nonzero return code of the generated C raises
:class:`~flatmpc.errors.SolverError` through ``PyErr_Format``).

``library(path) -> _Library`` loads a shared object once per process (``ctypes.PyDLL``; its free
slots). ``evaluator(lib, f, args, ress, path, cached)`` binds ``f``'s entry point to the buffers
(per-call work arrays and pointer arrays built once, a slot when one is free) and returns the
zero-argument ``functools.partial`` of :func:`flatmpc.compiled.codegen.bind_compiled`; its
finalizer releases the slot and CasADi's memory. ``check_buffers(f, args, ress)`` raises
:class:`~flatmpc.errors.DimensionError` for buffers that do not fit ``f``.
"""

from __future__ import annotations

import ctypes
import functools
import threading
import weakref
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

from flatmpc.compiled.generatable import codegen_warnings, not_generatable
from flatmpc.errors import DimensionError, SolverError

__all__ = ["LOCK", "N_SLOTS", "check_buffers", "evaluator", "generate_source", "library"]

N_SLOTS = 16
"""Zero-argument entry points per shared object (see module docstring)."""

_CG_NAME = "flatmpc_gen"  # CodeGenerator file prefix: fixed, so that the source is reproducible
_CG_OPTS = {"casadi_real": "double", "casadi_int": "long long int", "verbose": False, "with_header": False}
_CINT = ctypes.c_longlong

_BINDING = r"""
/* ---- flatmpc binding layer ---- */
typedef struct {
  const casadi_real** arg; casadi_real** res; casadi_int* iw; casadi_real* w; int mem;
} flatmpc_ctx;
typedef void* (*flatmpc_errfmt_t)(void*, const char*, ...);
static flatmpc_errfmt_t flatmpc_errfmt = 0;
static void* flatmpc_exc = 0;
CASADI_SYMBOL_EXPORT void flatmpc_set_error(void* fmt, void* exc) {
  flatmpc_errfmt = (flatmpc_errfmt_t) fmt; flatmpc_exc = exc;
}
static int flatmpc_run(const flatmpc_ctx* c) {
  int flag = @NAME@(c->arg, c->res, c->iw, c->w, c->mem);
  if (flag && flatmpc_errfmt) flatmpc_errfmt(flatmpc_exc,
      "compiled CasADi function '@NAME@' returned error code %d (a failure inside the generated C, "
      "e.g. a nested solver); check the inputs, or use FastFunction(f, mode='buffer') for "
      "CasADi's own diagnostics.", flag);
  return flag;
}
CASADI_SYMBOL_EXPORT int flatmpc_eval(const flatmpc_ctx* c) { return flatmpc_run(c); }
static const flatmpc_ctx* flatmpc_slot[@NSLOT@];
CASADI_SYMBOL_EXPORT void flatmpc_bind_slot(int k, const flatmpc_ctx* c) { flatmpc_slot[k] = c; }
#define FLATMPC_SLOT(k) CASADI_SYMBOL_EXPORT int flatmpc_eval_##k(void) { return flatmpc_run(flatmpc_slot[k]); }
@SLOTS@
"""


class _Ctx(ctypes.Structure):
    _fields_ = [
        ("arg", ctypes.c_void_p),
        ("res", ctypes.c_void_p),
        ("iw", ctypes.c_void_p),
        ("w", ctypes.c_void_p),
        ("mem", ctypes.c_int),
    ]



def generate_source(f: ca.Function) -> str:
    """The C source compiled for ``f``: CodeGenerator output plus the binding layer (RuntimeError naming what
    CasADi cannot generate, e.g. a Newton rootfinder: :mod:`.generatable`)."""
    with codegen_warnings() as lines:
        cg = ca.CodeGenerator(_CG_NAME, _CG_OPTS)
        cg.add(f)
        src = cg.dump()
    why = not_generatable(src, lines)
    if why is not None:
        raise RuntimeError(f"it calls {why}, which CasADi cannot write as C")
    slots = "\n".join(f"FLATMPC_SLOT({k})" for k in range(N_SLOTS))
    binding = _BINDING.replace("@NAME@", f.name()).replace("@NSLOT@", str(N_SLOTS)).replace("@SLOTS@", slots)
    return src + binding



class _Library:
    """One loaded shared object: its ctypes handle and the free zero-argument slots."""

    def __init__(self, path: Path) -> None:
        self.lib = ctypes.PyDLL(str(path))
        self.lib.flatmpc_set_error(
            ctypes.c_void_p(ctypes.cast(ctypes.pythonapi.PyErr_Format, ctypes.c_void_p).value),
            ctypes.c_void_p(id(SolverError)),
        )
        self.free = list(range(N_SLOTS - 1, -1, -1))


_LIBS: dict[str, _Library] = {}
LOCK = threading.RLock()
# re-entrant: the garbage collector may run a bound evaluator's finalizer (_release, which takes the
# lock) inside library() on the same thread; a plain Lock deadlocked there (found by a new-user test)


def library(path: Path) -> _Library:
    """The shared object at ``path``, loaded once per process (raises OSError when it cannot be)."""
    with LOCK:
        lib = _LIBS.get(str(path))
        if lib is None:
            lib = _LIBS[str(path)] = _Library(path)
        return lib


def _release(lib: _Library, name: str, slot: int | None, mem: int) -> None:
    with LOCK:
        if slot is not None:
            lib.lib.flatmpc_bind_slot(slot, None)
            lib.free.append(slot)
    getattr(lib.lib, f"{name}_release")(mem)
    getattr(lib.lib, f"{name}_decref")()


def check_buffers(f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray]) -> None:
    """DimensionError unless ``args`` / ``ress`` are one contiguous float64 array per input / output of ``f``."""
    for kind, bufs, n, nnz, name in (
        ("input", args, f.n_in(), f.nnz_in, f.name_in),
        ("output", ress, f.n_out(), f.nnz_out, f.name_out),
    ):
        if len(bufs) != n:
            raise DimensionError(f"{f.name()} has {n} {kind}s, received {len(bufs)} buffers.")
        for i, b in enumerate(bufs):
            ok = isinstance(b, np.ndarray) and b.dtype == np.float64 and b.size == nnz(i)
            if not (ok and b.flags.f_contiguous):
                raise DimensionError(
                    f"{kind} {name(i)!r} of {f.name()}: expected a contiguous float64 array of "
                    f"{nnz(i)} nonzeros (column-major), received {getattr(b, 'dtype', type(b))} "
                    f"of shape {getattr(b, 'shape', '?')}; allocate it as FastFunction does."
                )


def evaluator(lib: _Library, f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray], path: Path,
              cached: bool) -> Callable[[], object]:
    """The zero-argument evaluator of ``f`` in the loaded ``lib`` on the buffers (module docstring)."""
    name = f.name()
    sz = [_CINT() for _ in range(4)]
    getattr(lib.lib, f"{name}_work")(*(ctypes.byref(s) for s in sz))
    sz_arg, sz_res, sz_iw, sz_w = (max(int(s.value), 1) for s in sz)
    argp = (ctypes.c_void_p * max(sz_arg, len(args)))(*[a.ctypes.data for a in args])
    resp = (ctypes.c_void_p * max(sz_res, len(ress)))(*[r.ctypes.data for r in ress])
    iw = (_CINT * sz_iw)()
    w = (ctypes.c_double * sz_w)()
    getattr(lib.lib, f"{name}_incref")()
    mem = int(getattr(lib.lib, f"{name}_checkout")())
    ctx = _Ctx(ctypes.addressof(argp), ctypes.addressof(resp), ctypes.addressof(iw), ctypes.addressof(w), mem)
    with LOCK:
        slot = lib.free.pop() if lib.free else None
        if slot is not None:
            lib.lib.flatmpc_bind_slot(slot, ctypes.byref(ctx))
    if slot is not None:
        ev = functools.partial(getattr(lib.lib, f"flatmpc_eval_{slot}"))
    else:
        ev = functools.partial(lib.lib.flatmpc_eval, ctypes.byref(ctx))
    ev._keepalive = (lib, list(args), list(ress), argp, resp, iw, w, ctx)  # type: ignore[attr-defined]
    ev.library = path  # type: ignore[attr-defined]
    ev.from_cache = cached  # type: ignore[attr-defined]
    weakref.finalize(ev, _release, lib, name, slot, mem)
    return ev
