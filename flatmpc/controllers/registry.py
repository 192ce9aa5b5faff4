"""Controllers by name, for the CLI and for comparisons.

Each entry is a factory ``make(system, maps, scenario, **overrides) -> Controller`` living in
its controller's module (imported only when asked for). ``overrides`` are fields of that
controller's options dataclass (e.g. ``solver="daqp"`` for MPC-DF); unknown ones are rejected
by the options dataclass. Every options dataclass has a ``reference`` field
(:mod:`flatmpc.references`), whose default is ``scenario.reference``; ``reference=`` in the
overrides replaces it (None: the flat origin). Passive and skyhook accept and ignore it.
"""

from __future__ import annotations

import importlib
from typing import Any

from flatmpc.controllers.base import Controller
from flatmpc.errors import UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps, check_maps_match
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem

__all__ = ["CONTROLLERS", "FALLBACK_WARN_SHARE", "REPLACED_KINDS", "controller_names", "fallback_warning",
           "make_controller", "region_exit", "region_warning", "replaced_input_warning", "steps_with"]

FALLBACK_WARN_SHARE = 0.1
"""Share of the steps that fell back above which :func:`fallback_warning` speaks."""

CONTROLLERS: dict[str, tuple[str, str]] = {
    "passive": ("flatmpc.controllers.baselines", "make_passive"),
    "skyhook": ("flatmpc.controllers.baselines", "make_skyhook"),
    "lqr": ("flatmpc.controllers.baselines", "make_lqr"),
    "dfff": ("flatmpc.controllers.dfff", "make_dfff"),
    "mpc-df": ("flatmpc.controllers.mpc_df", "make_mpc_df"),
    "mpc-df-preview": ("flatmpc.controllers.mpc_df", "make_mpc_df_preview"),
    "nmpc-ipopt": ("flatmpc.controllers.nmpc", "make_nmpc_ipopt"),
    "nmpc-sqp": ("flatmpc.controllers.nmpc", "make_nmpc_sqp"),
}
"""name -> (module, factory)."""


def controller_names() -> list[str]:
    """Valid controller names."""
    return list(CONTROLLERS)


def make_controller(
    name: str, system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any
) -> Controller:
    """Build the controller ``name`` for ``system`` from the scenario's settings.

    Raises
    ------
    UnknownOptionError
        ``name`` is not a registered controller (the message lists the valid ones).
    ConfigurationError
        ``maps`` were derived from another system (:func:`~flatmpc.flatness.maps.check_maps_match`).
    """
    if name not in CONTROLLERS:
        raise UnknownOptionError("controller", name, controller_names())
    if maps is not None:
        check_maps_match(system, maps, f"controller {name!r}")
    module, factory = CONTROLLERS[name]
    make = getattr(importlib.import_module(module), factory)
    return make(system, maps, scenario, **overrides)


def steps_with(events: Any, kinds: tuple[str, ...]) -> set[int]:
    """The steps of the run's events (``SimulationResult.events``) of these kinds (an event without a step: its
    index)."""
    return {int(getattr(e, "step", i)) for i, e in enumerate(events) if getattr(e, "kind", None) in kinds}


def fallback_warning(name: str, events: Any, n_steps: int) -> str | None:
    """A one-line warning when more than ``FALLBACK_WARN_SHARE`` of a run's steps fell back, else None.

    Parameters
    ----------
    name : str
        The controller's name.
    events : iterable of ControllerEvent
        The run's events (``SimulationResult.events``); ``"fallback"`` ones are counted.
    n_steps : int
        Control steps of the run.
    """
    n = len(steps_with(events, ("fallback",)))
    if n_steps <= 0 or n <= FALLBACK_WARN_SHARE * n_steps:
        return None
    first = next((e for e in events if getattr(e, "kind", None) == "fallback"), None)
    cause = next((e for e in events if getattr(e, "kind", None) in ("solver_failed", "qp_failed")
                  and first is not None and e.step == first.step), None)
    said = f" The first, at step {first.step}: {(cause or first).message.rstrip('.')}." if first is not None else ""
    if name.startswith("nmpc") and "Invalid_Number_Detected" in said:
        # the v decision's u = input_map(x, v) is NaN where the input map has no u for a planned v
        said += (f" IPOPT met a NaN; with the v decision that is often the input map without a u for a planned v "
                 f"(a valve law's logarithm): --set {name}.decision=u optimizes u instead.")
    return (f"{name}: {n} of {n_steps} steps ({100.0 * n / n_steps:.0f} %) fell back to an older plan or a fallback "
            "law (the solver failed, or the maps have no state for its plan); the closed loop is not the "
            f"controller's.{said} The 'fallback' events say why at each step.")


