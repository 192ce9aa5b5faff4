"""The cap on the size of the C source generated for one compiled CasADi Function.

Call contract
-------------
``max_c_bytes() -> int``
    The cap [bytes]: ``$FLATMPC_MAX_C_MB`` megabytes (1 MB = 10**6 bytes) when set, else
    :data:`DEFAULT_MAX_C_MB`. A value that is not a finite number > 0 raises
    :class:`~flatmpc.errors.ConfigurationError` naming the variable and the value received.
``check_estimate(f, cap)``
    Before any code is generated: raises :class:`CodeSizeError` when ``f`` is an SX Function
    whose C source is certain to exceed ``cap`` bytes, i.e. ``f.n_instructions()`` times
    :data:`MIN_BYTES_PER_INSTRUCTION` is larger. Each SX instruction becomes at least one C
    statement (``a12=(a3+a7);`` is 12 bytes, the shortest kind; measured 13-34 bytes per
    instruction over flatmpc's generated functions and synthetic ones), so this lower bound never
    refuses a source that would fit; it only spares CasADi writing a gigantic one. MX Functions
    are not estimated (their instruction count says nothing about the code size).
``check_source(f, source, cap)``
    After generation: raises :class:`CodeSizeError` when ``source`` (UTF-8) has more than
    ``cap`` bytes.

The messages name the Function, its (estimated) size in MB, the cap and the fix (raise
``FLATMPC_MAX_C_MB``, or ``mode='buffer'``). :mod:`flatmpc.compiled.codegen` turns a
:class:`CodeSizeError` into a failed build: ``FastFunction(mode="auto")`` falls back to the
buffer mode with the message in ``fallback_reason``, ``mode="compiled"`` raises
:class:`~flatmpc.errors.ConfigurationError`. The cap applies whether or not a cached build of
the source exists, so the mode used never depends on the state of the cache.

Why the default: the C the project generates (measured 2026-12-15 on the quarter car's MPC-DF,
package layout, source length at generation) is at most 0.14 MB at Np = 20, 3.1 MB at Np = 100
and 12.4 MB at Np = 200 (the ``highway_bump`` scenario's step function, which grows about as
Np**2; the unconstrained default scenario's is 0.05 / 0.80 / 3.1 MB at Np = 20 / 100 / 200),
and 6-7 kB for the model maps (``benchmarks/bench_build_np.py`` reports these sizes per
build). :data:`DEFAULT_MAX_C_MB` = 64 MB is five times the largest of them; the cap guards
against builds such as the 317 MB file (10.7 GB compiler, > 10 min) an earlier code generator
produced at Np = 2000.
"""

from __future__ import annotations

import math
import os

import casadi as ca

from flatmpc.errors import ConfigurationError

__all__ = [
    "DEFAULT_MAX_C_MB",
    "ENV_MAX_C_MB",
    "MIN_BYTES_PER_INSTRUCTION",
    "CodeSizeError",
    "check_estimate",
    "check_source",
    "max_c_bytes",
]

DEFAULT_MAX_C_MB = 64.0
"""Default cap on one generated C source [MB, 10**6 bytes] (see the module docstring)."""
ENV_MAX_C_MB = "FLATMPC_MAX_C_MB"
MIN_BYTES_PER_INSTRUCTION = 8
"""Lower bound of the C bytes one SX instruction generates (measured minimum 13)."""
_MB = 1e6


class CodeSizeError(Exception):
    """The C source of a Function is (or would be) larger than the cap."""


def max_c_bytes() -> int:
    """The cap [bytes]: ``$FLATMPC_MAX_C_MB`` MB when set, else :data:`DEFAULT_MAX_C_MB` MB.

    Raises
    ------
    ConfigurationError
        The variable is set to something other than a finite number > 0.
    """
    text = os.environ.get(ENV_MAX_C_MB, "").strip()
    if not text:
        return int(DEFAULT_MAX_C_MB * _MB)
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value > 0 and math.isfinite(value)):
        raise ConfigurationError(
            f"{ENV_MAX_C_MB} must be a number of megabytes > 0, received {text!r}; set it to e.g. "
            f"{DEFAULT_MAX_C_MB:g} (the default) or unset it."
        )
    return max(int(value * _MB), 1)


def _fix(cap: int) -> str:
    return (
        f"expected at most the size cap of {cap / _MB:g} MB; set {ENV_MAX_C_MB} (megabytes) above "
        "that to raise the cap, or use mode='buffer' (CasADi's own evaluation, no compiler)"
    )


def check_estimate(f: ca.Function, cap: int) -> None:
    """Raise :class:`CodeSizeError` when ``f``'s C source is certain to exceed ``cap`` bytes."""
    if not f.is_a("SXFunction"):
        return
    n = int(f.n_instructions())
    floor = n * MIN_BYTES_PER_INSTRUCTION
    if floor > cap:
        raise CodeSizeError(
            f"the C source of {f.name()} would be at least {floor / _MB:.3g} MB ({n} SX instructions "
            f"x {MIN_BYTES_PER_INSTRUCTION} bytes), so it is not generated; {_fix(cap)}"
        )


def check_source(f: ca.Function, source: str, cap: int) -> None:
    """Raise :class:`CodeSizeError` when ``source`` has more than ``cap`` bytes."""
    size = len(source.encode())
    if size > cap:
        raise CodeSizeError(
            f"the generated C source of {f.name()} is {size / _MB:.3g} MB, so it is not compiled; "
            f"{_fix(cap)}"
        )
