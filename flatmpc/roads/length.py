"""A road's natural length: the simulated time that reaches all of its events and lets them settle.

Call contract
-------------
``natural_duration(road) -> float | None``
    ``support[1] + SETTLE_S`` [s] for a road with a finite ``support`` (the interval outside which
    it is flat or holds its end value: the paper road's bump and pothole end at 11.5 s, so 14 s,
    the paper's own duration); None for a road without one (zero, a custom Disturbance).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["SETTLE_S", "natural_duration"]

SETTLE_S = 2.5
"""Time after a road's last event [s] for the closed loop to settle (the paper's 14 s = 11.5 s + 2.5 s)."""


def natural_duration(road: Any) -> float | None:
    """The road's natural length [s] (module docstring), or None when it has no bounded support."""
    try:
        support = road.support
        end = float(support[1])
    except (AttributeError, TypeError, ValueError, IndexError):
        return None
    if not (math.isfinite(end) and end > 0):
        return None
    return end + SETTLE_S