REPLACED_KINDS = ("singular", "nonfinite_u", "nonfinite")
"""Event kinds whose step applied an input other than the controller's own."""


def replaced_input_warning(name: str, events: Any, n_steps: int) -> str | None:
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
    n = len(steps_with(events, REPLACED_KINDS))
    if n_steps <= 0 or n <= FALLBACK_WARN_SHARE * n_steps:
        return None
    first: dict[str, Any] = {}
    for e in events:
        if getattr(e, "kind", None) in REPLACED_KINDS:
            first.setdefault(e.kind, e)
    why = "; ".join(f"{k} (first at step {e.step}: {e.message.rstrip('.')})" for k, e in first.items())
    where = ("start away from the singular point (--x0)" if "singular" in first else
             "bound the auxiliary input where the input map has no finite u for it (--set v_min=... --set v_max=...: "
             "a request beyond what the actuator gives, or a gain that vanishes or is not finite at a limit)")
    return (f"{name}: on {n} of {n_steps} steps ({100.0 * n / n_steps:.0f} %) the applied input was not the "
            f"controller's own but a safe or last input: {why}. The closed loop is not the controller's; {where}, "
            "or use a controller that needs no input map there (nmpc-ipopt with --set decision=u).")


def region_exit(system: Any, x: Any) -> tuple[str, float, float, float, str] | None:
    """The state that left its declared range by more than the range's width, furthest first.

    Returns ``(name, value, lo, hi, unit)`` with ``value`` the logged value furthest from the range's
    centre (a non-finite one counts as outside), or None when every state stayed within its range
    widened by its width on each side.

    Parameters
    ----------
    system : FlatSystem
        The plant model (its states' ranges).
    x : numpy.ndarray, shape (N + 1, nx)
        The logged states.
    """
    import numpy as np

    X = np.asarray(x, dtype=float)
    if X.size == 0:
        return None
    worst = None
    for i, sig in enumerate(system.states):
        lo, hi = (float(b) for b in sig.range)
        w = hi - lo
        if not np.isfinite(w) or w <= 0:
            continue
        col = X[:, i]
        over = np.inf if not np.all(np.isfinite(col)) else max(float(np.max(col)) - hi, lo - float(np.min(col))) / w
        if over > 1.0 and (worst is None or over > worst[0]):
            dist = np.abs(col - 0.5 * (lo + hi))
            k = int(np.argmax(np.where(np.isfinite(dist), dist, np.inf)))
            worst = (over, sig.name, float(col[k]), lo, hi, sig.unit)
    return None if worst is None else worst[1:]


def region_warning(name: str, system: Any, x: Any, terminal_cost: str | None = None,
                   terminal_option: str | None = None) -> str | None:
    """A one-line message when a closed loop's state left its declared range by more than the range's width.

    The ranges (``Signal.range``) are the box on which the flatness maps are verified and in which
    the scenario operates; a state beyond it by a whole width has lost the operating point (a
    pendulum that fell, a reactor that ran away) even when it stays inside the divergence limit
    (:func:`region_exit`).

    Parameters
    ----------
    name : str
        The controller's name.
    system : FlatSystem
        The plant model (its states' ranges).
    x : numpy.ndarray, shape (N + 1, nx)
        The logged states.
    terminal_cost : str, optional
        The terminal weight the controller's horizon ends with (an MPC-DF result's
        ``metadata["controller_terminal_cost"]``); ``"none"`` adds what to try, as
        docs/define_your_own_system.md measures it: a short horizon without one need not stabilize.
    terminal_option : str, optional
        The controller's own option that adds a terminal weight, as the hint names it (a result's
        ``metadata["controller_terminal_option"]``); None: MPC-DF's ``terminal_cost='dare'``.
    """
    out = region_exit(system, x)
    if out is None:
        return None
    nm, val, lo, hi, unit = out
    option = terminal_option or "terminal_cost='dare' (the unconstrained infinite-horizon cost-to-go)"
    hint = ("; its horizon ends without a terminal cost, and a short horizon need not stabilize a lightly damped or "
            f"unstable system: try {option} or a longer Np" if terminal_cost == "none" else "")
    return (f"{name}: the closed loop left the operating region: {nm} reached {val:.4g} {unit}, more than one range "
            f"width outside its range [{lo:.4g}, {hi:.4g}] {unit} (where the maps are verified){hint}")
