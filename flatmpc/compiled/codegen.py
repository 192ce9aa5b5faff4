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
(:mod:`flatmpc.compiled.cache`); a build the timeout stopped is recorded (``fn_<sha256>.timeout``, the
seconds it was given) and not started again while ``$FLATMPC_CC_TIMEOUT`` is at most that: each later
run fails at once with the same reason, instead of running the compiler for the whole timeout again.
The compiler is ``$CC`` when set (split like a shell word list,
used as given, never silently replaced), else the first of ``cc``, ``gcc``, ``clang`` on
``PATH``; flags :func:`cflags_for` the source's size (-O2, -O1 for a large one; the toolchain is
:mod:`flatmpc.compiled.toolchain`). Texts a library shares with others (the vendored DAQP) may be
marked as separate objects (:mod:`flatmpc.compiled.objects`): they are cached as objects of their
own and linked in, compiled alongside the rest up to ``$FLATMPC_CC_JOBS`` (default: the CPUs)
at once. A build whose estimated compile time (:func:`compile_estimate`) exceeds
:data:`NOTE_COMPILE_S` is announced first, once, as
``note: compiling <what> (<size> of C, about <T> s; cached in <folder>)``, T scaled by the load per CPU
when the machine is busy (and the load named)
(:func:`flatmpc.notes.note`, whose sink a caller may replace); a cached load says nothing.
:func:`bind_compiled_later` starts the compile in the background instead
(:mod:`flatmpc.compiled.deferred`).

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
import hashlib
import os
import shlex
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

from flatmpc.compiled.binding import _LIBS, LOCK, N_SLOTS, check_buffers, evaluator, generate_source, library  # noqa: F401 (_LIBS: the loaded libraries, inspected by tests)
from flatmpc.compiled.cache import (
    ENV_TIMEOUT,
    CacheEntry,
    CompilerTimeoutError,
    compiler_timeout,
    new_build_dir,
    sweep_stale_builds,
)
from flatmpc.compiled.objects import CompileFailedError, build_shared, one_translation_unit
from flatmpc.compiled.size_cap import CodeSizeError, check_estimate, check_source, max_c_bytes
from flatmpc.compiled.toolchain import (
    CFLAGS,
    LARGE_SOURCE_BYTES,
    cache_dir,
    cflags_for,
    compile_estimate,
    compile_jobs,
    find_compiler,
)
from flatmpc.errors import ConfigurationError, reraise_interrupt

__all__ = [
    "CFLAGS",
    "LARGE_SOURCE_BYTES",
    "N_SLOTS",
    "bind_compiled",
    "bind_compiled_later",
    "bind_compiled_reason",
    "build_log",
    "cache_dir",
    "cflags_for",
    "find_compiler",
    "generate_source",
    "last_failure",
    "load_library",
    "one_translation_unit",
    "stats",
]

last_failure: str | None = None
"""Why the most recent :func:`bind_compiled` returned None (None after a success)."""
stats = {"compiled": 0, "loaded": 0, "rebuilt": 0, "objects": 0}
"""Counters: shared objects built by this process, evaluators bound from an existing file,
cached files found damaged (or unverified) and rebuilt, and separate objects compiled
(:mod:`flatmpc.compiled.objects`)."""
last_rebuild: str | None = None
"""The most recent damaged cache entry that was discarded and rebuilt, and why (None: none yet)."""
build_log: list[dict] = []
"""The builds of this process, oldest first (at most :data:`BUILD_LOG_SIZE`): ``what``, ``bytes``
(the whole source), ``seconds`` (wall, compiler calls and link), ``objects_compiled`` (separate
objects built; the others came from the cache), ``thread`` (a background build's pool thread)."""
BUILD_LOG_SIZE = 200

# ---------------------------------------------------------------------------------------------
# compiler and cache


def _cache_key(source: str, identity: str) -> str:
    """The cache key of a source built by the compiler ``identity`` with :func:`cflags_for` its size."""
    flags = cflags_for(len(source.encode()))
    return hashlib.sha256("\0".join([source, identity, *flags]).encode()).hexdigest()[:32]


NOTE_COMPILE_S = 1.0
"""A compile estimated longer than this [s] is announced with a ``note:`` line (module docstring)."""


