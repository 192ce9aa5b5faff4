"""The machine's resources a run may plan to use: memory available now, and a check against it.

Call contract
-------------
``available_memory() -> int | None``
    Bytes available now (``MemAvailable`` of ``/proc/meminfo``, else the free physical pages),
    None when it cannot be read.
``check_fits(what, est, todo) -> int``
    ``est`` [bytes] after raising :class:`~flatmpc.errors.ConfigurationError` when it exceeds
    :data:`MAX_FRACTION` of the memory available: the message says ``what`` would need about
    ``est``, the memory available, that nothing was allocated, and ``todo``. When the memory
    available cannot be read, nothing is refused.
"""

from __future__ import annotations

import os

from flatmpc.errors import ConfigurationError

__all__ = ["MAX_FRACTION", "available_memory", "check_fits", "fmt_bytes"]

MAX_FRACTION = 0.5
"""A run may plan at most this fraction of the memory available when it starts."""


def available_memory() -> int | None:
    """Bytes of memory available now (``MemAvailable``), or None when it cannot be read."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def fmt_bytes(n: float) -> str:
    """``n`` bytes in B, KB, MB, GB or TB (binary multiples)."""
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} TB"


def check_fits(what: str, est: int, todo: str) -> int:
    """``est`` [bytes] after refusing it when it exceeds :data:`MAX_FRACTION` of the memory available."""
    avail = available_memory()
    if avail is not None and est > MAX_FRACTION * avail:
        raise ConfigurationError(
            f"{what} would need about {fmt_bytes(est)} of memory, more than {MAX_FRACTION:.0%} of the "
            f"{fmt_bytes(avail)} available now; nothing was allocated. {todo}"
        )
    return est
