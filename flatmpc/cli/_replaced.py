"""Runs whose controller did not choose the applied input on many steps: a failure of the run.

Call contract
-------------
``replaced_input_warning(name, events, n_steps) -> str | None``: one line when more than
``FALLBACK_WARN_SHARE`` (10 %) of the ``n_steps`` control steps logged an event that replaced the
controller's own input (:data:`REPLACED_KINDS`: a singular decoupling matrix where the safe input was
applied, a non-finite input replaced by the last one), else None. ``simulate`` and ``compare`` exit 1
on it as on a run that fell back (:func:`flatmpc.controllers.registry.fallback_warning`): a
controller that never produced a finite input of its own has not run its closed loop.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

__all__ = ["REPLACED_KINDS", "replaced_input_warning"]

REPLACED_KINDS = ("singular", "nonfinite_u", "nonfinite")
"""Event kinds whose step applied an input other than the controller's own."""


def replaced_input_warning(name: str, events: Iterable[Any], n_steps: int) -> str | None:
    """One line when more than 10 % of the steps replaced the controller's input, else None.

    Parameters
    ----------
    name : str
        The controller's name.
    events : iterable of ControllerEvent
        The run's events (``SimulationResult.events``).
    n_steps : int
        Control steps of the run.
    """
    from flatmpc.controllers.registry import FALLBACK_WARN_SHARE

    first: dict[str, Any] = {}
    steps: set[int] = set()
    for i, e in enumerate(events):
        kind = getattr(e, "kind", None)
        if kind in REPLACED_KINDS:
            steps.add(int(getattr(e, "step", i)))
            first.setdefault(kind, e)
    n = len(steps)
    if n_steps <= 0 or n <= FALLBACK_WARN_SHARE * n_steps:
        return None
    why = "; ".join(f"{k} (first at step {e.step}: {e.message.rstrip('.')})" for k, e in first.items())
    return (f"{name}: on {n} of {n_steps} steps ({100.0 * n / n_steps:.0f} %) the applied input was not the "
            f"controller's own but a safe or last input: {why}. The closed loop is not the controller's; start "
            "away from the singular point (--x0), or use a controller that needs no input map there "
            "(nmpc-ipopt with --set decision=u).")
