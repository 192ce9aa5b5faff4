"""Generated-C evaluation of CasADi Functions, compiled once, cached on disk, called through ctypes.

Call contract
-------------
``ev = bind_compiled(f, args, ress, required)`` with

==========  =====================================================================================
argument    meaning
==========  =====================================================================================
f           casadi.Function (SX or MX) that CasADi can generate C for
args        one float64, contiguous numpy array per input, holding its ``f.nnz_in(i)`` nonzeros
            in CasADi's (column-major) order; read by every call
ress        the same per output (``f.nnz_out(i)``); written by every call
required    False: return None when no compiler is found or the build fails (the reason is in
            :data:`last_failure`); True: raise :class:`~flatmpc.errors.ConfigurationError`
==========  =====================================================================================

returns a zero-argument callable (a ``functools.partial`` over a ctypes function; attributes
``library`` (path of the shared object) and ``from_cache`` (bool)). Each call evaluates ``f`` from
the current contents of ``args`` into ``ress``; nothing is allocated per call. A nonzero return
code of the generated C raises :class:`~flatmpc.errors.SolverError` (set from C, see below). The
caller must keep ``args`` and ``ress`` alive and never reallocate them (the C side holds their
addresses); the callable keeps its own references too.

Build and cache
---------------
The C source is ``casadi.CodeGenerator`` output (``casadi_real`` = double, ``casadi_int`` = long
long) plus a small binding layer (below). The shared object is cached as
``<cache>/compiled/fn_<sha256>.so``, the hash taken over the source, the compiler command and its
``--version`` text, and the flags, so a different model, horizon, step or option gives a
different file and a second construction only loads. A source over the size cap
(``$FLATMPC_MAX_C_MB``, default 64 MB; :mod:`flatmpc.compiled.size_cap`) is not compiled (nor,
when an SX Function's instruction count already proves it, generated): the build fails with a
message naming the Function, its size, the cap and the fix, whether or not a cached build exists.
``<cache>`` is ``$FLATMPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/flatmpc``, else
``~/.cache/flatmpc``. Builds run in a ``build_<pid>_*`` folder and are ``os.replace``-d into
place, then a manifest (size and sha256) is written; a cached file is loaded only when it matches
its manifest, else it is rebuilt (a truncated ``.so`` would otherwise die with SIGBUS inside
``dlopen``), so concurrent processes and damaged caches are safe. The compiler runs with a
timeout in its own process group, which dies with the Python process
(:mod:`flatmpc.compiled.cache`). The compiler is ``$CC`` when set (split like a shell word list,
used as given, never silently replaced), else the first of ``cc``, ``gcc``, ``clang`` on
``PATH``; flags :func:`cflags_for` the source's size (-O2, -O1 for a large one). A build whose estimated compile time
(:func:`compile_estimate`) exceeds :data:`NOTE_COMPILE_S` is announced first, once, as
``note: compiling <what> (<size> of C, about <T> s; cached in <folder>)``
(:func:`flatmpc.notes.note`, whose sink a caller may replace); a cached load says nothing.

Per-call cost
-------------
The library is loaded with ``ctypes.PyDLL`` (the GIL is kept over the call, which saves its
release and re-acquisition, about 0.1 us, and lets the C side raise a Python exception). The
pointer arrays ``const double** arg`` / ``double** res`` and the ``iw``/``w`` work arrays (sized by
``<name>_work``) are built once into a context struct. Up to :data:`N_SLOTS` bound evaluators per
library get a zero-argument entry point that reads its context from a static slot (the cheapest
ctypes call: no argument conversion); further ones pass the context as one pointer argument.
Measured on the 2-core dev machine (ctypes call, quarter-car RK4 step): zero-argument PyDLL
0.41 us, one pointer argument 0.54 us, ``CDLL`` with 5 arguments 1.0 us, with ``argtypes`` set
2.1 us.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import re
import shlex
import shutil
import subprocess
import threading
import weakref
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

from flatmpc.compiled.cache import CacheEntry, CompilerTimeoutError, new_build_dir, run_compiler, sweep_stale_builds
from flatmpc.compiled.size_cap import CodeSizeError, check_estimate, check_source, max_c_bytes
from flatmpc.errors import ConfigurationError, DimensionError, SolverError, reraise_interrupt

__all__ = [
    "CFLAGS",
    "LARGE_SOURCE_BYTES",
    "N_SLOTS",
    "bind_compiled",
    "bind_compiled_reason",
    "cache_dir",
    "cflags_for",
    "find_compiler",
    "generate_source",
    "last_failure",
    "load_library",
    "one_translation_unit",
    "stats",
]

CFLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared")
"""Compiler flags of a source up to :data:`LARGE_SOURCE_BYTES` (part of the cache key)."""
LARGE_SOURCE_BYTES = 200_000
"""A larger source is built at ``-O1`` (:func:`cflags_for`)."""


def cflags_for(n_bytes: int) -> tuple[str, ...]:
    """The flags a source of ``n_bytes`` is built with: :data:`CFLAGS`, ``-O1`` above :data:`LARGE_SOURCE_BYTES`.

    GCC's -O2 grows much faster than linearly on CasADi's long straight-line functions: measured on
    the shared 2-core AMD EPYC machine (load ~2.8), a 1.09 MB MPC-DF step function compiles in 44.8 s at -O2
    and 4.6 s at -O1, and runs 3 % slower at -O1 (151.6 against 156.8 us per evaluation; -O0:
    2.1 s and 183.4 us); at 330 kB, 5.5 s against 3.7 s. Below 200 kB -O2 costs under a second.
    """
    if n_bytes > LARGE_SOURCE_BYTES:
        return ("-O1", *CFLAGS[1:])
    return CFLAGS
N_SLOTS = 16
"""Zero-argument entry points per shared object (see module docstring)."""

_CG_NAME = "flatmpc_gen"  # CodeGenerator file prefix: fixed, so that the source is reproducible
_CG_OPTS = {"casadi_real": "double", "casadi_int": "long long int", "verbose": False, "with_header": False}
_CINT = ctypes.c_longlong

last_failure: str | None = None
"""Why the most recent :func:`bind_compiled` returned None (None after a success)."""
stats = {"compiled": 0, "loaded": 0, "rebuilt": 0}
"""Counters: shared objects built by this process, evaluators bound from an existing file, and
cached files found damaged (or unverified) and rebuilt."""
last_rebuild: str | None = None
"""The most recent damaged cache entry that was discarded and rebuilt, and why (None: none yet)."""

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


# ---------------------------------------------------------------------------------------------
# compiler and cache


def cache_dir() -> Path:
    """The cache root: ``$FLATMPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/flatmpc``, else ``~/.cache/flatmpc``."""
    env = os.environ.get("FLATMPC_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "flatmpc"


def find_compiler() -> tuple[list[str] | None, str]:
    """``(command, identity)`` of the C compiler, or ``(None, reason)`` when there is none.

    ``$CC`` when set (its first word must be an executable), else ``cc``, ``gcc``, ``clang`` on
    ``PATH``. ``identity`` is the command and the first line of ``--version`` (for the cache key).
    """
    return _find_compiler(os.environ.get("CC", ""), os.environ.get("PATH", ""))


@functools.lru_cache(maxsize=16)
def _find_compiler(cc_env: str, path_env: str) -> tuple[list[str] | None, str]:
    if cc_env.strip():
        argv = shlex.split(cc_env)
        exe = shutil.which(argv[0], path=path_env)
        if exe is None:
            return None, f"CC={cc_env!r} is not an executable"
        argv[0] = exe
    else:
        for name in ("cc", "gcc", "clang"):
            exe = shutil.which(name, path=path_env)
            if exe is not None:
                argv = [exe]
                break
        else:
            return None, "no C compiler (cc, gcc or clang) on PATH and CC is not set"
    try:
        out = subprocess.run([*argv, "--version"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError) as e:
        return None, f"the C compiler {shlex.join(argv)!r} cannot be run: {e}"
    if out.returncode != 0:
        return None, f"{shlex.join(argv)} --version failed: {out.stderr.strip()[:300]}"
    version = (out.stdout or out.stderr).strip().splitlines()
    return argv, shlex.join(argv) + " | " + (version[0] if version else "?")


def generate_source(f: ca.Function) -> str:
    """The C source compiled for ``f``: CodeGenerator output plus the binding layer."""
    cg = ca.CodeGenerator(_CG_NAME, _CG_OPTS)
    cg.add(f)
    slots = "\n".join(f"FLATMPC_SLOT({k})" for k in range(N_SLOTS))
    binding = _BINDING.replace("@NAME@", f.name()).replace("@NSLOT@", str(N_SLOTS)).replace("@SLOTS@", slots)
    return cg.dump() + binding


def _cache_key(source: str, identity: str) -> str:
    """The cache key of a source built by the compiler ``identity`` with :func:`cflags_for` its size."""
    flags = cflags_for(len(source.encode()))
    return hashlib.sha256("\0".join([source, identity, *flags]).encode()).hexdigest()[:32]


NOTE_COMPILE_S = 1.0
"""A compile estimated longer than this [s] is announced with a ``note:`` line (module docstring)."""


def compile_estimate(n_bytes: int) -> float:
    """Estimated wall time [s] to compile ``n_bytes`` of generated C with :func:`cflags_for` its size.

    At -O2, ``0.1 + 1e-3 * kB**1.5``: measured on the shared 2-core development machine at load ~4
    (6.8 kB in 0.2 s, 83 kB in 0.75 s, 331 kB in 6.0 s; GCC -O2 on CasADi output grows faster than
    linearly with the function's size); at -O1 (above :data:`LARGE_SOURCE_BYTES`) ``1 + 3.5e-3 * kB``
    (330 kB in 3.7 s, 1087 kB in 4.6 s at load ~2.8). An order of magnitude, not a promise.
    """
    n = max(int(n_bytes), 0)
    if n > LARGE_SOURCE_BYTES:
        return 1.0 + 3.5e-3 * n / 1e3
    return 0.1 + 1e-3 * (n / 1e3) ** 1.5


def _announce(what: str, source: str, root: Path) -> None:
    from flatmpc.notes import note

    n = len(source.encode())
    est = compile_estimate(n)
    if est > NOTE_COMPILE_S:
        note(f"compiling {what} ({n / 1e3:.0f} kB of C, about {est:.0f} s; once: cached in {root})")


def _build(source: str, compiler: list[str], identity: str, what: str = "generated C") -> tuple[Path, bool]:
    """Path of the shared object for ``source`` (built now unless cached) and whether it was cached.

    A cached file is used only when it matches its manifest (:mod:`flatmpc.compiled.cache`);
    a damaged or unverified one is discarded and rebuilt (the reason is kept in
    :data:`last_rebuild`). The compiler runs supervised, with a timeout, and an interrupted
    build leaves no ``build_*`` folder behind.
    """
    global last_rebuild
    key = _cache_key(source, identity)
    root = cache_dir() / "compiled"
    entry = CacheEntry(root, key)
    why = entry.verify()
    if why is None:
        return entry.so, True
    if entry.so.exists():
        last_rebuild = f"{entry.so}: {why}; rebuilt"
        stats["rebuilt"] += 1
        entry.discard()
    root.mkdir(parents=True, exist_ok=True)
    sweep_stale_builds(root)
    _announce(what, source, root)
    tmp = new_build_dir(root)
    try:
        c_file, tmp_so = tmp / f"fn_{key}.c", tmp / f"fn_{key}.so"
        c_file.write_text(source)
        cmd = [*compiler, *cflags_for(len(source.encode())), "-o", str(tmp_so), str(c_file), "-lm"]
        try:
            code, output = run_compiler(cmd, tmp)
        except CompilerTimeoutError as e:
            raise _BuildError(str(e), fix="") from e
        except (OSError, subprocess.SubprocessError) as e:
            raise _BuildError(f"running {shlex.join(cmd)} failed: {e}") from e
        if code != 0 or not tmp_so.is_file():
            raise _BuildError(f"{shlex.join(compiler)} failed (exit {code}): {output.strip()[-800:]}")
        entry.commit(tmp_so, c_file)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    stats["compiled"] += 1
    return entry.so, False


_COMPILER_FIX = (
    "Expected a working C compiler; install gcc (or clang), set CC to a compiler, set "
    "FLATMPC_CACHE_DIR to a writable directory if the cache is the problem, or use mode='buffer'."
)


class _BuildError(Exception):
    """The compiled path is unavailable; ``fix`` is what the user can do about it."""

    def __init__(self, message: str, fix: str = _COMPILER_FIX) -> None:
        super().__init__(message)
        self.fix = fix


# ---------------------------------------------------------------------------------------------
# loading and binding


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
_LOCK = threading.RLock()
# re-entrant: the garbage collector may run a bound evaluator's finalizer (_release, which takes the
# lock) inside _library on the same thread; a plain Lock deadlocked there (found by a new-user test)


def _discard(path: Path, why: str) -> None:
    """Forget a cached shared object that verified but failed to load, so it is rebuilt."""
    global last_rebuild
    last_rebuild = f"{path}: {why}; rebuilt"
    stats["rebuilt"] += 1
    CacheEntry(path.parent, path.stem[len("fn_"):]).discard()


def _library(path: Path) -> _Library:
    with _LOCK:
        lib = _LIBS.get(str(path))
        if lib is None:
            lib = _LIBS[str(path)] = _Library(path)
        return lib


def _release(lib: _Library, name: str, slot: int | None, mem: int) -> None:
    with _LOCK:
        if slot is not None:
            lib.lib.flatmpc_bind_slot(slot, None)
            lib.free.append(slot)
    getattr(lib.lib, f"{name}_release")(mem)
    getattr(lib.lib, f"{name}_decref")()


def _check_buffers(f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray]) -> None:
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


def bind_compiled(
    f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray], required: bool
) -> Callable[[], object] | None:
    """An evaluator of ``f`` compiled to C and bound to the given buffers (see module docstring).

    Returns None (and sets :data:`last_failure`) when compilation is unavailable and
    ``required`` is False; raises :class:`~flatmpc.errors.ConfigurationError` when it is True.
    """
    global last_failure
    ev, last_failure = bind_compiled_reason(f, args, ress, required)
    return ev


_LOCAL_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"[^"]+"[ \t]*$', re.MULTILINE)


def one_translation_unit(*texts: str) -> str:
    """C sources and headers joined into one translation unit: their ``#include "local.h"`` lines
    dropped (the caller passes every local file once, headers before their users; ``<system>``
    includes stay)."""
    return "\n".join(_LOCAL_INCLUDE.sub("", t) for t in texts)


_LOADED: dict[tuple[str, str], ctypes.PyDLL] = {}
"""Libraries loaded by :func:`load_library` in this process, by (cache folder, cache key)."""


def load_library(source: str, what: str) -> tuple[ctypes.PyDLL | None, str | None]:
    """A C source (one translation unit, libm only) compiled into the cache and loaded:
    ``(library, None)`` or ``(None, reason)``.

    The same cache, size cap, supervised compiler and flags as the generated Functions (module
    docstring, "Build and cache"), loaded with ``ctypes.PyDLL`` once per process (a later call with
    the same source returns the same handle without touching the cache); a cached file that fails
    to load is discarded and rebuilt once. ``what`` names the source in the reason. The caller
    binds the functions it needs.
    """
    try:
        compiler, identity = find_compiler()
        if compiler is None:
            raise _BuildError(identity)
        memo = (str(cache_dir()), _cache_key(source, identity))
        with _LOCK:
            lib = _LOADED.get(memo)
        if lib is not None:
            return lib, None
        cap = max_c_bytes()
        size = len(source.encode())
        if size > cap:
            raise _BuildError(f"the C source of {what} is {size / 1e6:.3g} MB, over the size cap of {cap / 1e6:g} MB "
                              "(FLATMPC_MAX_C_MB)", fix="")
        path, cached = _build(source, compiler, identity, what)
        try:
            lib = ctypes.PyDLL(str(path))
        except OSError as e:
            if not cached:
                raise _BuildError(f"cannot load the freshly built {path}: {e}") from e
            _discard(path, f"dlopen failed ({e})")
            path, _ = _build(source, compiler, identity, what)
            lib = ctypes.PyDLL(str(path))
    except _BuildError as e:
        return None, f"{what}: {e}"
    except OSError as e:
        return None, f"{what}: cannot build or load it under {cache_dir()}: {e}"
    with _LOCK:
        return _LOADED.setdefault(memo, lib), None


def bind_compiled_reason(
    f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray], required: bool
) -> tuple[Callable[[], object] | None, str | None]:
    """:func:`bind_compiled` returning ``(evaluator, None)`` or ``(None, reason)`` (thread-safe)."""
    _check_buffers(f, args, ress)
    try:
        compiler, identity = find_compiler()
        if compiler is None:
            raise _BuildError(identity)
        cap = max_c_bytes()
        try:
            check_estimate(f, cap)
            source = generate_source(f)
            check_source(f, source, cap)
        except CodeSizeError as e:
            raise _BuildError(str(e), fix="") from e
        except RuntimeError as e:
            reraise_interrupt(e)
            raise _BuildError(f"CasADi cannot generate C for {f.name()}: {str(e).strip()[:400]}") from e
        try:
            path, cached = _build(source, compiler, identity, f"CasADi Function {f.name()!r}")
        except OSError as e:
            raise _BuildError(f"cannot write the build cache under {cache_dir()}: {e}") from e
        try:
            lib = _library(path)
        except (OSError, AttributeError) as e:
            if not cached:
                raise _BuildError(f"cannot load the freshly built {path}: {e}") from e
            _discard(path, f"dlopen failed ({e})")
            path, cached = _build(source, compiler, identity, f"CasADi Function {f.name()!r}")
            try:
                lib = _library(path)
            except (OSError, AttributeError) as e2:
                raise _BuildError(f"cannot load {path} even after a rebuild: {e2}") from e2
    except _BuildError as e:
        reason = f"compiled mode unavailable for {f.name()}: {e}"
        if required:
            raise ConfigurationError(f"{reason}. {e.fix}".rstrip()) from e
        from flatmpc.notes import note

        cause = str(e)
        note(f"compiled code unavailable ({cause}); CasADi's own evaluation is used instead (the same results, "
             "slower)", key=cause.replace(f.name(), "").split(":", 1)[0])  # once per cause, not per Function
        return None, reason
    if cached:
        stats["loaded"] += 1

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
    with _LOCK:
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
    return ev, None
