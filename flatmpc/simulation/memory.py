"""The memory a closed-loop run will take, checked before its arrays are allocated.

Call contract
-------------
``check_memory(n_steps, system, controller, options)`` raises
:class:`~flatmpc.errors.ConfigurationError` with the estimate, the memory available and what
to do when the run's logs and disturbance tables would need more than :data:`MAX_FRACTION` of
the memory available now (``MemAvailable`` of ``/proc/meminfo``, else the free physical pages);
it returns the estimate [bytes] otherwise. When the available memory cannot be read, only the
estimate is returned. The memory available and the share are those of :mod:`flatmpc.resources`.

The estimate counts, per control step, the float64 arrays the simulator allocates (the sample
grid, the disturbance values and derivatives the controller and the plant's integration stages
see, the state, input, auxiliary-input, quantity, status and timing logs) and doubles it for
the result's copies and the temporaries of evaluating the road; it is an upper bound of the
simulator's own arrays, not of what a controller or a road allocates by itself.
"""

from __future__ import annotations

from flatmpc.errors import ConfigurationError
from flatmpc.resources import MAX_FRACTION, available_memory, check_fits, fmt_bytes

__all__ = ["MAX_FRACTION", "available_memory", "check_fits", "check_memory", "estimate_bytes"]


def estimate_bytes(n_steps: int, nx: int, nu: int, nd: int, nq: int, n_orders: int, n_stages: int) -> int:
    """Upper estimate [bytes] of the simulator's arrays for ``n_steps`` steps (module docstring)."""
    need = max(3, n_orders)
    per_step = (
        2 * nx + 3 * nu + nq + 3  # x log (and the controller's view), u / v logs, q, status, times, t
        + nd * (2 * need + 3 + n_orders)  # values + derivatives on the grid, the log's d, dbar
        + n_stages * (1 + 3 * nd)  # stage times and the stage disturbances of the integrator
    )
    return int(2 * 8 * per_step * (n_steps + 1))


def check_memory(n_steps: int, system: object, controller: object, options: object) -> int:
    """The estimate [bytes] after refusing a run that would not fit (module docstring)."""
    n_orders = int(getattr(controller, "n_dbar_orders", 3) or 0)
    n_stages = 4 * int(getattr(options, "substeps", 4) or 1)
    est = estimate_bytes(
        n_steps, int(system.nx), int(system.nu), int(system.nd),  # type: ignore[attr-defined]
        len(getattr(system, "quantities", ()) or ()), n_orders, n_stages,
    )
    avail = available_memory()
    if avail is not None and est > MAX_FRACTION * avail:
        raise ConfigurationError(
            f"simulate: {n_steps} control steps would need about {fmt_bytes(est)} of memory for the logs and the "
            f"disturbance tables, more than {MAX_FRACTION:.0%} of the {fmt_bytes(avail)} available now; nothing was "
            f"allocated. Expected at most about {int(n_steps * MAX_FRACTION * avail / est):d} steps: shorten the "
            "duration, raise the sample time, or split the run."
        )
    return est

