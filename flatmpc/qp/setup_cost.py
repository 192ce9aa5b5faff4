"""What setting up a dense QP will cost, said or refused before the backend starts.

A dense backend factors the n x n Hessian and forms the m x n rows against it at setup (DAQP:
``R^-T A'``; ProxSuite: its KKT system), about ``n^3 / 3 + m n^2`` floating-point operations
and ``8 (n^2 + 2 m n)`` bytes beside the problem's own arrays. At MPC horizons of a few
thousand samples that is minutes and gigabytes, spent silently inside the backend's C code.

Call contract
-------------
``check_qp_setup(n, m, backend, what="") -> float`` returns the estimated setup time [s] after

* refusing (:class:`~flatmpc.errors.ConfigurationError`, nothing allocated by the backend)
  a setup whose memory exceeds the share of the memory available
  (:func:`flatmpc.resources.check_fits`) or whose estimated time exceeds
  :func:`max_setup_seconds` (``$FLATMPC_MAX_SETUP_S``, default :data:`DEFAULT_MAX_SETUP_S`);
* saying it (:func:`flatmpc.notes.note`, once per size) when it exceeds
  :data:`NOTE_SECONDS`: ``note: setting up the QP of <what> (n variables, m rows, backend)
  takes about T s``.

The rates in :data:`RATES` were measured on a 2-core development machine (``make_qp_solver``
on random dense QPs: DAQP 2.5 GFlop/s at n = 1200, m = 2000 and 0.7 GFlop/s at n = 2400,
m = 4800; ProxSuite 8 GFlop/s at n = 1200, m = 2000). Beyond the cache the rate falls about as
1/n, so the rate used is ``peak * min(1, knee / n)``; the estimate is an order of magnitude,
not a promise.
"""

from __future__ import annotations

import math
import os

from flatmpc.errors import ConfigurationError
from flatmpc.notes import note

__all__ = ["DEFAULT_MAX_SETUP_S", "ENV_MAX_SETUP_S", "NOTE_SECONDS", "RATES", "check_qp_setup", "max_setup_seconds",
           "setup_estimate"]

RATES = {"daqp": (2.5e9, 672), "proxsuite": (8e9, 1200), "boxqp": (2e9, 1000)}
"""(peak rate [flop/s], knee n) per backend (module docstring); others: :data:`DEFAULT_RATE`."""
DEFAULT_RATE = (1e9, 1000)
NOTE_SECONDS = 5.0
"""A setup estimated longer than this is announced with its estimate [s]."""
DEFAULT_MAX_SETUP_S = 120.0
"""A setup estimated longer than this is refused [s] unless ``$FLATMPC_MAX_SETUP_S`` raises it: an
MPC whose QP takes minutes to set up takes seconds per step, far from any sample time."""
ENV_MAX_SETUP_S = "FLATMPC_MAX_SETUP_S"


def max_setup_seconds() -> float:
    """The cap [s]: ``$FLATMPC_MAX_SETUP_S`` when set, else :data:`DEFAULT_MAX_SETUP_S`."""
    text = os.environ.get(ENV_MAX_SETUP_S, "").strip()
    if not text:
        return DEFAULT_MAX_SETUP_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0 or math.isnan(value):
        raise ConfigurationError(f"{ENV_MAX_SETUP_S} must be a number of seconds > 0 (inf: no cap), received "
                                 f"{text!r}; set it to e.g. {DEFAULT_MAX_SETUP_S:g} (the default) or unset it.")
    return value


def setup_estimate(n: int, m: int, backend: str) -> tuple[float, int]:
    """(seconds, bytes) of setting up a dense QP of n variables and m rows (module docstring)."""
    flops = n**3 / 3.0 + m * float(n) ** 2
    peak, knee = RATES.get(backend, DEFAULT_RATE)
    return flops / (peak * min(1.0, knee / max(n, 1))), int(8 * (n * n + 2 * m * n))


def check_qp_setup(n: int, m: int, backend: str, what: str = "") -> float:
    """The estimated setup time [s] after refusing or announcing a long one (module docstring)."""
    from flatmpc.resources import check_fits

    seconds, nbytes = setup_estimate(int(n), int(m), backend)
    of = f" of {what}" if what else ""
    size = f"{n} variables, {m} rows, {backend}"
    fix = ("Shorten the horizon (Np) or drop limits that become QP rows; "
           f"{ENV_MAX_SETUP_S} (seconds) raises the time cap.")
    check_fits(f"setting up the QP{of} ({size})", nbytes, fix)
    cap = max_setup_seconds()
    if seconds > cap:
        raise ConfigurationError(
            f"setting up the QP{of} ({size}) would take about {_fmt(seconds)} (~{n**3 / 3 + m * n * n:.2g} flop), "
            f"over the cap of {_fmt(cap)}; nothing was set up. {fix}"
        )
    if seconds > NOTE_SECONDS:
        note(f"setting up the QP{of} ({size}) takes about {_fmt(seconds)}")
    return seconds


def _fmt(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.3g} s"
    if seconds < 7200:
        return f"{seconds / 60:.3g} min"
    return f"{seconds / 3600:.3g} h"
