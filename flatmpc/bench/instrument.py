"""The bench's view of one controller: its own per-step figures copied after each step, what it runs on.

:class:`Instrumented` wraps a controller for a row's run 0 (protocol item 3 of
:mod:`flatmpc.bench.runner`): after each ``step`` it copies MPC-DF's ``timing`` breakdown and
NMPC's ``last_solver_time`` / ``last_iterations``, and stops the run with
:class:`OverBudgetError` once it has taken longer than the row's budget. :func:`fast_mode_of`
and :func:`backend_of` name the FastFunction mode and the QP backend (or NLP solver) a
controller's step uses, for the report.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from flatmpc.controllers.base import Controller, StepStatus

__all__ = ["BREAKDOWN_NAMES", "Instrumented", "OverBudgetError", "backend_of", "fast_mode_of"]

BREAKDOWN_NAMES: tuple[str, ...] = ("map", "g_update", "solve", "input_map")
"""Names of MPC-DF's ``timing`` entries (module :mod:`flatmpc.controllers.mpc_df`)."""


class Instrumented:
    """A controller wrapper that copies the controller's own per-step figures after each step."""

    def __init__(self, ctrl: Controller, n_steps: int, budget: float | None = None) -> None:
        self.inner = ctrl
        self.budget = budget
        self._t0: float | None = None
        self.name = ctrl.name
        self.n_preview = ctrl.n_preview
        self.n_dbar_orders = ctrl.n_dbar_orders
        self.flat_input_hold = bool(getattr(ctrl, "flat_input_hold", False))
        if getattr(ctrl, "maps", None) is not None:  # the loop's step-0 warning on maps that failed verification
            self.maps = ctrl.maps
        tm = getattr(ctrl, "timing", None)
        self.parts = int(tm.size) if isinstance(tm, np.ndarray) and tm.ndim == 1 else 0
        names = tuple(getattr(ctrl, "timing_names", ()) or ())
        if len(names) != self.parts:
            names = BREAKDOWN_NAMES if self.parts == len(BREAKDOWN_NAMES) else tuple(
                f"part{i}" for i in range(self.parts))
        self.part_names = names
        self.breakdown = np.full((n_steps, self.parts), np.nan) if self.parts else None
        self.has_solver_time = hasattr(ctrl, "last_solver_time")
        self.solver_time = np.full(n_steps, np.nan)
        self.iterations = np.full(n_steps, -1, dtype=np.int64)
        self._k = 0

    @property
    def last_v(self) -> np.ndarray | None:
        return self.inner.last_v

    @property
    def last_status(self) -> StepStatus:
        return self.inner.last_status

    @property
    def events(self) -> list:
        return self.inner.events

    def reset(self) -> None:
        self.inner.reset()
        self._k = 0
        self._t0 = None

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        if self.budget is not None:
            now = time.perf_counter()
            if self._t0 is None:
                self._t0 = now
            elif now - self._t0 > self.budget:
                raise OverBudgetError(self._k, now - self._t0)
        u = self.inner.step(t, x, dbar, preview)
        k = self._k
        if k < self.solver_time.size:
            if self.breakdown is not None:
                self.breakdown[k] = self.inner.timing  # type: ignore[attr-defined]
            if self.has_solver_time:
                self.solver_time[k] = self.inner.last_solver_time  # type: ignore[attr-defined]
                self.iterations[k] = getattr(self.inner, "last_iterations", -1)
        self._k = k + 1
        return u


def fast_mode_of(ctrl: Any) -> str | None:
    """The FastFunction mode a controller's step actually uses ("buffer"/"compiled"), if it tells.

    Reads a public ``fast_mode`` attribute when the controller has one, else the mode of its
    per-step FastFunction (MPC-DF ``_step_ff`` or ``_alpha_u``, DF-FF ``_ff``).
    """
    for attr in ("fast_mode", "_step_ff", "_alpha_u", "_ff"):
        obj = getattr(ctrl, attr, None)
        mode = obj if isinstance(obj, str) else getattr(obj, "mode", None)
        if mode in ("buffer", "compiled"):
            return str(mode)
    return None


def backend_of(ctrl: Any) -> str | None:
    qp = getattr(ctrl, "qp", None)
    if qp is not None and hasattr(qp, "name"):
        return f"{qp.name} ({getattr(qp, 'path', '?')})"
    opts = getattr(ctrl, "options", None)
    solver = getattr(opts, "solver", None)
    if isinstance(solver, str):
        qpsol = getattr(opts, "qpsol", None)
        return f"{solver}" + (f" + {qpsol}" if solver == "sqp" and qpsol else "")
    return None


class OverBudgetError(Exception):
    """A row's run went over :attr:`BenchOptions.row_budget` (raised from its instrumented step)."""

    def __init__(self, steps: int, seconds: float) -> None:
        super().__init__(f"over budget after {steps} steps ({seconds:.1f} s)")
        self.steps, self.seconds = steps, seconds
