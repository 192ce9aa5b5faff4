"""Progress of a long closed loop: what :func:`~flatmpc.simulation.simulate` reports while it runs.

Call contract
-------------
``simulate(..., progress=callback)`` calls ``callback(LoopProgress(...))`` once the loop has run
:data:`FIRST_REPORT` seconds of wall time, then every :data:`REPORT_EVERY` seconds, and never for
a loop that ends before that: a run of a fast controller prints nothing. The check costs one
comparison per step (the step's end time is already measured for its timing), no allocation.
``LoopProgress.text()`` says where the run stands, ``line(name)`` the same after the run's name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["FIRST_REPORT", "REPORT_EVERY", "LoopProgress", "ProgressCallback"]

FIRST_REPORT = 10.0
"""Wall time [s] after which a running loop first reports its progress."""
REPORT_EVERY = 15.0
"""Wall time [s] between two reports after the first."""


@dataclass(frozen=True)
class LoopProgress:
    """Where a running closed loop stands.

    Attributes
    ----------
    step : int
        Steps done (1 .. steps).
    steps : int
        Steps of the whole run.
    Ts : float
        Sample time [s].
    elapsed : float
        Wall time since the loop started [s].
    slowest : float
        The slowest controller step so far [s].
    slowest_step : int
        Its index (0-based).
    """

    step: int
    steps: int
    Ts: float
    elapsed: float
    slowest: float
    slowest_step: int

    @property
    def remaining(self) -> float:
        """Wall time the rest of the run takes at the pace so far [s]."""
        return self.elapsed / self.step * (self.steps - self.step) if self.step else float("nan")

    def text(self) -> str:
        """Where the run stands, e.g. ``step 120 of 300 (t = 2.4 s), 62 s so far, about 93 s left; slowest
        step 8.62 s (t = 0.9 s)``."""
        return (f"step {self.step} of {self.steps} (t = {self.step * self.Ts:.4g} s), {self.elapsed:.0f} s so "
                f"far, about {self.remaining:.0f} s left; slowest step {self.slowest:.3g} s "
                f"(t = {self.slowest_step * self.Ts:.4g} s)")

    def line(self, name: str) -> str:
        """:meth:`text` after the run's name (the command line's line)."""
        return f"{name}: {self.text()}"


ProgressCallback = Callable[[LoopProgress], None]
"""What ``simulate(progress=...)`` calls with each report."""
