"""flatmpc.compiled: CasADi Functions on the hot path with preallocated buffers.

:class:`FastFunction` (``mode="auto" | "buffer" | "compiled"``; the environment variable
``FLATMPC_FAST_MODE`` overrides ``"auto"``) and, underneath it, :func:`bind_compiled`, which
generates C, compiles it once with the system's C compiler (``$CC``, else ``cc``/``gcc``/``clang``),
caches the shared object under ``$FLATMPC_CACHE_DIR`` (else ``$XDG_CACHE_HOME/flatmpc`` or
``~/.cache/flatmpc``) and calls it through ctypes. :func:`concurrent_builds` lets a constructor
that builds several FastFunctions compile them in the background, up to ``$FLATMPC_CC_JOBS``
(default: the CPUs) at once.
"""

from flatmpc.compiled.codegen import bind_compiled, cache_dir, find_compiler
from flatmpc.compiled.deferred import concurrent_builds
from flatmpc.compiled.fast import FastFunction, FastMode

__all__ = ["FastFunction", "FastMode", "bind_compiled", "cache_dir", "concurrent_builds", "find_compiler"]