def _announce(what: str, sizes: list[int], flags: tuple[str, ...], jobs: int, root: Path) -> None:
    """The ``note:`` line of a build whose compiles (``sizes`` [bytes], ``jobs`` at once) take long."""
    from flatmpc.notes import note

    each = [compile_estimate(n, flags) for n in sizes]
    est = max(max(each, default=0.0), sum(each) / max(1, min(jobs, len(sizes))))
    load, cpus = _load()
    busy = max(1.0, load / cpus)  # the compilers share the CPUs with what already runs
    if est > NOTE_COMPILE_S:  # what is announced does not depend on the load, only the time it states
        at = f" at this load ({load:.1f} on {cpus} CPUs)" if busy >= 1.5 else ""
        note(f"compiling {what} ({sum(sizes) / 1e3:.0f} kB of C, about {est * busy:.0f} s{at}; once: cached "
             f"in {root})")


def _load() -> tuple[float, int]:
    """The 1-minute load average and the CPUs (0 load where the platform has no load average)."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        load = 0.0
    return load, os.cpu_count() or 1


def _build(source: str, compiler: list[str], identity: str, what: str = "generated C") -> tuple[Path, bool]:
    """Path of the shared object for ``source`` (built now unless cached) and whether it was cached.

    A cached file is used only when it matches its manifest (:mod:`flatmpc.compiled.cache`);
    a damaged or unverified one is discarded and rebuilt (the reason is kept in
    :data:`last_rebuild`). The compiler runs supervised, with a timeout, and an interrupted
    build leaves no ``build_*`` folder behind. Texts marked as separate objects
    (:mod:`flatmpc.compiled.objects`) come from the object cache or are compiled alongside the
    rest, up to :func:`~flatmpc.compiled.toolchain.compile_jobs` compilers at once.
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
    limit = compiler_timeout()
    earlier = _timed_out_before(root, key)
    if earlier is not None and earlier >= limit:
        raise _BuildError(
            f"the C compiler ran longer than {earlier:g} s on this source in an earlier run and was stopped, so it "
            f"is not started again at a timeout of {limit:g} s; raise {ENV_TIMEOUT} above {earlier:g} (seconds) to "
            "try again, or use the buffer mode",
            fix="",
        )
    sweep_stale_builds(root)
    flags = cflags_for(len(source.encode()))
    jobs = compile_jobs()
    t0 = time.perf_counter()
    tmp = new_build_dir(root)
    try:
        name = f"fn_{key}.so"
        try:
            n_objects = build_shared(source, compiler, identity, flags, tmp, root, name, jobs, limit,
                                     announce=lambda sizes: _announce(what, sizes, flags, jobs, root))
        except CompilerTimeoutError as e:
            _record_timeout(root, key, limit)
            raise _BuildError(str(e), fix="") from e
        except CompileFailedError as e:
            raise _BuildError(f"{shlex.join(compiler)} failed (exit {e.code}): {e.output.strip()[-800:]}") from e
        except (OSError, subprocess.SubprocessError) as e:
            raise _BuildError(f"running {shlex.join(compiler)} failed: {e}") from e
        entry.commit(tmp / name, tmp / f"fn_{key}.c")
        _timeout_marker(root, key).unlink(missing_ok=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    stats["compiled"] += 1
    stats["objects"] += n_objects
    build_log.append({"what": what, "bytes": len(source.encode()), "seconds": time.perf_counter() - t0,
                      "objects_compiled": n_objects, "thread": threading.current_thread().name})
    del build_log[:-BUILD_LOG_SIZE]
    return entry.so, False


def _timeout_marker(root: Path, key: str) -> Path:
    """The file that records a build of ``fn_<key>`` stopped by the compiler timeout (its seconds, as text)."""
    return root / f"fn_{key}.timeout"


def _timed_out_before(root: Path, key: str) -> float | None:
    """The timeout [s] at which an earlier build of ``fn_<key>`` was stopped, None when none was (or unreadable)."""
    try:
        value = float(_timeout_marker(root, key).read_text().strip())
    except (OSError, ValueError):
        return None
    return value if value > 0 else None


def _record_timeout(root: Path, key: str, limit: float) -> None:
    """Remember that a build of ``fn_<key>`` ran past ``limit`` seconds (temp file + rename; best effort)."""
    marker = _timeout_marker(root, key)
    tmp = marker.with_name(f".{marker.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(f"{limit:g}\n")
        os.replace(tmp, marker)
    except OSError:
        tmp.unlink(missing_ok=True)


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


def _discard(path: Path, why: str) -> None:
    """Forget a cached shared object that verified but failed to load, so it is rebuilt."""
    global last_rebuild
    last_rebuild = f"{path}: {why}; rebuilt"
    stats["rebuilt"] += 1
    CacheEntry(path.parent, path.stem[len("fn_"):]).discard()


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


_LOADED: dict[tuple[str, str], ctypes.PyDLL] = {}
"""Libraries loaded by :func:`load_library` in this process, by (cache folder, cache key)."""


def load_library(source: str, what: str) -> tuple[ctypes.PyDLL | None, str | None]:
    """A C source (one translation unit, libm only) compiled into the cache and loaded:
    ``(library, None)`` or ``(None, reason)``. Texts of it marked as separate objects
    (:mod:`flatmpc.compiled.objects`, e.g. the vendored DAQP) are linked from the object cache.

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
        with LOCK:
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
    with LOCK:
        return _LOADED.setdefault(memo, lib), None


def bind_compiled_reason(
    f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray], required: bool
) -> tuple[Callable[[], object] | None, str | None]:
    """:func:`bind_compiled` returning ``(evaluator, None)`` or ``(None, reason)`` (thread-safe)."""
    check_buffers(f, args, ress)
    try:
        job = _prepare(f)
        return _bind_built(f, args, ress, job, *_build_job(job)), None
    except _BuildError as e:
        return _unavailable(f, e, required)


def bind_compiled_later(f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray]) -> object:
    """:func:`bind_compiled_reason` (not required) whose compile, when one is needed, runs in the background:
    ``(evaluator, None)`` or ``(None, reason)`` when nothing must be compiled (a cached build, or no
    build possible), else a :class:`flatmpc.compiled.deferred.Pending` whose ``result()`` is that pair."""
    from flatmpc.compiled import deferred

    check_buffers(f, args, ress)
    try:
        job = _prepare(f)
        entry = CacheEntry(cache_dir() / "compiled", _cache_key(job[0], job[2]))
        if entry.verify() is None:
            return _bind_built(f, args, ress, job, *_build_job(job)), None
    except _BuildError as e:
        return _unavailable(f, e, False)

    def finish(outcome: tuple[Path, bool] | BaseException) -> tuple[Callable[[], object] | None, str | None]:
        try:
            if isinstance(outcome, _BuildError):
                raise outcome
            path, cached = _build_job(job) if isinstance(outcome, BaseException) else outcome
            return _bind_built(f, args, ress, job, path, cached), None
        except _BuildError as e:
            return _unavailable(f, e, False)

    return deferred.submit(str(entry.so), lambda: _build_job(job), finish)


def _prepare(f: ca.Function) -> tuple[str, list[str], str, str]:
    """``(source, compiler, identity, what)`` of a Function's build, or :class:`_BuildError`."""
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
        raise _BuildError(f"CasADi cannot generate C for {f.name()}: {str(e).strip()[:400]}",
                          fix="Use fast_mode='buffer' (CasADi's own evaluation), or give the model maps without a "
                          "rootfinder (closed-form expressions).") from e
    return source, compiler, identity, f"CasADi Function {f.name()!r}"


def _build_job(job: tuple[str, list[str], str, str]) -> tuple[Path, bool]:
    try:
        return _build(*job)
    except OSError as e:
        raise _BuildError(f"cannot write the build cache under {cache_dir()}: {e}") from e


def _unavailable(f: ca.Function, e: _BuildError, required: bool) -> tuple[None, str]:
    """``(None, reason)`` of a failed build after its ``note:`` line, or ConfigurationError when required."""
    reason = f"compiled mode unavailable for {f.name()}: {e}"
    if required:
        raise ConfigurationError(f"{reason}. {e.fix}".rstrip()) from e
    from flatmpc.notes import note

    cause = str(e)
    note(f"compiled code unavailable ({cause}); CasADi's own evaluation is used instead (the same results, "
         "slower)", key=cause.replace(f.name(), "").split(":", 1)[0])  # once per cause, not per Function
    return None, reason


def _bind_built(f: ca.Function, args: list[np.ndarray], ress: list[np.ndarray], job: tuple[str, list[str], str, str],
                path: Path, cached: bool) -> Callable[[], object]:
    """The evaluator of a built shared object (a cached one that fails to load is rebuilt once)."""
    try:
        lib = library(path)
    except (OSError, AttributeError) as e:
        if not cached:
            raise _BuildError(f"cannot load the freshly built {path}: {e}") from e
        _discard(path, f"dlopen failed ({e})")
        path, cached = _build_job(job)
        try:
            lib = library(path)
        except (OSError, AttributeError) as e2:
            raise _BuildError(f"cannot load {path} even after a rebuild: {e2}") from e2
    if cached:
        stats["loaded"] += 1

    return evaluator(lib, f, args, ress, path, cached)
