"""The C toolchain of the compiled layer: the compiler, its flags, the cache folder, how long a build takes.

Call contract
-------------
``find_compiler() -> (command, identity)``
    ``$CC`` when set (split like a shell word list, used as given, never silently replaced), else
    the first of ``cc``, ``gcc``, ``clang`` on ``PATH``; ``(None, reason)`` when there is none.
    ``identity`` is the command and the first line of its ``--version`` (part of every cache key).
``cflags_for(n_bytes) -> flags``
    The flags a library whose whole source has ``n_bytes`` is built with (-O2, -O1 above
    :data:`LARGE_SOURCE_BYTES`); every part of one library (its separately cached objects,
    :mod:`flatmpc.compiled.objects`, included) is built with the same flags.
``cache_dir() -> Path``
    ``$FLATMPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/flatmpc``, else ``~/.cache/flatmpc``.
``compile_jobs() -> int``
    How many compiler processes one build may run at once: ``$FLATMPC_CC_JOBS`` when set (>= 1),
    else the CPUs this process may use.
``compile_estimate(n_bytes, flags=None) -> seconds``
    An order of magnitude of one compile, for the ``note:`` line of a long build.
"""

from __future__ import annotations

import functools
import os
import shlex
import shutil
import subprocess
from pathlib import Path

from flatmpc.errors import ConfigurationError

__all__ = ["CFLAGS", "ENV_JOBS", "LARGE_SOURCE_BYTES", "cache_dir", "cflags_for", "compile_estimate", "compile_jobs",
           "find_compiler"]

CFLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared")
"""Compiler flags of a source up to :data:`LARGE_SOURCE_BYTES` (part of the cache key)."""
LARGE_SOURCE_BYTES = 100_000
"""A larger source is built at ``-O1`` (:func:`cflags_for`)."""
ENV_JOBS = "FLATMPC_CC_JOBS"


def cflags_for(n_bytes: int) -> tuple[str, ...]:
    """The flags a source of ``n_bytes`` is built with: :data:`CFLAGS`, ``-O1`` above :data:`LARGE_SOURCE_BYTES`.

    GCC's -O2 grows much faster than linearly on CasADi's long straight-line functions: measured on
    the shared 2-core AMD EPYC machine (load ~2.8), a 1.09 MB MPC-DF step function compiles in 44.8 s at -O2
    and 4.6 s at -O1, and runs 3 % slower at -O1 (151.6 against 156.8 us per evaluation; -O0:
    2.1 s and 183.4 us); at 330 kB, 5.5 s against 3.7 s; at 120 kB (the quarter car's hold exponential over
    200 stages) 1.18 s against 0.87 s at load ~0.8, the same evaluation time (0.92-1.04 ms either way, load 5).
    Below 100 kB -O2 costs well under a second.
    """
    if n_bytes > LARGE_SOURCE_BYTES:
        return ("-O1", *CFLAGS[1:])
    return CFLAGS


def cache_dir() -> Path:
    """The cache root: ``$FLATMPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/flatmpc``, else ``~/.cache/flatmpc``."""
    env = os.environ.get("FLATMPC_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "flatmpc"


def compile_jobs() -> int:
    """Compiler processes one build may run at once (module docstring).

    Raises
    ------
    ConfigurationError
        ``$FLATMPC_CC_JOBS`` is set to something other than a whole number >= 1.
    """
    text = os.environ.get(ENV_JOBS, "").strip()
    if text:
        if not text.isdigit() or int(text) < 1:
            raise ConfigurationError(f"{ENV_JOBS} must be a whole number of compiler processes >= 1, received "
                                     f"{text!r}; set it to e.g. 2 or unset it (default: the CPUs available).")
        return int(text)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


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


def compile_estimate(n_bytes: int, flags: tuple[str, ...] | None = None) -> float:
    """Estimated wall time [s] to compile ``n_bytes`` of generated C with ``flags`` (default
    :func:`cflags_for` its size; a part of a larger library is built with the library's flags).

    At -O2, ``0.1 + 1e-3 * kB**1.5``: measured on the shared 2-core development machine at load ~4
    (6.8 kB in 0.2 s, 83 kB in 0.75 s, 331 kB in 6.0 s; GCC -O2 on CasADi output grows faster than
    linearly with the function's size); at -O1 (above :data:`LARGE_SOURCE_BYTES`) ``1 + 3.5e-3 * kB``
    (120 kB in 0.9 s at load ~0.8, 330 kB in 3.7 s, 1087 kB in 4.6 s at load ~2.8). An order of magnitude,
    not a promise.
    """
    n = max(int(n_bytes), 0)
    if "-O1" in (cflags_for(n) if flags is None else flags):
        return 1.0 + 3.5e-3 * n / 1e3
    return 0.1 + 1e-3 * (n / 1e3) ** 1.5
